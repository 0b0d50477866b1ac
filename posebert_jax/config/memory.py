"""What a model configuration costs in memory before anything is built: its parameter count (a
pure function of PoseBERTConfig, the layers of `models.posebert` / `models.bigru` counted by
hand) and the bytes of the training state, so a size that cannot fit is refused with the key
that made it big rather than an allocator traceback minutes later."""
from __future__ import annotations

import dataclasses
import os

from posebert_jax.config.errors import ConfigError
from posebert_jax.config.sections import PoseBERTConfig

# float32 parameters, their gradients and Adam's two moments: four copies of every parameter
TRAIN_COPIES = 4
BYTES_PER_VALUE = 4
# the fields a parameter count grows with (the others switch small pieces on or off)
SIZE_FIELDS = ("dim", "depth", "mlp_dim", "num_heads", "head_dim", "max_len", "input_dim",
               "num_joints", "regressor_iters")


def _linear(n_in: int, n_out: int, bias: bool = True) -> int:
    return n_in * n_out + (n_out if bias else 0)


def _layer_norm(n: int) -> int:
    return 2 * n


def _regressor(dim: int, out: int, hidden: int) -> int:
    return _layer_norm(dim) + _linear(dim + out, hidden) + _linear(hidden, out)


def parameter_count(m: PoseBERTConfig) -> int:
    """The number of parameters `models.build.build_model(m)` creates (exact)."""
    D, ff = m.dim, _linear(m.dim, m.mlp_dim) + _linear(m.mlp_dim, m.dim)
    n = _linear(m.input_dim, D) + D                          # embedding, mask token
    if m.arch == "bigru":
        h = D // 2
        block = (2 * _layer_norm(D) + _linear(D, 6 * h) + 2 * h * 3 * h + 2 * 3 * h + ff)
    else:
        inner = m.num_heads * m.head_dim
        if m.pos_encoding == "learned":
            n += m.max_len * D
        block = (2 * _layer_norm(D) + _linear(D, 3 * inner, bias=False) + _linear(inner, D) + ff)
    n += m.depth * block
    n += m.num_regressors * _regressor(D, m.output_dim, m.mlp_dim)
    if m.start_filter:
        n += m.start_filter + (2 if m.start_filter_gate else 0)
    if m.noise_conditioning:
        n += _linear(1, D)
    if m.visible_gate:
        n += 2
    if m.predict_translation:
        n += m.num_regressors * _regressor(D, 3, m.mlp_dim)
    return n


def training_bytes(m: PoseBERTConfig) -> int:
    """Bytes of the parameters, gradients and Adam moments of one run (activations not counted:
    they depend on the batch, and this bound alone already refuses the impossible sizes)."""
    return TRAIN_COPIES * BYTES_PER_VALUE * parameter_count(m)


def machine_memory_bytes() -> int | None:
    """Physical memory of this machine (None where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, ValueError, OSError):
        return None


def _biggest_key(m: PoseBERTConfig) -> str:
    """The size field whose value costs the most parameters: the one that, set back to its
    default, shrinks the count the most."""
    default, total = PoseBERTConfig(), parameter_count(m)

    def saved(field: str) -> int:
        try:
            return total - parameter_count(dataclasses.replace(m, **{field: getattr(default, field)}))
        except (TypeError, ValueError):  # e.g. a default that breaks a cross-field rule
            return 0
    return max(SIZE_FIELDS, key=saved)


def _gib(n: int) -> str:
    return f"{n / 2 ** 30:.3g} GiB"


def check_fits_memory(m: PoseBERTConfig, available: int | None = None) -> None:
    """Raises ConfigError naming the key and the size when the training state of model `m`
    exceeds `available` bytes (default: this machine's memory)."""
    available = machine_memory_bytes() if available is None else available
    need = training_bytes(m)
    if available is None or need <= available:
        return
    key = _biggest_key(m)
    raise ConfigError(f"model.{key}={getattr(m, key)!r} gives {parameter_count(m):,} parameters: "
                      f"{_gib(need)} for them, their gradients and Adam's moments, more than the "
                      f"{_gib(available)} of memory of this machine; make model.{key} smaller")
