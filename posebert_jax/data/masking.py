"""Masks and perturbations of the training inputs: pure NumPy functions of an np.random.Generator.

PoseBERT is trained by masked modelling plus denoising (paper, "Training"): a random fraction of
frames is hidden (optionally in contiguous blocks), rotations get Gaussian axis-angle noise, some
frames are replaced by poses of another sequence of the batch, and random joints are perturbed;
keypoint inputs can get Gaussian noise on the joints. Each perturbation is a pure function
``f(rng, x, ...) -> new array`` that never modifies its input (targets stay clean: the pipeline
keeps the clean arrays as targets and perturbs copies), and each is switched on/off on its own in
`MaskConfig` (the paper's ablations).

Noise model: ``R_noisy = R @ exp([eps]_x)`` with ``eps ~ N(0, std^2 I_3)`` per joint and frame,
i.e. the noise is a rotation in the joint's own (child) frame. Its geodesic distance to R is
exactly ``|eps|`` whatever the pose, and for small angles it equals adding ``eps`` to the
axis-angle vector (the paper's "Gaussian noise on axis-angle") up to the Jacobian of the
exponential map, which is the identity at the rest pose.
"""
from __future__ import annotations


import numpy as np

from posebert_jax.config.sections import MaskConfig
from posebert_jax.maths.np_rotations import rotvec_to_rotmat

__all__ = [ "sample_mask", "rotation_noise", "perturb_random_joints",
           "replace_with_other_sequence", "keypoint_noise",
           "sample_rotation_noise", "sample_joint_perturbation", "apply_rotation_noise",
           "sample_window_perturbation", "sample_transition_mask"]


def sample_mask(rng: np.random.Generator, T: int, lower: float = 0.0, upper: float = 0.25, *,
                blocks: bool = True, block_len: tuple[int, int] = (2, 8)) -> np.ndarray:
    """(T,) float32 visibility mask, 1 = visible, 0 = masked.

    The number of masked frames k is uniform over the integers in [ceil(lower T), floor(upper T)]
    (so the masked fraction k / T always lies within [lower, upper]; when that range holds no
    integer, as for tiny T, k = floor(upper T) is used). Without blocks the k frames
    are a uniform random subset. With blocks they form runs whose lengths are drawn uniformly in
    ``block_len`` (the last run is cut to make exactly k), separated by at least one visible frame
    and placed uniformly at random.
    """
    T = int(T)
    mask = np.ones(T, np.float32)
    if T <= 0:
        return mask
    lo, hi = int(np.ceil(lower * T - 1e-9)), int(np.floor(upper * T + 1e-9))
    if hi < lo:
        lo = hi
    k = int(rng.integers(lo, hi + 1)) if hi > lo else lo
    if k <= 0:
        return mask
    if not blocks:
        mask[rng.choice(T, size=k, replace=False)] = 0.0
        return mask
    bmin, bmax = block_len
    # draw block lengths until they cover k frames, cut the last one
    lens = rng.integers(bmin, bmax + 1, size=k // max(bmin, 1) + 1)
    csum = np.cumsum(lens)
    nb = int(np.searchsorted(csum, k) + 1)
    lens = lens[:nb].copy()
    lens[-1] = k - (csum[nb - 2] if nb > 1 else 0)
    # at least one visible frame between blocks; merge blocks while they cannot fit
    while nb > 1 and T - k < nb - 1:
        lens = np.concatenate([lens[:-2], [lens[-2] + lens[-1]]])
        nb -= 1
    free = T - k - (nb - 1)
    # random composition of `free` spare frames into nb + 1 gaps (stars and bars)
    cuts = np.sort(rng.integers(0, free + 1, size=nb))
    gaps = np.diff(np.concatenate([[0], cuts, [free]]))
    # block i starts after the first i + 1 gaps, the first i blocks and i separating frames
    starts = np.cumsum(gaps[:nb]) + np.concatenate([[0], np.cumsum(lens[:-1])]) + np.arange(nb)
    idx = np.concatenate([np.arange(s, s + n) for s, n in zip(starts, lens)])
    mask[idx] = 0.0
    return mask


def sample_transition_mask(rng: np.random.Generator, T: int, context: int, gap_min: int,
                           gap_max: int) -> np.ndarray:
    """(T,) float32 in-betweening mask: `context` visible frames from a uniform start, then a gap
    of n masked frames, n uniform in [gap_min, gap_max], then one visible target frame; all other
    frames masked. Cut to fit T: the gap first (to at least 1 frame if T allows), then the
    context (to 1); T < 2 gives one visible frame."""
    T = int(T)
    mask = np.zeros(T, np.float32)
    if T < 3:
        mask[:1] = 1.0
        return mask
    n = min(int(rng.integers(gap_min, gap_max + 1)), T - 2)
    c = min(context, T - n - 1)
    start = int(rng.integers(0, T - (c + n + 1) + 1))
    mask[start:start + c] = 1.0
    mask[start + c + n] = 1.0
    return mask


def sample_rotation_noise(rng: np.random.Generator, shape: tuple[int, ...], std: float
                          ) -> np.ndarray:
    """Axis-angle noise (*shape, 3) float32, eps ~ N(0, std^2) per component."""
    return rng.normal(0.0, std, size=tuple(shape) + (3,)).astype(np.float32)


def sample_joint_perturbation(rng: np.random.Generator, shape: tuple[int, ...], fraction: float,
                              std: float) -> np.ndarray:
    """Sparse axis-angle perturbation (*shape, 3): each entry (e.g. (frame, joint)) is, with
    probability ``fraction``, N(0, std^2) per component, else 0."""
    sel = rng.random(tuple(shape)) < fraction
    eps = rng.normal(0.0, std, size=tuple(shape) + (3,)).astype(np.float32)
    return eps * sel[..., None]


def apply_rotation_noise(rotmats: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """``R @ exp(eps)``: rotmats (..., 3, 3), axis-angle eps (..., 3) -> a new float32 array."""
    return np.asarray(rotmats, np.float32) @ rotvec_to_rotmat(np.asarray(eps, np.float32))


def rotation_noise(rng: np.random.Generator, rotmats: np.ndarray, std: float) -> np.ndarray:
    """``R @ exp(eps)``, eps ~ N(0, std^2) axis-angle, independently per (..., joint) of (..., 3, 3).

    Returns a new float32 array (the input is untouched); std = 0 returns a copy.
    """
    rotmats = np.asarray(rotmats, dtype=np.float32)
    if std <= 0:
        return rotmats.copy()
    return apply_rotation_noise(rotmats, sample_rotation_noise(rng, rotmats.shape[:-2], std))


def perturb_random_joints(rng: np.random.Generator, rotmats: np.ndarray, fraction: float,
                          std: float) -> np.ndarray:
    """Each (frame, joint) of rotmats (..., J, 3, 3) is, with probability ``fraction``, rotated by
    ``exp(eps)``, eps ~ N(0, std^2) (a large, sparse error like a per-frame estimator's flipped
    limb). Returns a new float32 array."""
    rotmats = np.asarray(rotmats, dtype=np.float32)
    if fraction <= 0 or std <= 0:
        return rotmats.copy()
    return apply_rotation_noise(
        rotmats, sample_joint_perturbation(rng, rotmats.shape[:-2], fraction, std))


def replace_with_other_sequence(rng: np.random.Generator, poses: np.ndarray, fraction: float
                                ) -> tuple[np.ndarray, np.ndarray]:
    """Batch-level: each frame (b, t) of poses (B, T, ...) is, with probability ``fraction``,
    replaced by the pose of a random frame of another sequence b' != b of the batch (with B = 1,
    by a random other frame of the same sequence).

    Returns (new poses (copy), replaced (B, T) bool).
    """
    poses = np.asarray(poses)
    B, T = poses.shape[:2]
    out = poses.copy()
    if fraction <= 0:
        return out, np.zeros((B, T), bool)
    sel = rng.random((B, T)) < fraction
    n = int(sel.sum())
    if n == 0:
        return out, sel
    b, t = np.nonzero(sel)
    if B > 1:
        b2 = (b + rng.integers(1, B, size=n)) % B  # uniform over the other B - 1 sequences
        t2 = rng.integers(0, T, size=n)
    else:
        b2 = b
        t2 = (t + rng.integers(1, max(T, 2), size=n)) % T
    out[b, t] = poses[b2, t2]
    return out, sel


def keypoint_noise(rng: np.random.Generator, positions: np.ndarray, std: float) -> np.ndarray:
    """positions (..., 3) + N(0, std^2) per coordinate (a new float32 array)."""
    positions = np.asarray(positions, dtype=np.float32)
    if std <= 0:
        return positions.copy()
    return positions + rng.normal(0.0, std, size=positions.shape).astype(np.float32)


def sample_window_perturbation(rng: np.random.Generator, T: int, J: int, num_valid: int,
                               cfg: MaskConfig) -> tuple[np.ndarray, np.ndarray]:
    """The per-window random part of the perturbations of a (T, J) window.

    Returns (eps (T, J, 3) float32 axis-angle: Gaussian noise plus the sparse random-joint
    perturbation, whichever are on; mask (T,) float32 drawn over the first ``num_valid`` real
    frames, 0 on the padding; with ``tail_prob`` its last frames masked too). The one-window
    definition of these draws: the pipeline draws a whole batch at once with
    `batch_sampling.sample_eps` / `sample_masks`, which follow the same distributions.
    """
    eps = np.zeros((T, J, 3), np.float32)
    if cfg.noise and cfg.noise_std > 0 and (cfg.noise_prob >= 1.0 or rng.random() < cfg.noise_prob):
        std = cfg.noise_std
        if cfg.noise_std_min > 0:   # (drawn only then: default streams stay bit-identical)
            std = float(np.exp(rng.uniform(np.log(cfg.noise_std_min), np.log(cfg.noise_std))))
        eps += sample_rotation_noise(rng, (T, J), std)
    if cfg.joint_perturb and cfg.joint_perturb_fraction > 0 and cfg.joint_perturb_std > 0:
        eps += sample_joint_perturbation(rng, (T, J), cfg.joint_perturb_fraction,
                                         cfg.joint_perturb_std)
    mask = np.zeros(T, np.float32)
    if cfg.mask:
        mask[:num_valid] = sample_mask(rng, num_valid, cfg.mask_lower, cfg.mask_upper,
                                       blocks=cfg.mask_blocks,
                                       block_len=(cfg.block_min, cfg.block_max))
        # (drawn only when on: default streams stay bit-identical)
        if cfg.tail_prob > 0 and num_valid > 1 and rng.random() < cfg.tail_prob:
            k = min(int(rng.integers(cfg.block_min, cfg.block_max + 1)), num_valid - 1)
            mask[num_valid - k:num_valid] = 0.0
        if cfg.transition_prob > 0 and rng.random() < cfg.transition_prob:
            mask[:num_valid] = sample_transition_mask(rng, num_valid, cfg.transition_context,
                                                      cfg.transition_min, cfg.transition_max)
    else:
        mask[:num_valid] = 1.0
    return eps, mask
