"""posebert-jax: PoseBERT (Baradel et al., TPAMI 2022) in JAX / Flax NNX."""

__version__ = "0.1.0"
