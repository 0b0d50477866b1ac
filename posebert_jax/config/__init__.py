"""Every configuration section, its validation, presets and overrides (no JAX)."""
