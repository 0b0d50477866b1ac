"""Every random draw of a training batch at once: array ops over the batch, no loop over windows.

Each function takes one np.random.Generator (the batch's) and per-window arrays, and draws from
the same distributions as the per-window reference functions of `masking` (`sample_mask`,
`sample_transition_mask`, `sample_window_perturbation`) and the window timing rule documented
in `pipeline`; the streams differ, the distributions do not (tests/test_batch_sampling.py checks
them against each other). Why: NumPy costs ~µs per call whatever the array size, so 32 windows
drawn one by one cost 32x the calls of one batch-wide draw.
"""
from __future__ import annotations

import math

import numpy as np

from posebert_jax.config.sections import AugmentConfig, MaskConfig

__all__ = ["sample_masks", "sample_block_masks", "sample_transition_masks", "sample_eps",
           "sample_times", "warp_and_reverse"]


def _uniform_ints(rng: np.random.Generator, lo, hi) -> np.ndarray:
    """Integers uniform in [lo, hi] (inclusive), elementwise over broadcast arrays."""
    lo, hi = np.asarray(lo, np.int64), np.asarray(hi, np.int64)
    return lo + np.floor(rng.random(np.broadcast(lo, hi).shape) * (hi - lo + 1)).astype(np.int64)


def sample_block_masks(rng: np.random.Generator, n: np.ndarray, T: int, lower: float,
                       upper: float, *, blocks: bool = True,
                       block_len: tuple[int, int] = (2, 8)) -> np.ndarray:
    """(B, T) float32: row b is `masking.sample_mask` over its first n[b] frames, 1 after them.

    k (masked frames) uniform in [ceil(lower n), floor(upper n)]; without blocks a uniform subset
    of k frames; with blocks, lengths uniform in ``block_len`` until they cover k (the last cut),
    the last blocks merged while they cannot be separated by one visible frame, and the spare
    frames spread over the gaps by sorted uniform cut points.
    """
    n = np.asarray(n, np.int64)
    B = n.shape[0]
    t = np.arange(T)
    lo = np.ceil(lower * n - 1e-9).astype(np.int64)
    hi = np.floor(upper * n + 1e-9).astype(np.int64)
    lo = np.minimum(lo, hi)
    k = _uniform_ints(rng, lo, hi)
    if not blocks:
        keys = np.where(t < n[:, None], rng.random((B, T)), np.inf)
        rank = np.argsort(np.argsort(keys, axis=1), axis=1)
        return (rank >= k[:, None]).astype(np.float32)
    bmin, bmax = int(block_len[0]), int(block_len[1])
    nmax = T // max(bmin, 1) + 1  # enough blocks to cover any k <= T
    lens = _uniform_ints(rng, np.full((B, nmax), bmin), bmax)
    csum = np.cumsum(lens, axis=1)
    nb = (csum < k[:, None]).sum(1) + 1            # blocks until they cover k
    nb = np.maximum(np.minimum(nb, n - k + 1), 1)  # merge the last ones until they fit
    j = np.arange(nmax)
    before = np.concatenate([np.zeros((B, 1), np.int64), csum[:, :-1]], 1)  # frames before block j
    lens = np.where(j < nb[:, None] - 1, lens, 0)
    last = k - np.take_along_axis(before, (nb - 1)[:, None], 1)[:, 0]
    lens[np.arange(B), nb - 1] = last
    before = np.concatenate([np.zeros((B, 1), np.int64), np.cumsum(lens, 1)[:, :-1]], 1)
    free = n - k - (nb - 1)
    cuts = np.where(j < nb[:, None], _uniform_ints(rng, np.zeros((B, nmax), np.int64),
                                                  free[:, None]), np.iinfo(np.int64).max)
    cuts = np.sort(cuts, axis=1)
    live = (j < nb[:, None]) & (lens > 0)
    starts = np.where(live, cuts + before + j, T)
    ends = np.where(live, starts + lens, T)
    edge = np.zeros((B, T + 1), np.int64)
    rows = np.broadcast_to(np.arange(B)[:, None], starts.shape)
    # live starts (and ends) are distinct within a row; the dead ones all land on column T
    edge[rows, starts] += 1
    edge[rows, ends] -= 1
    masked = np.cumsum(edge, 1)[:, :T] > 0
    return np.where(masked, 0.0, 1.0).astype(np.float32)


def sample_transition_masks(rng: np.random.Generator, n: np.ndarray, T: int, context: int,
                            gap_min: int, gap_max: int) -> np.ndarray:
    """(B, T) float32: row b is `masking.sample_transition_mask` over its first n[b] frames, 0
    after them."""
    n = np.asarray(n, np.int64)
    t = np.arange(T)[None, :]
    g = np.minimum(_uniform_ints(rng, np.full(n.shape, gap_min), gap_max), n - 2)
    c = np.minimum(context, n - g - 1)
    start = _uniform_ints(rng, np.zeros_like(n), np.maximum(n - (c + g + 1), 0))
    s, c, g = start[:, None], c[:, None], g[:, None]
    vis = ((t >= s) & (t < s + c)) | (t == s + c + g)
    vis = np.where((n < 3)[:, None], t == 0, vis)
    return vis.astype(np.float32)


def sample_masks(rng: np.random.Generator, n: np.ndarray, T: int, cfg: MaskConfig) -> np.ndarray:
    """(B, T) float32 visibility masks of windows with n[b] real frames (0 on the padding): the
    mask part of `masking.sample_window_perturbation`, tail and transition variants included."""
    n = np.asarray(n, np.int64)
    B = n.shape[0]
    t = np.arange(T)[None, :]
    real = t < n[:, None]
    if not cfg.mask:
        return real.astype(np.float32)
    mask = sample_block_masks(rng, n, T, cfg.mask_lower, cfg.mask_upper, blocks=cfg.mask_blocks,
                              block_len=(cfg.block_min, cfg.block_max)) * real
    if cfg.tail_prob > 0:
        tail = (rng.random(B) < cfg.tail_prob) & (n > 1)
        k = np.minimum(_uniform_ints(rng, np.full(B, cfg.block_min), cfg.block_max), n - 1)
        mask = np.where(tail[:, None] & (t >= (n - k)[:, None]), 0.0, mask)
    if cfg.transition_prob > 0:
        swap = rng.random(B) < cfg.transition_prob
        trans = sample_transition_masks(rng, n, T, cfg.transition_context, cfg.transition_min,
                                        cfg.transition_max)
        mask = np.where(swap[:, None], trans, mask)
    return mask.astype(np.float32)


def sample_eps(rng: np.random.Generator, B: int, T: int, J: int, cfg: MaskConfig
               ) -> np.ndarray | None:
    """(B, T, J, 3) float32 axis-angle perturbation (rotation noise + random-joint perturbation,
    as `masking.sample_window_perturbation`), or None when both are off.

    Noise: a window is noisy with probability noise_prob, its std noise_std, or log-uniform in
    [noise_std_min, noise_std] when noise_std_min > 0; eps ~ N(0, std^2) per component. Joint
    perturbation: each (frame, joint) with probability joint_perturb_fraction gets an extra
    N(0, joint_perturb_std^2) per component.
    """
    eps = None
    if cfg.noise and cfg.noise_std > 0:
        std = np.full(B, cfg.noise_std, np.float32)
        if cfg.noise_std_min > 0:
            std = np.exp(rng.uniform(math.log(cfg.noise_std_min), math.log(cfg.noise_std),
                                     B)).astype(np.float32)
        if cfg.noise_prob < 1.0:
            std = std * (rng.random(B) < cfg.noise_prob)
        noisy = np.flatnonzero(std > 0)
        if noisy.size:  # normals only for the noisy windows (the others stay exactly clean)
            eps = np.zeros((B, T, J, 3), np.float32)
            eps[noisy] = (rng.standard_normal((noisy.size, T, J, 3), np.float32)
                          * std[noisy, None, None, None])
    if cfg.joint_perturb and cfg.joint_perturb_fraction > 0 and cfg.joint_perturb_std > 0:
        sel = rng.random((B, T, J), np.float32) < cfg.joint_perturb_fraction
        jp = rng.standard_normal((B, T, J, 3), np.float32) * (cfg.joint_perturb_std * sel[..., None])
        eps = jp if eps is None else eps + jp
    return eps


def sample_times(rng: np.random.Generator, L: np.ndarray, offset: np.ndarray, T: int,
                 aug: AugmentConfig, frame_step: int = 1
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per window of an L[b]-frame span whose window starts at offset[b]: (start time t0 (B,),
    speed (B,), number of valid frames (B,)).

    Spans shorter than T play as they are (t0 0, speed 1, L valid frames, padded). Else speed =
    frame_step, times a log-uniform factor in [speed_min, speed_max] with probability
    time_warp_prob (time_warp on), capped so the window fits the span; t0 = the window start,
    moved back if the window would run past the span, rounded to a frame at the unwarped speed.
    """
    L = np.asarray(L, np.int64)
    offset = np.asarray(offset, np.float64)
    B = L.shape[0]
    speed = np.full(B, float(frame_step))
    if aug.time_warp:
        warp = rng.random(B) < aug.time_warp_prob
        factor = np.exp(rng.uniform(math.log(aug.speed_min), math.log(aug.speed_max), B))
        speed = np.where(warp, speed * factor, speed)
    speed = np.minimum(speed, (L - 1) / max(T - 1, 1))
    t0 = np.minimum(offset, (L - 1) - speed * (T - 1))
    t0 = np.where(speed == frame_step, np.round(t0), t0)
    short = L < T
    t0 = np.where(short, 0.0, np.maximum(t0, 0.0))
    speed = np.where(short, 1.0, speed)
    return t0, speed, np.minimum(L, T)


def warp_and_reverse(t0: np.ndarray, speed: np.ndarray, L: np.ndarray, nvalid: np.ndarray,
                     T: int, reverse: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source frames (in each span) and weights of every window: (i0, i1 (B, T) int64, w (B, T)
    float32), frame t = slerp(src[i0], src[i1], w) at times t0 + speed t (`augment.warp_indices`);
    padded windows repeat their last frame; reversed windows (reverse (B,) bool) play their valid
    frames backwards (`augment.time_reverse`)."""
    L = np.asarray(L, np.int64)
    nvalid = np.asarray(nvalid, np.int64)
    t = np.arange(T)
    times = np.clip(t0[:, None] + speed[:, None] * t, 0.0, (L - 1)[:, None])
    i0 = np.floor(times).astype(np.int64)
    i1 = np.minimum(i0 + 1, (L - 1)[:, None])
    w = (times - i0).astype(np.float32)
    short = (nvalid < T)[:, None]
    pad = np.minimum(t[None, :], (nvalid - 1)[:, None])
    i0, i1 = np.where(short, pad, i0), np.where(short, pad, i1)
    w = np.where(short, np.float32(0.0), w)
    r = np.where(reverse[:, None], np.clip((nvalid - 1)[:, None] - t, 0, None), t)
    return (np.take_along_axis(i0, r, 1), np.take_along_axis(i1, r, 1),
            np.take_along_axis(w, r, 1))
