"""The models' building blocks: a Linear layer and a dropout with the same parameters, numbers
and random bits as `nnx.Linear` / `nnx.Dropout` but faster on XLA:CPU, and the helpers every
model here builds on (`linear`, `layer_norm`, `DropoutKeys`, `FeedForward`).

Why the fast versions:

* `Linear`: its backward is written out (`jax.custom_vjp`) as three 2-D GEMMs on (B*T, n)
  operands. Left to autodiff, the weight gradient x^T g reaches XLA as a dot contracting the
  row axis of both operands: XLA:CPU's YNNPACK dots reject a column-major operand, and for bf16
  `OperandUpcaster` then turns it into an f32 Eigen dot (several times slower than the AMX bf16
  dot). Here x^T is materialised row-major first (a rank-3 transpose that XLA cannot fold into
  the dot as a layout change), so the dot is a plain row-major product that YNNPACK runs, in
  bf16 with f32 accumulation where the model computes in bf16. (In f32 the row-contracting dot
  is left as is: XLA's Eigen dot is as fast and the copy is not free.) All three products
  accumulate in f32 (`preferred_element_type`); the weight and bias gradients come out in f32
  (the master weights' dtype).
* `dropout`: the same Threefry-2x32 bits as `jax.random.bits` (hence the same masks as
  nnx.Dropout, bit for bit), computed by an unrolled jnp Threefry that XLA fuses into one loop;
  JAX lowers its threefry primitive on CPU as a rolled `while` loop per dropout site.

`nnx_reference()` switches both back to plain nnx.Linear / nnx.Dropout (the reference the fast
versions are tested and timed against).
"""
from __future__ import annotations

import contextlib
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax import lax

__all__ = ["Linear", "dense", "dropout", "threefry2x32", "threefry_bits", "linear", "layer_norm",
           "DropoutKeys", "FeedForward", "nnx_reference", "LAYER_NORM_EPS"]

_F32 = jnp.float32
# PyTorch's nn.LayerNorm default, so imported official weights behave identically.
LAYER_NORM_EPS = 1e-5
# True inside `nnx_reference()`: `linear` builds nnx.Linear and `dropout` calls nnx.Dropout.
_use_nnx = False
# Compute dtypes whose weight gradient stays a dot contracting the rows of both operands (XLA:CPU
# runs it as an Eigen dot, faster in f32 than copying x^T first); for bf16 the copy wins (AMX
# YNNPACK dot against an f32 upcast).
_WGRAD_TN = ("float32",)


# ------------------------------------------------------------------------------------ Linear
def _transposed(x2):
    """(N, K) -> (K, N) materialised row-major. A plain `x2.T` is lowered as a layout change,
    which the consuming dot would read column-major; a rank-3 transpose + reshape is copied."""
    n, k = x2.shape
    return jnp.transpose(x2[:, :, None], (1, 0, 2)).reshape(k, n)


def _dense_fwd(x, kernel, bias, dtype):
    x2 = x.reshape(-1, x.shape[-1]).astype(dtype)                   # (N, in)
    w = kernel.astype(dtype)                                         # (in, out)
    y = jnp.dot(x2, w, preferred_element_type=_F32)
    if bias is not None:
        y = y + bias.astype(_F32)
    y = y.astype(dtype).reshape(x.shape[:-1] + (kernel.shape[1],))
    return y, (x2, w, bias is not None)


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def dense(x, kernel, bias, dtype):
    """x (..., in) @ kernel (in, out) + bias (out,) | None, computed in `dtype` with f32
    accumulation; returns (..., out) in `dtype`. Gradients: dx in x's dtype, dkernel / dbias in
    their own (f32) dtype, each one 2-D GEMM on (N, n) operands (see the module docstring)."""
    return _dense_fwd(x, kernel, bias, dtype)[0]


def _dense_vjp_fwd(x, kernel, bias, dtype):
    y, (x2, w, has_bias) = _dense_fwd(x, kernel, bias, dtype)
    # the primal shapes / dtypes the cotangents must have travel as zero-size arrays
    meta = (jnp.zeros((0,) + x.shape, x.dtype), jnp.zeros((0,), kernel.dtype),
            None if bias is None else jnp.zeros((0,), bias.dtype))
    return y, (x2, w, meta)


def _dense_vjp_bwd(dtype, res, g):
    x2, w, (xm, km, bm) = res
    g2 = g.reshape(-1, g.shape[-1]).astype(dtype)                    # (N, out)
    # dx = g w^T: contracts the minor axis of both (an "NT" product YNNPACK takes as is)
    dx = lax.dot_general(g2, w, (((1,), (1,)), ((), ())), preferred_element_type=_F32)
    dx = dx.astype(xm.dtype).reshape(xm.shape[1:])
    if jnp.dtype(dtype).name in _WGRAD_TN:
        dk = lax.dot_general(x2, g2, (((0,), (0,)), ((), ())), preferred_element_type=_F32)
    else:
        dk = jnp.dot(_transposed(x2), g2, preferred_element_type=_F32)
    dk = dk.astype(km.dtype)
    db = None if bm is None else jnp.sum(g2.astype(_F32), axis=0).astype(bm.dtype)
    return dx, dk, db


dense.defvjp(_dense_vjp_fwd, _dense_vjp_bwd)


class Linear(nnx.Linear):
    """nnx.Linear (same `kernel` (in, out) / `bias` (out,) parameters, same initialisers) whose
    product is `dense`: f32 accumulation, explicit row-major backward."""

    def __call__(self, inputs, out_sharding=None):
        if out_sharding is not None or self.dot_general is not lax.dot_general:
            return super().__call__(inputs, out_sharding=out_sharding)
        dtype = jnp.dtype(self.dtype) if self.dtype is not None else jnp.result_type(
            inputs, self.kernel[...])
        bias = self.bias[...] if self.bias is not None else None
        return dense(jnp.asarray(inputs), self.kernel[...], bias, dtype)


# ----------------------------------------------------------------------------------- dropout
_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_KS_PARITY = np.uint32(0x1BD11BDA)


def _rotl(x, r: int):
    return lax.shift_left(x, np.uint32(r)) | lax.shift_right_logical(x, np.uint32(32 - r))


def threefry2x32(k0, k1, x0, x1):
    """Threefry-2x32 with 20 rounds (Salmon et al., SC 2011; the Random123 constants), unrolled:
    uint32 key words k0, k1 (scalars) and counter words x0, x1 (arrays) -> two uint32 arrays."""
    ks = (k0, k1, k0 ^ k1 ^ _KS_PARITY)
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x0 = x0 + x1
            x1 = x0 ^ _rotl(x1, r)
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x0, x1


def threefry_bits(key, shape) -> jax.Array:
    """uint32 bits of `shape`, equal to `jax.random.bits(key, shape)` for a threefry2x32 key
    under jax_threefry_partitionable (JAX's default): the hash of the flat index (64-bit, as
    two words) under the key, its two output words xor-ed."""
    size = int(np.prod(shape))
    if size >= 2 ** 32:
        raise ValueError(f"posebert_jax/models/layers.py: threefry_bits of {size} >= 2**32 values")
    kd = jax.random.key_data(key)
    lo = lax.iota(jnp.uint32, size).reshape(shape)
    hi = jnp.zeros(shape, jnp.uint32)
    a, b = threefry2x32(kd[0], kd[1], hi, lo)
    return a ^ b


def _fast_bits_ok(key) -> bool:
    return (jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
            and str(jax.random.key_impl(key)) == "threefry2x32"
            and jax.config.jax_threefry_partitionable and key.shape == ())


def dropout(layer: nnx.Dropout, x, key):
    """`layer(x, deterministic=key is None, rngs=key)` with the same mask, faster on CPU:
    keep where uniform(bits) < 1 - rate (jax.random.bernoulli's float test on the same bits),
    kept values divided by 1 - rate."""
    if key is None or layer.rate == 0.0 or layer.rate == 1.0 or layer.broadcast_dims \
            or not _fast_bits_ok(key) or _use_nnx:
        return layer(x, deterministic=key is None, rngs=key)
    keep_prob = 1.0 - layer.rate
    bits = threefry_bits(key, x.shape)
    # jax.random.uniform: 23 mantissa bits under exponent 0 -> [1, 2), minus 1
    floats = lax.bitcast_convert_type(
        lax.shift_right_logical(bits, np.uint32(9)) | np.uint32(0x3F800000), _F32) - _F32(1.0)
    keep = floats < _F32(keep_prob)
    return lax.select(keep, x / jnp.asarray(keep_prob, x.dtype), jnp.zeros_like(x))


# ----------------------------------------------------------------------- the models' helpers
@contextlib.contextmanager
def nnx_reference():
    """Inside, `linear` builds plain nnx.Linear and `dropout` calls nnx.Dropout itself: the same
    parameters and the same dropout masks, computed as Flax does. Models built and traced inside
    are the reference the fast layers are tested and timed against (`--nnx-layers`)."""
    global _use_nnx
    saved, _use_nnx = _use_nnx, True
    try:
        yield
    finally:
        _use_nnx = saved


def linear(n_in: int, n_out: int, *, dtype, rngs: nnx.Rngs, **kw) -> nnx.Linear:
    """The models' Linear(n_in, n_out): float32 parameters (`kernel` (n_in, n_out), `bias`),
    computed in `dtype` (`Linear`; nnx.Linear inside `nnx_reference()`). kw: nnx.Linear's
    options (use_bias, kernel_init, ...)."""
    cls = nnx.Linear if _use_nnx else Linear
    return cls(n_in, n_out, dtype=dtype, param_dtype=jnp.float32, rngs=rngs, **kw)


def layer_norm(n: int, *, dtype, rngs: nnx.Rngs) -> nnx.LayerNorm:
    """LayerNorm over the last axis of size n, PyTorch's epsilon, float32 `scale` / `bias`."""
    return nnx.LayerNorm(n, epsilon=LAYER_NORM_EPS, dtype=dtype, param_dtype=jnp.float32,
                         rngs=rngs)


class DropoutKeys:
    """Deterministic per-site dropout keys from one key (None -> no dropout anywhere).

    Each call returns the next site's key, fold_in(key, n) for the n-th call; site numbers are
    fixed by trace order, so the same key gives the same masks every call. The models hold no
    RNG state: their dropout masks come from the key passed to the forward pass.
    """

    def __init__(self, key):
        self.key, self.n = key, 0

    def __call__(self):
        if self.key is None:
            return None
        self.n += 1
        return jax.random.fold_in(self.key, self.n)


class FeedForward(nnx.Module):
    """(..., dim) -> (..., dim): Linear -> GELU (exact erf) -> Dropout -> Linear -> Dropout."""

    def __init__(self, dim: int, hidden: int, dropout_rate: float, *, dtype, rngs: nnx.Rngs):
        self.fc1 = linear(dim, hidden, dtype=dtype, rngs=rngs)
        self.fc2 = linear(hidden, dim, dtype=dtype, rngs=rngs)
        self.drop = nnx.Dropout(dropout_rate)

    def __call__(self, x, keys: DropoutKeys):
        h = dropout(self.drop, jax.nn.gelu(self.fc1(x), approximate=False), keys())
        return dropout(self.drop, self.fc2(h), keys())
