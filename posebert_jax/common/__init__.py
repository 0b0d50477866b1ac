"""Shared leaves: file writing, cache paths (no JAX)."""
