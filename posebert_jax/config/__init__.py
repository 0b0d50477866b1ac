"""Every configuration section, its validation, presets and overrides (no JAX).

    from posebert_jax.config import load_config, apply_overrides, save_config
    cfg = apply_overrides(load_config("lafan"), ["optim.lr=3e-4"])
"""
from posebert_jax.config.errors import ConfigError
from posebert_jax.config.loading import apply_overrides, load_config, save_config, to_dict
from posebert_jax.config.sections import (AugmentConfig, CkptConfig, Config, DataConfig,
                                          MaskConfig, OptimConfig, PoseBERTConfig, TrainConfig)

__all__ = ["AugmentConfig", "CkptConfig", "Config", "ConfigError", "DataConfig", "MaskConfig",
           "OptimConfig", "PoseBERTConfig", "TrainConfig", "apply_overrides", "load_config",
           "save_config", "to_dict"]
