"""Every random draw of one training window, in JAX, from the window's own key.

The JAX twins of `data.batch_sampling` (the host's batch-wide NumPy draws) for one window, to be
vmapped over a batch inside the jitted program: the same distributions (tests/test_device_batches.py
checks them against the NumPy samplers with two-sample tests), static shapes, no Python branch on
a traced value. A window's key is fold_in(data key, its position in the training stream), so its
draws do not depend on which batch, shard or process it lands in.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from posebert_jax.config.sections import AugmentConfig, MaskConfig

__all__ = ["uniform_ints", "block_mask", "transition_mask", "window_mask", "window_eps",
           "window_times", "warp_and_reverse"]

_BIG = jnp.iinfo(jnp.int32).max


def uniform_ints(key, lo, hi, shape=()) -> jax.Array:
    """int32 uniform in [lo, hi] (inclusive), elementwise over broadcast lo, hi and `shape`."""
    lo, hi = jnp.asarray(lo, jnp.int32), jnp.asarray(hi, jnp.int32)
    shape = jnp.broadcast_shapes(jnp.shape(lo), jnp.shape(hi), tuple(shape))
    u = jax.random.uniform(key, shape)
    return lo + jnp.minimum(jnp.floor(u * (hi - lo + 1)).astype(jnp.int32), hi - lo)


def block_mask(key, n, T: int, lower: float, upper: float, *, blocks: bool = True,
               block_len: tuple[int, int] = (2, 8)) -> jax.Array:
    """(T,) float32 visibility of one window with n real frames (1 after them): the rule of
    `batch_sampling.sample_block_masks` (k masked frames uniform in [ceil(lower n), floor(upper
    n)]; a uniform subset, or blocks of uniform lengths merged until they fit, spread over the
    gaps by sorted uniform cut points)."""
    kk, ksub, klen, kcut = jax.random.split(key, 4)
    n = jnp.asarray(n, jnp.int32)
    t = jnp.arange(T)
    lo = jnp.ceil(lower * n - 1e-6).astype(jnp.int32)
    hi = jnp.floor(upper * n + 1e-6).astype(jnp.int32)
    k = uniform_ints(kk, jnp.minimum(lo, hi), hi)
    if not blocks:
        keys = jnp.where(t < n, jax.random.uniform(ksub, (T,)), jnp.inf)
        rank = jnp.argsort(jnp.argsort(keys))
        return (rank >= k).astype(jnp.float32)
    bmin, bmax = int(block_len[0]), int(block_len[1])
    nmax = T // max(bmin, 1) + 1  # enough blocks to cover any k <= T
    j = jnp.arange(nmax)
    lens = uniform_ints(klen, bmin, bmax, (nmax,))
    csum = jnp.cumsum(lens)
    nb = jnp.sum(csum < k) + 1                        # blocks until they cover k
    nb = jnp.maximum(jnp.minimum(nb, n - k + 1), 1)   # merge the last ones until they fit
    before = jnp.concatenate([jnp.zeros(1, jnp.int32), csum[:-1]])
    lens = jnp.where(j < nb - 1, lens, 0)
    lens = jnp.where(j == nb - 1, k - before[nb - 1], lens)
    before = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.cumsum(lens)[:-1]])
    free = n - k - (nb - 1)
    cuts = jnp.sort(jnp.where(j < nb, uniform_ints(kcut, 0, free, (nmax,)), _BIG))
    live = (j < nb) & (lens > 0)
    starts = jnp.where(live, cuts + before + j, T)
    ends = jnp.where(live, starts + lens, T)
    edge = jnp.zeros(T + 1, jnp.int32).at[starts].add(1).at[ends].add(-1)
    return jnp.where(jnp.cumsum(edge)[:T] > 0, 0.0, 1.0).astype(jnp.float32)


def transition_mask(key, n, T: int, context: int, gap_min: int, gap_max: int) -> jax.Array:
    """(T,) float32 in-betweening mask (context frames, a gap, one target frame), as
    `batch_sampling.sample_transition_masks`."""
    kg, ks = jax.random.split(key)
    n = jnp.asarray(n, jnp.int32)
    t = jnp.arange(T)
    g = jnp.minimum(uniform_ints(kg, gap_min, gap_max), n - 2)
    c = jnp.minimum(context, n - g - 1)
    s = uniform_ints(ks, 0, jnp.maximum(n - (c + g + 1), 0))
    vis = ((t >= s) & (t < s + c)) | (t == s + c + g)
    return jnp.where(n < 3, t == 0, vis).astype(jnp.float32)


def window_mask(key, n, T: int, cfg: MaskConfig) -> jax.Array:
    """(T,) float32 visibility mask of a window with n real frames (0 on the padding): the mask
    part of `batch_sampling.sample_masks`, tail and transition variants included."""
    n = jnp.asarray(n, jnp.int32)
    t = jnp.arange(T)
    real = (t < n).astype(jnp.float32)
    if not cfg.mask:
        return real
    kb, kt, ktl, ks, ktr = jax.random.split(key, 5)
    mask = block_mask(kb, n, T, cfg.mask_lower, cfg.mask_upper, blocks=cfg.mask_blocks,
                      block_len=(cfg.block_min, cfg.block_max)) * real
    if cfg.tail_prob > 0:
        tail = (jax.random.uniform(kt) < cfg.tail_prob) & (n > 1)
        k = jnp.minimum(uniform_ints(ktl, cfg.block_min, cfg.block_max), n - 1)
        mask = jnp.where(tail & (t >= n - k), 0.0, mask)
    if cfg.transition_prob > 0:
        swap = jax.random.uniform(ks) < cfg.transition_prob
        trans = transition_mask(ktr, n, T, cfg.transition_context, cfg.transition_min,
                                cfg.transition_max)
        mask = jnp.where(swap, trans, mask)
    return mask


def window_eps(key, T: int, J: int, cfg: MaskConfig) -> jax.Array | None:
    """(3, T, J) float32 axis-angle perturbation of one window, component first (rotation noise + random-joint
    perturbation, the laws of `batch_sampling.sample_eps`), or None when both are off."""
    kstd, kp, kn, ksel, kj = jax.random.split(key, 5)
    eps = None
    if cfg.noise and cfg.noise_std > 0:
        std = jnp.float32(cfg.noise_std)
        if cfg.noise_std_min > 0:
            std = jnp.exp(jax.random.uniform(kstd, minval=math.log(cfg.noise_std_min),
                                             maxval=math.log(cfg.noise_std)))
        if cfg.noise_prob < 1.0:
            std = std * (jax.random.uniform(kp) < cfg.noise_prob)
        eps = jax.random.normal(kn, (3, T, J)) * std
    if cfg.joint_perturb and cfg.joint_perturb_fraction > 0 and cfg.joint_perturb_std > 0:
        sel = jax.random.uniform(ksel, (T, J)) < cfg.joint_perturb_fraction
        jp = jax.random.normal(kj, (3, T, J)) * (cfg.joint_perturb_std * sel)
        eps = jp if eps is None else eps + jp
    return eps


def window_times(key, L, offset, T: int, aug: AugmentConfig, frame_step: int = 1):
    """(start time t0, speed, number of valid frames) of a window starting `offset` frames into
    an L-frame span: the rule of `batch_sampling.sample_times` (log-uniform time-warp factor with
    probability time_warp_prob, capped so the window fits; unwarped starts on a frame)."""
    kw, kf = jax.random.split(key)
    L = jnp.asarray(L, jnp.int32)
    offset = jnp.asarray(offset, jnp.float32)
    speed = jnp.float32(frame_step)
    if aug.time_warp:
        warp = jax.random.uniform(kw) < aug.time_warp_prob
        factor = jnp.exp(jax.random.uniform(kf, minval=math.log(aug.speed_min),
                                            maxval=math.log(aug.speed_max)))
        speed = jnp.where(warp, speed * factor, speed)
    speed = jnp.minimum(speed, (L - 1).astype(jnp.float32) / max(T - 1, 1))
    t0 = jnp.minimum(offset, (L - 1).astype(jnp.float32) - speed * (T - 1))
    t0 = jnp.where(speed == frame_step, jnp.round(t0), t0)
    short = L < T
    return (jnp.where(short, 0.0, jnp.maximum(t0, 0.0)), jnp.where(short, 1.0, speed),
            jnp.minimum(L, T))


def warp_and_reverse(t0, speed, L, nvalid, T: int, reverse):
    """Source frames (in the span) and weights of one window: (i0, i1 (T,) int32, w (T,)
    float32), frame t = slerp(src[i0], src[i1], w); padding repeats the last frame; a reversed
    window plays its valid frames backwards (`batch_sampling.warp_and_reverse`)."""
    L = jnp.asarray(L, jnp.int32)
    nvalid = jnp.asarray(nvalid, jnp.int32)
    t = jnp.arange(T)
    times = jnp.clip(t0 + speed * t.astype(jnp.float32), 0.0, (L - 1).astype(jnp.float32))
    i0 = jnp.floor(times).astype(jnp.int32)
    i1 = jnp.minimum(i0 + 1, L - 1)
    w = times - i0.astype(jnp.float32)
    short = nvalid < T
    pad = jnp.minimum(t, nvalid - 1)
    i0, i1 = jnp.where(short, pad, i0), jnp.where(short, pad, i1)
    w = jnp.where(short, 0.0, w)
    r = jnp.where(reverse, jnp.clip(nvalid - 1 - t, 0, None), t)
    return i0[r], i1[r], w[r]
