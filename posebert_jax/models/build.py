"""Building a model from its config: `build_model` picks the architecture `cfg.arch` names;
`count_params` sizes any of them."""
from __future__ import annotations

import math

import jax
from flax import nnx

from posebert_jax.config.sections import PoseBERTConfig
from posebert_jax.models.bigru import BiGRU
from posebert_jax.models.posebert import PoseBERT

__all__ = ["ARCHITECTURES", "architecture", "build_model", "count_params"]

# cfg.arch -> model class; every class takes (cfg, *, rngs) and has PoseBERT's call contract
ARCHITECTURES = {"posebert": PoseBERT, "bigru": BiGRU}


def architecture(cfg: PoseBERTConfig) -> type[nnx.Module]:
    """The model class `cfg.arch` names, or a ValueError listing the known ones."""
    if cfg.arch not in ARCHITECTURES:
        raise ValueError(f"posebert_jax/models/build.py: unknown model.arch {cfg.arch!r}; "
                         f"one of {sorted(ARCHITECTURES)}")
    return ARCHITECTURES[cfg.arch]


def build_model(cfg: PoseBERTConfig, rngs: nnx.Rngs) -> nnx.Module:
    """The model `cfg.arch` names (PoseBERT, or the bidirectional-GRU baseline), initialised
    from `rngs` (whose state advances as the eager constructor's would).

    The constructor runs inside one jitted program: built eagerly, its ~50 initialisers were
    ~50 small programs to compile or load from the cache at every start. The values are the
    eager ones, bit for bit (threefry draws and the initialisers' arithmetic do not change
    under jit; tests/test_build.py)."""
    cls = architecture(cfg)
    return nnx.jit(lambda r: cls(cfg, rngs=r))(rngs)


def count_params(model: nnx.Module) -> int:
    """Number of trainable scalars (nnx.Param leaves); works on nnx.eval_shape'd models too."""
    leaves = jax.tree.leaves(nnx.state(model, nnx.Param))
    return int(sum(math.prod(leaf.shape) for leaf in leaves))
