"""The store, `prepare` sources, model inputs, perturbations, the grain pipeline (no JAX)."""
