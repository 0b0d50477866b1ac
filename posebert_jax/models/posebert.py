"""PoseBERT (Baradel et al., TPAMI 2022) in Flax NNX: config and the model (presets: `posebert_jax.config.presets`).

A transformer over T per-frame pose vectors that regresses a clean, complete sequence of
per-joint rotations (6D -> Gram-Schmidt -> rotation matrices), plus an optional camera-centric
translation branch.

Architecture (paper, section "PoseBERT"; module shapes mirror the official demo code so the
official checkpoint can be imported later, see "Official layout" below)::

    e_t   = mask_t ? Linear(input_dim, D)(input_t) : mask_token          (D,)
    x^0_t = e_t + PE_t                     learned (1, max_len, D) or fixed sine
    for l in 1..L:                         pre-LayerNorm transformer blocks
        x = x + Dropout(Linear(MHA(LN(x), key_mask)))        masked frames masked as keys
        x = x + Dropout(Linear(Dropout(GELU(Linear(LN(x))))))
        repeat regressor_iters times:      "iterative pose regression"
            y = y + Linear(Dropout(GELU(Linear([LN(x), y]))))  last Linear ~ 0 at init
    y^0 = mean pose (init_from="mean") or the input's own 6D (init_from="input")

`regressor_at_end=True` is the paper's ablation: the L blocks first, then the regressor's
iterations on the last block's output only.

Official layout (facts read from naver/posebert's posebert.py, shapes only)
--------------------------------------------------------------------------
* embedding Linear(144, 512) with bias; mask token (1, 1, 512) and PE (1, 1024, 512), both
  standard-normal at init, PE added after the mask-token replacement;
* to_qkv Linear(512, 3 * 8 * 64, bias=False); its output splits as [q | k | v], each laid out
  (head, head_dim) -- our `reshape(B, T, 3, H, Dh)` reads the same layout;
  to_out Linear(512, 512) + Dropout; scale 64**-0.5; masked keys get -finfo.max (so with every key
  masked the softmax is uniform over all frames: finite, no NaN);
* feed-forward Linear(512, 512) -> GELU (exact erf) -> Dropout -> Linear(512, 512) -> Dropout;
* LayerNorm (PyTorch eps 1e-5) before attention, feed-forward, and inside the regressor
  (applied to x only, the regressor's own norm); no final LayerNorm;
* regressor: LN(D) on x, Linear(D + out, mlp_dim) -> GELU -> Dropout -> Linear(mlp_dim, out)
  (hidden size = the transformer's mlp_dim, 512), last weight xavier-uniform with gain 0.01;
  one module object shared by all layers;
* mean pose a non-trainable buffer (zeros when not given).
PyTorch Linear weights are (out, in); ours (`kernel`) are (in, out): transpose when importing.

Parameter count of the `smpl` preset: 7,316,112 (the paper says ~7.3M), made of
    embedding 144*512 + 512                                   =    74,240
    mask token 512 + learned PE 1024*512                      =   524,800
    4 blocks x (2 LN 2*1,024 + to_qkv 512*1,536 + to_out 262,656 + FF 2*262,656)
                                                              = 6,305,792
    shared regressor: LN 1,024 + Linear(512+144, 512) 336,384 + Linear(512, 144) 73,872
                                                              =   411,280
so the paper's figure counts the whole 1,024-long PE table (0.52M, of which a T=16 model only
ever reads 16 rows) and one shared regressor; the mean pose is a constant, not a parameter.
With share_regressor=False the regressor is counted 4 times (+1.23M).

Deviations from the official code, on purpose (documented here so checkpoints still line up):
* default y^0 when no mean pose is given is the identity rotation's 6D (1,0,0,1,0,0) per joint,
  not zeros (a zero 6D vector is a degenerate rotation: Gram-Schmidt of (0, 0) is undefined);
* the regressor's iterations concatenate the *running* estimate (HMR-style); the official loop
  re-reads its initial value each iteration (identical for the default single iteration);
* the regressor's last bias starts at zero (PyTorch's default bias init is U(+-1/sqrt(512))),
  so that at init the output is exactly the starting pose.

Pure functional use (what the train step does)::

    graphdef, params = nnx.split(model)           # params: nnx.State of nnx.Param only
    out = nnx.merge(graphdef, params)(x, m, dropout_key=k)   # inside jax.jit

The model holds no RNG state: dropout masks come from `dropout_key` (None = deterministic).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from posebert_jax.models import layers as _layers
from posebert_jax.config.sections import DEFAULT_FOCAL, DEFAULT_IMAGE_SIZE, PoseBERTConfig
from posebert_jax.maths.rotations import sixd_to_rotmat

__all__ = [ "PoseBERT", "build_model", "count_params",
    "camera_inverse", "camera_project", "fill_nearest_visible", "extrapolate_ends", "identity_sixd",
    "sine_positional_encoding",
]

_FILE = "posebert_jax/models/posebert.py"
# PyTorch's nn.LayerNorm default, so imported official weights behave identically.
_LN_EPS = 1e-5


def identity_sixd(num_joints: int) -> np.ndarray:
    """(num_joints * 6,) 6D of the identity rotation per joint, layout R[:, :2].reshape(6)."""
    return np.tile(np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0], np.float32), num_joints)


# ----------------------------------------------------------------------------------------------
# Pure helpers
# ----------------------------------------------------------------------------------------------

def sine_positional_encoding(length: int, dim: int) -> np.ndarray:
    """(length, dim) fixed sinusoids (Vaswani et al.): even channels sin, odd channels cos."""
    pos = np.arange(length, dtype=np.float64)[:, None]
    freq = np.exp(-math.log(10000.0) * np.arange(0, dim, 2, dtype=np.float64) / dim)[None]
    pe = np.zeros((length, dim), np.float64)
    pe[:, 0::2] = np.sin(pos * freq)
    pe[:, 1::2] = np.cos(pos * freq)
    return pe.astype(np.float32)


def fill_nearest_visible(values, visible, fallback):
    """Replace every non-visible frame by the nearest visible frame of the same sequence.

    values (B, T, C); visible (B, T) bool; fallback (C,) used where no frame is visible.
    Ties (a gap with a visible frame at equal distance on both sides) go to the earlier frame.
    Vectorised O(T^2): argmin over frame distances with non-visible frames pushed beyond T.
    Non-visible frames' contents never reach the result (a gather from visible frames only).
    """
    T = values.shape[1]
    t = jnp.arange(T)
    dist = jnp.abs(t[:, None] - t[None, :])                           # (T, T)
    dist = jnp.where(visible[:, None, :], dist[None], T + 1)           # (B, T, T)
    src = jnp.argmin(dist, axis=-1)                                    # first minimum = earlier
    filled = jnp.take_along_axis(values, src[..., None], axis=1)       # (B, T, C)
    any_vis = jnp.any(visible, axis=1)[:, None, None]
    return jnp.where(any_vis, filled, jnp.asarray(fallback, values.dtype))


def window_roughness(values, visible):
    """(B,) log mean squared second difference over runs of three visible frames of (B, T, C).

    Clean MoCap is smooth (small second differences); per-frame noise is not. Windows with no
    such run get log(1e-8).
    """
    if values.shape[1] < 3:
        return jnp.full(values.shape[:1], jnp.log(1e-8), values.dtype)
    d2 = values[:, 2:] - 2.0 * values[:, 1:-1] + values[:, :-2]
    vis3 = (visible[:, 2:] & visible[:, 1:-1] & visible[:, :-2]).astype(values.dtype)
    per = jnp.mean(d2 ** 2, axis=-1)                                           # (B, T-2)
    mean = jnp.sum(per * vis3, axis=1) / jnp.maximum(jnp.sum(vis3, axis=1), 1.0)
    return jnp.log(mean + 1e-8)


def channel_roughness(values, visible):
    """(B,) mean over channels of log(mean squared second difference + 1e-8) over runs of three
    visible frames of (B, T, C), and (B,) the number of such runs (0: no evidence; log(1e-8)).

    Noise roughens every channel; fast clean motion only a few (the fast joints), which the plain
    mean of `window_roughness` lets dominate.
    """
    if values.shape[1] < 3:
        return (jnp.full(values.shape[:1], jnp.log(1e-8), values.dtype),
                jnp.zeros(values.shape[:1], values.dtype))
    d2 = values[:, 2:] - 2.0 * values[:, 1:-1] + values[:, :-2]
    vis3 = (visible[:, 2:] & visible[:, 1:-1] & visible[:, :-2]).astype(values.dtype)
    runs = jnp.sum(vis3, axis=1)                                                 # (B,)
    per = jnp.einsum("btc,bt->bc", d2 ** 2, vis3) / jnp.maximum(runs, 1.0)[:, None]
    return jnp.mean(jnp.log(per + 1e-8), axis=-1), runs


def gate_visible(gate, start, visible, y, layers, frames=None):
    """`visible_gate`: visible frames' estimates y (B, Q, C) and each of `layers` pulled back to
    their inputs `start` (B, T, C) by the per-window gate sigmoid(gate[0] * (r - gate[1])) (1 where
    the window has no run of three visible frames); frames: the static indices Q of y (None = all).
    -> (y, layers)."""
    rough, runs = channel_roughness(start, visible)
    g = jax.nn.sigmoid(gate[0] * (rough - gate[1]))[:, None, None]
    visible = visible & (runs > 0)[:, None]      # no evidence: the estimate as it is (g = 1)
    if frames is not None:
        start, visible = start[:, frames], visible[:, frames]
    vis = visible[..., None]

    def blend(v):  # masked frames exactly as estimated; g = 0 gives the input exactly
        return jnp.where(vis, start + g * (v - start), v)
    return blend(y), [blend(v) for v in layers]


def temporal_filter(values, weights):
    """(B, T, C) filtered along T by the K taps `weights` (K odd), edges padded by replication.

    K is static and small, so the sum of K shifted copies is unrolled (no conv lowering needed).
    """
    K = weights.shape[0]
    r = K // 2
    padded = jnp.concatenate([jnp.repeat(values[:, :1], r, axis=1), values,
                              jnp.repeat(values[:, -1:], r, axis=1)], axis=1)
    T = values.shape[1]
    return sum(weights[k] * padded[:, k:k + T] for k in range(K))


def fill_linear_visible(values, visible, fallback):
    """Like `fill_nearest_visible`, but a masked frame between two visible frames p < t < n gets
    the linear interpolation values[p] + (t - p) / (n - p) * (values[n] - values[p]); before the
    first / after the last visible frame it copies that frame. Vectorised with cumulative max/min.
    """
    T = values.shape[1]
    t = jnp.arange(T)
    prev = jax.lax.cummax(jnp.where(visible, t, -1), axis=1)                       # (B, T)
    nxt = jax.lax.cummin(jnp.where(visible, t, T), axis=1, reverse=True)           # (B, T)
    has_prev, has_next = prev >= 0, nxt < T
    p = jnp.where(has_prev, prev, jnp.where(has_next, nxt, 0))
    n = jnp.where(has_next, nxt, p)
    vp = jnp.take_along_axis(values, p[..., None], axis=1)
    vn = jnp.take_along_axis(values, n[..., None], axis=1)
    w = jnp.where(n > p, (t - p) / jnp.maximum(n - p, 1), 0.0)[..., None].astype(values.dtype)
    filled = vp + w * (vn - vp)
    any_vis = jnp.any(visible, axis=1)[:, None, None]
    return jnp.where(any_vis, filled, jnp.asarray(fallback, values.dtype))


def extrapolate_ends(values, visible, damping: float):
    """(B, T, C) with the frames after the last visible frame e moved on by the damped last step
    values[e] - values[e - 1] (and those before the first visible frame f by values[f] -
    values[f + 1]): frame e + s gets + damping (1 - damping^s) / (1 - damping) times that step.
    Frames from f to e are unchanged; windows with no visible frame (or T = 1) are returned as
    they are. Frame indices come from a cumulative sum (no arange of T), so the ONNX export
    traces it with a symbolic window length."""
    t = jnp.cumsum(jnp.ones(visible.shape, values.dtype), axis=1) - 1.0           # (B, T)
    T1 = t[:, -1:] + 1.0                                                           # (B, 1) = T
    last = jnp.max(jnp.where(visible, t, -1.0), axis=1, keepdims=True)             # (B, 1)
    first = jnp.min(jnp.where(visible, t, T1), axis=1, keepdims=True)

    def at(i):  # values at the (B, 1) frame indices i (clipped), -> (B, 1, C)
        idx = jnp.clip(i, 0.0, T1 - 1.0).astype(jnp.int32)
        return jnp.take_along_axis(values, idx[..., None], axis=1)

    v_end = jnp.where((last >= 1.0)[..., None], at(last) - at(last - 1.0), 0.0)
    v_start = jnp.where((first <= T1 - 2.0)[..., None], at(first) - at(first + 1.0), 0.0)
    lam = float(damping)

    def reach(s):  # lam + lam^2 + ... + lam^s, 0 for s = 0
        return (lam * (1.0 - lam ** s) / (1.0 - lam))[..., None].astype(values.dtype)

    out = (values + reach(jnp.maximum(t - last, 0.0)) * v_end
           + reach(jnp.maximum(first - t, 0.0)) * v_start)
    return jnp.where((last >= 0.0)[..., None], out, values)


def _image_half_side(image_size):
    """max(W, H) / 2: both image axes are normalised by the half of the longer side, as in
    `representations.project_to_2d` / `translation_target` (which build the training targets)."""
    return jnp.max(jnp.broadcast_to(jnp.asarray(image_size, jnp.float32), (2,))) / 2.0


def camera_inverse(transl_params, *, focal: float = DEFAULT_FOCAL, image_size=DEFAULT_IMAGE_SIZE):
    """(x2d, y2d, nearness) (..., 3) -> camera-frame root position (x, y, z) (..., 3).

    Fixed pinhole camera of the paper: focal length `focal` (pixels), principal point at the
    image centre, camera at the origin looking down +z; x2d = focal * x / z / (max(W, H) / 2),
    likewise y2d; nearness = log(1/z). The jnp twin of `representations.translation_from_target`.
    image_size: W = H scalar or (W, H) in pixels.
    """
    p = jnp.asarray(transl_params)
    z = jnp.exp(-p[..., 2:3])
    xy = p[..., :2] * (_image_half_side(image_size) / focal) * z
    return jnp.concatenate([xy, z], axis=-1)


def camera_project(xyz, *, focal: float = DEFAULT_FOCAL, image_size=DEFAULT_IMAGE_SIZE):
    """Inverse of camera_inverse: camera-frame (x, y, z>0) (..., 3) -> (x2d, y2d, nearness)."""
    p = jnp.asarray(xyz)
    z = p[..., 2:3]
    uv = p[..., :2] / z * (focal / _image_half_side(image_size))
    return jnp.concatenate([uv, -jnp.log(z)], axis=-1)


class _Keys:
    """Deterministic per-site dropout keys from one key (None -> no dropout anywhere).

    Site numbers are fixed by trace order, so the same key gives the same masks every call.
    """

    def __init__(self, key):
        self.key, self.n = key, 0

    def __call__(self):
        if self.key is None:
            return None
        self.n += 1
        return jax.random.fold_in(self.key, self.n)


def _dropout(layer: nnx.Dropout, x, key):
    # Keys are passed at call time; the layers themselves hold no RNG state. layers.dropout draws
    # nnx.Dropout's very masks (the same threefry bits) from an unrolled hash XLA:CPU fuses.
    return _layers.dropout(layer, x, key)


# ----------------------------------------------------------------------------------------------
# Modules
# ----------------------------------------------------------------------------------------------

def _linear(n_in, n_out, *, dtype, rngs, **kw):
    # nnx.Linear's parameters; f32 accumulation and a row-major backward (see layers.py)
    return _layers.Linear(n_in, n_out, dtype=dtype, param_dtype=jnp.float32, rngs=rngs, **kw)


def _norm(n, *, dtype, rngs):
    return nnx.LayerNorm(n, epsilon=_LN_EPS, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)


class Attention(nnx.Module):
    """Multi-head self-attention; key_mask (B, T) bool: False keys get no attention."""

    def __init__(self, dim, num_heads, head_dim, dropout, *, dtype, rngs):
        self.num_heads, self.head_dim = num_heads, head_dim
        inner = num_heads * head_dim
        self.to_qkv = _linear(dim, 3 * inner, use_bias=False, dtype=dtype, rngs=rngs)
        self.to_out = _linear(inner, dim, dtype=dtype, rngs=rngs)
        self.drop = nnx.Dropout(dropout)

    def __call__(self, x, key_mask, key, queries=None):
        """queries: optional static frame indices; only those frames' outputs are computed."""
        B, T, _ = x.shape
        qkv = self.to_qkv(x).reshape(B, T, 3, self.num_heads, self.head_dim)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]                  # (B, T, H, Dh)
        if queries is not None:
            q = q[:, queries]                                              # (B, Q, H, Dh)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
        logits = logits * (self.head_dim ** -0.5)
        # Finite fill (not -inf): with every key masked the softmax is uniform, never NaN.
        logits = jnp.where(key_mask[:, None, None, :], logits, jnp.finfo(jnp.float32).min)
        attn = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
        out = jnp.einsum("bhqk,bkhd->bqhd", attn, v).reshape(B, q.shape[1], -1)
        return _dropout(self.drop, self.to_out(out), key)


class FeedForward(nnx.Module):
    """Linear -> GELU -> Dropout -> Linear -> Dropout."""

    def __init__(self, dim, hidden, dropout, *, dtype, rngs):
        self.fc1 = _linear(dim, hidden, dtype=dtype, rngs=rngs)
        self.fc2 = _linear(hidden, dim, dtype=dtype, rngs=rngs)
        self.drop = nnx.Dropout(dropout)

    def __call__(self, x, keys: _Keys):
        h = _dropout(self.drop, jax.nn.gelu(self.fc1(x), approximate=False), keys())
        return _dropout(self.drop, self.fc2(h), keys())


class Block(nnx.Module):
    """Pre-LayerNorm transformer block: x + Attn(LN(x)), then x + FF(LN(x))."""

    def __init__(self, cfg: PoseBERTConfig, *, dtype, rngs):
        self.attn_norm = _norm(cfg.dim, dtype=dtype, rngs=rngs)
        self.attn = Attention(cfg.dim, cfg.num_heads, cfg.head_dim, cfg.dropout,
                              dtype=dtype, rngs=rngs)
        self.ff_norm = _norm(cfg.dim, dtype=dtype, rngs=rngs)
        self.ff = FeedForward(cfg.dim, cfg.mlp_dim, cfg.dropout, dtype=dtype, rngs=rngs)

    def __call__(self, x, key_mask, keys: _Keys, queries=None):
        """queries: optional static frame indices -> only those frames, (B, Q, D)."""
        res = x if queries is None else x[:, queries]
        x = res + self.attn(self.attn_norm(x), key_mask, keys(), queries)
        return x + self.ff(self.ff_norm(x), keys)


class Regressor(nnx.Module):
    """y <- y + MLP([LN(x), y]), `iters` times; the last Linear starts near zero."""

    def __init__(self, dim, out_dim, hidden, dropout, *, dtype, rngs):
        self.norm = _norm(dim, dtype=dtype, rngs=rngs)
        self.fc1 = _linear(dim + out_dim, hidden, dtype=dtype, rngs=rngs)
        # xavier-uniform with gain 0.01 (variance scale = gain**2), zero bias: delta ~ 0 at init.
        self.fc2 = _linear(hidden, out_dim, dtype=dtype, rngs=rngs,
                           kernel_init=jax.nn.initializers.variance_scaling(
                               1e-4, "fan_avg", "uniform"))
        self.drop = nnx.Dropout(dropout)

    def __call__(self, x, y, iters: int, keys: _Keys):
        h = self.norm(x)
        for _ in range(iters):  # static, small (regressor_iters)
            z = jnp.concatenate([h, y.astype(h.dtype)], axis=-1)
            z = _dropout(self.drop, jax.nn.gelu(self.fc1(z), approximate=False), keys())
            y = y + self.fc2(z).astype(y.dtype)
        return y


def init_pose_heads(module: nnx.Module, cfg: "PoseBERTConfig", *, dtype, rngs) -> None:
    """Adds the parameters every sequence model here shares around its token mixer: the
    regressor(s), the start filter and its gate, the noise embedding, the translation regressors
    (PoseBERT's names, so the bi-GRU baseline has the same heads and the same parameter paths)."""

    def regressors(out_dim):
        return nnx.List([Regressor(cfg.dim, out_dim, cfg.mlp_dim, cfg.dropout,
                                   dtype=dtype, rngs=rngs)
                         for _ in range(cfg.num_regressors)])

    module.regressors = regressors(cfg.output_dim)
    if cfg.start_filter:
        k = cfg.start_filter
        module.start_filter_logits = nnx.Param(jnp.where(jnp.arange(k) == k // 2, 4.5, 0.0)
                                               .astype(jnp.float32))
        if cfg.start_filter_gate:
            module.start_gate = nnx.Param(jnp.array([0.0, -2.0], jnp.float32))
    if cfg.noise_conditioning:
        module.noise_embed = _linear(1, cfg.dim, dtype=dtype, rngs=rngs)
    if cfg.visible_gate:  # (slope, threshold) of the gate on log roughness, see the config
        module.visible_gate = nnx.Param(jnp.array([2.0, -7.0], jnp.float32))
    if cfg.predict_translation:
        module.transl_regressors = regressors(3)


def translation_start(cfg: "PoseBERTConfig", B: int, T: int):
    """(B, T, 3) starting (x2d, y2d, nearness): the config's mean translation, else zeros."""
    t0 = np.zeros(3, np.float32) if cfg.mean_transl is None else np.asarray(cfg.mean_transl, np.float32)
    return jnp.broadcast_to(jnp.asarray(t0), (B, T, 3))


def pose_outputs(cfg: "PoseBERTConfig", y, layers, yt=None, layers_t=()) -> dict:
    """The output dict every sequence model here returns (see PoseBERT.__call__)."""
    B, T = y.shape[:2]
    out = {"sixd": y, "rotmats": sixd_to_rotmat(y.reshape(B, T, cfg.num_joints, 6)),
           "layers": jnp.stack(layers)}
    if yt is not None:
        out["transl_params"] = yt
        out["layers_transl"] = jnp.stack(layers_t)
    return out


class PoseBERT(nnx.Module):
    """PoseBERT; see the module docstring. State: nnx.Param only (no RNG, no buffers).

    __call__(inputs (B, T, input_dim), mask (B, T) [1/True = visible], *, dropout_key=None) ->
      dict(sixd (B, T, J*6) float32, rotmats (B, T, J, 3, 3) float32,
           layers (n, B, T, J*6): the estimate after every regressor step (n = depth, or
             regressor_iters with regressor_at_end), for optional deep supervision,
           [transl_params (B, T, 3), layers_transl (n, B, T, 3)] when predict_translation).
    Masked frames' inputs never reach the outputs (not even NaN/inf): they are replaced by the
    mask token, masked as attention keys, and (init_from="input") refilled from neighbours.
    Padding frames must be passed as mask 0 too.
    """

    def __init__(self, cfg: PoseBERTConfig, *, rngs: nnx.Rngs):
        if not isinstance(cfg, PoseBERTConfig):
            raise ValueError(f"{_FILE}: PoseBERT needs a PoseBERTConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        dtype = jnp.dtype(cfg.dtype)
        self.embed = _linear(cfg.input_dim, cfg.dim, dtype=dtype, rngs=rngs)
        # Standard-normal init for both, as the official code does.
        self.mask_token = nnx.Param(jax.random.normal(rngs.params(), (cfg.dim,), jnp.float32))
        if cfg.pos_encoding == "learned":
            self.pos_embedding = nnx.Param(
                jax.random.normal(rngs.params(), (1, cfg.max_len, cfg.dim), jnp.float32))
        self.blocks = nnx.List([Block(cfg, dtype=dtype, rngs=rngs) for _ in range(cfg.depth)])

        init_pose_heads(self, cfg, dtype=dtype, rngs=rngs)

    # -- helpers --------------------------------------------------------------------------------
    def _check(self, inputs, mask):
        cfg = self.cfg
        if inputs.ndim != 3 or inputs.shape[-1] != cfg.input_dim:
            raise ValueError(f"{_FILE}: PoseBERT inputs must be (B, T, {cfg.input_dim}), "
                             f"got {tuple(inputs.shape)}")
        if tuple(mask.shape) != tuple(inputs.shape[:2]):
            raise ValueError(f"{_FILE}: PoseBERT mask must be (B, T) = {tuple(inputs.shape[:2])},"
                             f" got {tuple(mask.shape)}")
        if cfg.pos_encoding == "learned" and inputs.shape[1] > cfg.max_len:
            raise ValueError(f"{_FILE}: sequence length {inputs.shape[1]} exceeds "
                             f"max_len={cfg.max_len} of the learned positional encoding")

    def _initial_pose(self, inputs, visible, rough=None):
        cfg = self.cfg
        mean = (np.asarray(cfg.mean_pose, np.float32) if cfg.mean_pose is not None
                else identity_sixd(cfg.num_joints))
        B, T, _ = inputs.shape
        if cfg.init_from == "mean":
            return jnp.broadcast_to(jnp.asarray(mean), (B, T, cfg.output_dim))
        fill = fill_linear_visible if cfg.init_fill == "linear" else fill_nearest_visible
        y = fill(inputs[..., :cfg.output_dim].astype(jnp.float32), visible, mean)
        if cfg.start_filter:
            filtered = temporal_filter(y, jax.nn.softmax(self.start_filter_logits[...]))
            if cfg.start_filter_gate:
                a, b = self.start_gate[0], self.start_gate[1]
                # visible frames keep their input values in y, so this equals the token statistic
                rough = window_roughness(y, visible) if rough is None else rough
                g = jax.nn.sigmoid(a * rough + b)[:, None, None]
                filtered = y + g * (filtered - y)
            y = filtered
        if cfg.extrapolate:
            y = extrapolate_ends(y, visible, cfg.extrapolate)
        return y

    # -- forward --------------------------------------------------------------------------------
    def __call__(self, inputs, mask, *, dropout_key=None, frames=None):
        """frames: optional static tuple of frame indices: only those frames' outputs are
        computed (the regressors on them alone, the last block's queries on them alone), e.g.
        the newest frame of a streaming window; outputs then have Q = len(frames) in place of T."""
        cfg = self.cfg
        inputs = jnp.asarray(inputs, jnp.float32)
        mask = jnp.asarray(mask)
        self._check(inputs, mask)
        B, T, _ = inputs.shape
        visible = mask > 0.5 if mask.dtype != jnp.bool_ else mask
        # Zero masked frames before anything touches them: no NaN/inf can leak into the
        # forward pass or into gradients (0 * nan through the embedding's backward).
        inputs = jnp.where(visible[..., None], inputs, 0.0)
        keys = _Keys(dropout_key)

        # The residual stream stays float32 under bf16 compute (only the matmuls and their
        # outputs are bf16): mixed precision with f32 accumulation of the residual sums.
        x = self.embed(inputs).astype(jnp.float32)
        x = jnp.where(visible[..., None], x, self.mask_token[...])
        if cfg.pos_encoding == "learned":
            x = x + self.pos_embedding[:, :T].astype(x.dtype)
        elif cfg.pos_encoding == "sine":
            x = x + jnp.asarray(sine_positional_encoding(T, cfg.dim), x.dtype)[None]
        # "none": the paper's ablation, no positional information at all
        rough = None
        if cfg.noise_conditioning:
            rough = window_roughness(inputs[..., :cfg.output_dim], visible)    # (B,)
            # ~[-1, 1] for clean (~1e-6) to noisy (~1e-2) windows
            x = x + self.noise_embed(((rough + 9.0) / 4.0)[:, None, None].astype(x.dtype))

        y = self._initial_pose(inputs, visible, rough)
        idx = None if frames is None else np.asarray(frames, np.int32)
        if idx is not None:
            y = y[:, idx]
        with_t = cfg.predict_translation
        yt = translation_start(cfg, B, T if idx is None else len(idx)) if with_t else None
        layers, layers_t = [], []
        last = len(self.blocks) - 1
        for l, block in enumerate(self.blocks):
            x = block(x, visible, keys, idx if l == last else None)
            if cfg.regressor_at_end:
                continue
            r = 0 if cfg.share_regressor else l
            xr = x if idx is None or l == last else x[:, idx]
            y = self.regressors[r](xr, y, cfg.regressor_iters, keys)
            layers.append(y)
            if with_t:
                yt = self.transl_regressors[r](xr, yt, cfg.regressor_iters, keys)
                layers_t.append(yt)
        if cfg.regressor_at_end:
            for _ in range(cfg.regressor_iters):
                y = self.regressors[0](x, y, 1, keys)
                layers.append(y)
                if with_t:
                    yt = self.transl_regressors[0](x, yt, 1, keys)
                    layers_t.append(yt)
        if cfg.visible_gate:
            y, layers = gate_visible(self.visible_gate[...], inputs[..., :cfg.output_dim],
                                     visible, y, layers, idx)

        return pose_outputs(cfg, y, layers, yt, layers_t)


def build_model(cfg: PoseBERTConfig, rngs: nnx.Rngs) -> nnx.Module:
    """The model `cfg.arch` names: PoseBERT, or the bidirectional-GRU baseline (`bigru.BiGRU`)."""
    if cfg.arch == "bigru":
        from posebert_jax.models.bigru import BiGRU  # bigru imports this module
        return BiGRU(cfg, rngs=rngs)
    return PoseBERT(cfg, rngs=rngs)


def count_params(model: nnx.Module) -> int:
    """Number of trainable scalars (nnx.Param leaves); works on nnx.eval_shape'd models too."""
    leaves = jax.tree.leaves(nnx.state(model, nnx.Param))
    return int(sum(math.prod(leaf.shape) for leaf in leaves))
