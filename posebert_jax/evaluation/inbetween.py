"""The LAFAN1 transition benchmark (Harvey et al. 2020), on our splits (`tasks.run_tasks`'s
``inbetween`` task).

Facts from the public ubisoft-laforge-animation-dataset code: test windows of 65 frames every
40, each centred on its mean root position (horizontal plane) and turned about the up axis so
that the root's forward (its local +Y in the LAFAN1 rig) points to +X at the last of 10 context
frames; transitions of 5 / 15 / 30 frames, then one target frame; L2Q on global quaternions, L2P
on global positions normalised by the mean / std of the training set's windows (50 frames every
20, treated the same way), NPSS on global quaternions, all over the transition frames; the
Zero-Velocity (hold the last context frame) and Interpolation (slerp the local rotations, lerp
the root) baselines on the same windows. PoseBERT sees the context and the target frame, the
rest masked; it regresses rotations only, so its root path is the interpolation's lerp.
Quaternion signs as in that code: every track continuous in time, a prediction's starting from
the context, and no per-frame flip toward the ground truth (a joint turned more than 180 degrees
away counts as far); the sign-aligned scores are reported beside them as `*_aligned`.
"""
from __future__ import annotations

import numpy as np

from posebert_jax.evaluation import baselines, metrics
from posebert_jax.evaluation.evaluate import SequenceModel
from posebert_jax.maths import np_rotations as npr
from posebert_jax.maths.skeleton import Skeleton

__all__ = ["INBETWEEN_LENGTHS", "inbetween", "lafan_windows", "canonicalise_windows",
           "lafan_position_stats", "yaw_to_x"]

INBETWEEN_LENGTHS = (5, 15, 30)
_AXES = {"x": 0, "y": 1, "z": 2}


def lafan_windows(sequences, roots, window: int, offset: int):
    """The benchmark's sliding windows: starts 0, offset, ... while start + window < n
    (the official extractor's bound) -> (W, window, J, 3, 3), (W, window, 3)."""
    rots, trs = [], []
    for rot, root in zip(sequences, roots):
        i = 0
        while i + window < len(rot):
            rots.append(rot[i:i + window])
            trs.append(root[i:i + window])
            i += offset
    if not rots:
        return None, None
    return np.stack(rots).astype(np.float64), np.stack(trs).astype(np.float64)


def yaw_to_x(forward: np.ndarray, up_axis: str = "y") -> np.ndarray:
    """(..., 3) directions -> (..., 3, 3) rotations about the up axis taking each direction's
    horizontal part to +X (the identity for a vertical direction)."""
    u = np.zeros(3)
    u[_AXES[up_axis]] = 1.0
    f = forward - np.sum(forward * u, -1, keepdims=True) * u
    x = np.array([1.0, 0.0, 0.0])
    if up_axis == "x":
        raise ValueError("inbetween.yaw_to_x: +X cannot be the facing direction when X is up")
    # signed angle from f to x about u
    ang = np.arctan2(np.sum(np.cross(f, x) * u, -1), np.sum(f * x, -1))
    return npr.axis_angle_rotmat(ang, _AXES[up_axis])


def canonicalise_windows(rot: np.ndarray, root: np.ndarray, skeleton: Skeleton, *,
                         n_past: int = 10, up_axis: str = "y",
                         forward_axis=(0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Windows (W, L, J, 3, 3), root translations (W, L, 3) -> centred on the window's mean
    root position in the horizontal plane, and turned about the up axis so the root's
    `forward_axis` (its local +Y for the LAFAN1 rig, as the benchmark uses) points to +X at frame
    n_past - 1. Only the root joint's rotation and position change."""
    off0 = np.asarray(skeleton.offsets[0], np.float64)
    p = root + off0                                           # (W, L, 3) root joint
    up = _AXES[up_axis]
    horiz = [a for a in range(3) if a != up]
    p = p.copy()
    p[..., horiz] -= p[..., horiz].mean(axis=1, keepdims=True)
    fwd = np.einsum("wab,b->wa", rot[:, n_past - 1, 0], np.asarray(forward_axis, np.float64))
    Q = yaw_to_x(fwd, up_axis)                                # (W, 3, 3)
    rot = rot.copy()
    rot[:, :, 0] = np.einsum("wab,wtbc->wtac", Q, rot[:, :, 0])
    p = np.einsum("wab,wtb->wta", Q, p)
    return rot, p - off0


def _global_quats(G: np.ndarray) -> np.ndarray:
    """(W, L, J, 3, 3) global rotations -> (W, L, J, 4) quaternions, continuous in time (each
    frame's sign chosen closest to the previous frame's, as the benchmark's data are)."""
    q = npr.rotmat_to_quat(G)
    dots = np.sum(q[:, 1:] * q[:, :-1], -1)                   # (W, L-1, J)
    flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=1)
    q[:, 1:] *= flips[..., None]
    return q


def lafan_position_stats(sequences, roots, skeleton: Skeleton, *, window: int = 50,
                         offset: int = 20, n_past: int = 10, up_axis: str = "y",
                         forward_axis=(0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std (J, 3) of the global joint positions of the training windows (50 frames
    every 20, canonicalised like the test windows): L2P's normalisation."""
    rot, root = lafan_windows(sequences, roots, window, offset)
    if rot is None:
        raise ValueError(f"inbetween.lafan_position_stats: no training sequence longer than {window} frames")
    rot, root = canonicalise_windows(rot, root, skeleton, n_past=n_past, up_axis=up_axis,
                                     forward_axis=forward_axis)
    _, P = npr.forward_kinematics(rot, skeleton.offsets, skeleton.parents, root)
    P = P.reshape(-1, *P.shape[-2:])
    std = P.std(0)
    return P.mean(0), np.where(std > 1e-8, std, 1.0)  # a constant coordinate: left unscaled


def _continuous_from(q: np.ndarray, ref: np.ndarray, anchor: int) -> np.ndarray:
    """(W, L, J, 4) quaternions made continuous in time, each (window, joint) track signed so
    that frame `anchor` agrees with `ref`'s: the signs the benchmark's predictions carry (its
    slerp starts at the last context frame's quaternion and moves continuously from there)."""
    q = q.copy()
    dots = np.sum(q[:, 1:] * q[:, :-1], -1)
    q[:, 1:] *= np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=1)[..., None]
    flip = np.sum(q[:, anchor] * ref[:, anchor], -1) < 0              # (W, J)
    return np.where(flip[:, None, :, None], -q, q)


def _l2q_as_released(q: np.ndarray, gt_q: np.ndarray) -> float:
    """L2Q with no sign alignment: mean over windows and frames of the per-frame L2 norm over
    all joints' quaternion components (the benchmark's released code)."""
    return float(np.mean(np.sqrt(np.sum((q - gt_q) ** 2, axis=(-2, -1)))))


def _transition_scores(rot, root, gt_q, gt_P, skeleton, trans, mean, std) -> dict:
    """Scores of one method over the transition frames. ``l2q`` / ``npss``: the benchmark's
    released convention (quaternions continuous in time from the context, never flipped per
    frame toward the ground truth); ``l2q_aligned`` / ``npss_aligned``: each frame's
    quaternion flipped to the ground truth's hemisphere first, which can only lower them."""
    G, P = npr.forward_kinematics(rot, skeleton.offsets, skeleton.parents, root)
    q = npr.rotmat_to_quat(G)
    q_released = _continuous_from(q, gt_q, trans.start - 1)
    q_aligned = metrics.align_quat_signs(q, gt_q)
    W, n = len(rot), trans.stop - trans.start

    def flat(x):
        return x[:, trans].reshape(W, n, -1)
    return {"l2q": _l2q_as_released(q_released[:, trans], gt_q[:, trans]),
            "l2p": float(metrics.l2p(P[:, trans], gt_P[:, trans], mean, std)),
            "npss": metrics.npss(flat(gt_q), flat(q_released)),
            "mpjpe": 1000.0 * float(metrics.mpjpe(P[:, trans], gt_P[:, trans])),
            "l2q_aligned": float(metrics.l2q(q_aligned[:, trans], gt_q[:, trans])),
            "npss_aligned": metrics.npss(flat(gt_q), flat(q_aligned))}


def inbetween(test_sequences, test_roots, train_sequences, train_roots, skeleton: Skeleton,
              model: SequenceModel | None, *, lengths=INBETWEEN_LENGTHS, n_past: int = 10,
              window: int = 65, offset: int = 40, up_axis: str = "y",
              forward_axis=(0.0, 1.0, 0.0), stats=None) -> dict:
    """The LAFAN1 transition benchmark (see the module docstring) on our splits.

    Returns {"rows": [{"length", "posebert": {"l2q", "l2p", "npss", "mpjpe", "l2q_aligned",
    "npss_aligned"} or None, "interp": {...}, "zero_vel": {...}}], "windows", "not_measurable":
    [...], ...}; mpjpe in mm on global positions (root trajectory included); l2q / npss as the
    benchmark's released code computes them, the *_aligned ones with per-frame sign alignment
    (see `_transition_scores`)."""
    rot, root = lafan_windows(test_sequences, test_roots, window, offset)
    if rot is None:
        raise ValueError(f"tasks.inbetween: no test sequence longer than {window} frames")
    rot, root = canonicalise_windows(rot, root, skeleton, n_past=n_past, up_axis=up_axis,
                                     forward_axis=forward_axis)
    mean, std = stats if stats is not None else lafan_position_stats(
        train_sequences, train_roots, skeleton, n_past=n_past, up_axis=up_axis,
        forward_axis=forward_axis)
    rows, skipped = [], []
    for n in lengths:
        L = n_past + n + 1
        if L > window:
            raise ValueError(f"tasks.inbetween: a transition of {n} needs {L} frames > window {window}")
        r, t = rot[:, :L], root[:, :L]
        G, P = npr.forward_kinematics(r, skeleton.offsets, skeleton.parents, t)
        gt_q = _global_quats(G)
        trans = slice(n_past, n_past + n)
        mask = np.zeros((len(r), L), np.float32)
        mask[:, :n_past] = 1.0
        mask[:, -1] = 1.0
        interp_rot = baselines.fill_slerp(r, mask)
        interp_root = baselines.fill_linear(t, mask, axis=1)
        zv_rot, zv_root = r.copy(), t.copy()
        zv_rot[:, trans] = r[:, n_past - 1:n_past]
        zv_root[:, trans] = t[:, n_past - 1:n_past]
        row = {"length": n,
               "interp": _transition_scores(interp_rot, interp_root, gt_q, P, skeleton, trans, mean, std),
               "zero_vel": _transition_scores(zv_rot, zv_root, gt_q, P, skeleton, trans, mean, std),
               "posebert": None}
        if model is not None and L <= model.window and not model.camera:
            pb = model.run_windows(r.astype(np.float32), t.astype(np.float32), mask).astype(np.float64)
            row["posebert"] = _transition_scores(pb, interp_root, gt_q, P, skeleton, trans, mean, std)
        elif model is not None:
            skipped.append(n)
        rows.append(row)
    return {"rows": rows, "windows": int(len(rot)), "not_measurable": skipped,
            "protocol": f"{window}-frame windows every {offset}, {n_past} context frames, one "
                        "target frame; L2P normalised by the train split's 50-frame windows "
                        "every 20; PoseBERT's root path = linear interpolation; L2Q / NPSS without "
                        "per-frame quaternion sign alignment (the released code), aligned ones "
                        "beside them"}
