"""Pure functions over pose sequences (B, T, C) with a visibility mask (B, T): the filling,
smoothing, extrapolation and roughness statistics the models' starting pose and gates are made of,
and the fixed sine positional encoding.

All are jit / vmap / grad-safe jnp functions of their arguments (T and the filter length are
static); frames that are not visible never reach a result through their values.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["sine_positional_encoding", "fill_nearest_visible", "fill_linear_visible",
           "temporal_filter", "extrapolate_ends", "window_roughness", "channel_roughness"]

# Added before the log of a mean squared second difference, and the value of a window with no
# run of three visible frames: far below any real motion's roughness (~1e-6 for clean MoCap).
_ROUGHNESS_FLOOR = 1e-8


def sine_positional_encoding(length: int, dim: int) -> np.ndarray:
    """(length, dim) float32 fixed sinusoids (Vaswani et al.): even channels sin, odd channels
    cos, frequencies 10000^(-2i / dim). NumPy, so it is a constant of the traced graph."""
    pos = np.arange(length, dtype=np.float64)[:, None]
    freq = np.exp(-math.log(10000.0) * np.arange(0, dim, 2, dtype=np.float64) / dim)[None]
    pe = np.zeros((length, dim), np.float64)
    pe[:, 0::2] = np.sin(pos * freq)
    pe[:, 1::2] = np.cos(pos * freq)
    return pe.astype(np.float32)


def fill_nearest_visible(values, visible, fallback):
    """values (B, T, C), visible (B, T) bool, fallback (C,) -> (B, T, C): every non-visible frame
    replaced by the nearest visible frame of the same sequence, `fallback` where none is visible.

    Ties (a gap with a visible frame at equal distance on both sides) go to the earlier frame.
    Vectorised O(T^2): argmin over frame distances with non-visible frames pushed beyond T, so
    the result is a gather from visible frames only.
    """
    T = values.shape[1]
    t = jnp.arange(T)
    dist = jnp.abs(t[:, None] - t[None, :])                           # (T, T)
    dist = jnp.where(visible[:, None, :], dist[None], T + 1)           # (B, T, T)
    src = jnp.argmin(dist, axis=-1)                                    # first minimum = earlier
    filled = jnp.take_along_axis(values, src[..., None], axis=1)       # (B, T, C)
    any_vis = jnp.any(visible, axis=1)[:, None, None]
    return jnp.where(any_vis, filled, jnp.asarray(fallback, values.dtype))


def fill_linear_visible(values, visible, fallback):
    """values (B, T, C), visible (B, T) bool, fallback (C,) -> (B, T, C), like
    `fill_nearest_visible`, but a non-visible frame t between two visible frames p < t < n gets
    values[p] + (t - p) / (n - p) * (values[n] - values[p]); before the first / after the last
    visible frame it copies that frame. Vectorised with cumulative max / min over T.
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


def temporal_filter(values, weights):
    """values (B, T, C), weights (K,) with K odd -> (B, T, C) filtered along T by the K taps
    (centred), edges padded by replicating the first / last frame.

    K is static and small, so the sum of K shifted copies is unrolled (no conv lowering needed).
    """
    K = weights.shape[0]
    r = K // 2
    padded = jnp.concatenate([jnp.repeat(values[:, :1], r, axis=1), values,
                              jnp.repeat(values[:, -1:], r, axis=1)], axis=1)
    T = values.shape[1]
    return sum(weights[k] * padded[:, k:k + T] for k in range(K))


def extrapolate_ends(values, visible, damping: float):
    """values (B, T, C), visible (B, T) bool -> (B, T, C) with the frames after the last visible
    frame e moved on by the damped last step values[e] - values[e - 1] (and those before the
    first visible frame f by values[f] - values[f + 1]): frame e + s gets
    damping (1 - damping^s) / (1 - damping) times that step added.

    Frames from f to e are unchanged; windows with no visible frame (or T = 1) are returned as
    they are. Frame indices come from a cumulative sum (no arange of T), so the ONNX export
    traces it with a symbolic window length.
    """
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


def _second_differences(values, visible):
    """(B, T-2, C) second differences along T and (B, T-2) 1.0 where all three frames are
    visible (in values' dtype)."""
    d2 = values[:, 2:] - 2.0 * values[:, 1:-1] + values[:, :-2]
    vis3 = (visible[:, 2:] & visible[:, 1:-1] & visible[:, :-2]).astype(values.dtype)
    return d2, vis3


def window_roughness(values, visible):
    """values (B, T, C), visible (B, T) bool -> (B,) log of the mean squared second difference
    over the runs of three visible frames (+ 1e-8).

    Clean MoCap is smooth (small second differences); per-frame noise is not. Windows with no
    such run get log(1e-8).
    """
    if values.shape[1] < 3:
        return jnp.full(values.shape[:1], jnp.log(_ROUGHNESS_FLOOR), values.dtype)
    d2, vis3 = _second_differences(values, visible)
    per = jnp.mean(d2 ** 2, axis=-1)                                           # (B, T-2)
    mean = jnp.sum(per * vis3, axis=1) / jnp.maximum(jnp.sum(vis3, axis=1), 1.0)
    return jnp.log(mean + _ROUGHNESS_FLOOR)


def channel_roughness(values, visible):
    """values (B, T, C), visible (B, T) bool -> ((B,) roughness, (B,) runs): the mean over
    channels of log(mean squared second difference + 1e-8) over the runs of three visible
    frames, and the number of such runs (0: no evidence, roughness log(1e-8)).

    Noise roughens every channel; fast clean motion only a few (the fast joints), which the plain
    mean of `window_roughness` lets dominate.
    """
    if values.shape[1] < 3:
        return (jnp.full(values.shape[:1], jnp.log(_ROUGHNESS_FLOOR), values.dtype),
                jnp.zeros(values.shape[:1], values.dtype))
    d2, vis3 = _second_differences(values, visible)
    runs = jnp.sum(vis3, axis=1)                                                 # (B,)
    per = jnp.einsum("btc,bt->bc", d2 ** 2, vis3) / jnp.maximum(runs, 1.0)[:, None]
    return jnp.mean(jnp.log(per + _ROUGHNESS_FLOOR), axis=-1), runs
