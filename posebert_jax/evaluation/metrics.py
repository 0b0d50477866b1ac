"""Pose-sequence metrics in NumPy (MPJPE, PA-MPJPE, accel error, PCK3D, rotation error).

Conventions shared by every function here:

* Positions are ``(..., J, 3)`` (J joints or, for :func:`mpvpe`, V vertices). The leading dims
  ``(...)`` are "frame dims" (e.g. ``(B, T)``); every metric is first computed per frame
  (averaged over joints), then averaged over frames.
* ``valid`` (optional) are per-frame weights broadcastable to the frame dims (``pred.shape[:-2]``,
  e.g. ``(B, T)`` or ``(T,)``); 0 drops a frame (padding), 1 keeps it. The result is the
  weighted mean ``sum(w * e) / sum(w)``; all-zero weights give ``nan``.
* ``reduce=False`` returns the per-frame values (frame dims shape) and ignores ``valid``.
* Results are in the input units (metres in, metres out); :func:`pose_metrics` converts to mm.
* Computation is in float64 whatever the input dtype (small arrays; avoids float32 SVD noise).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "root_relative",
    "procrustes_align",
    "mpjpe",
    "mpvpe",
    "pa_mpjpe",
    "accel_error",
    "pck3d",
    "pa_pck3d",
    "rotation_error",
    "pose_metrics",
    "align_quat_signs",
    "l2q",
    "l2p",
    "npss",
]


# --------------------------------------------------------------------------- helpers


def _check_pair(name: str, pred, gt, tail: tuple[int | None, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Cast to float64 and check ``pred.shape == gt.shape`` ending in ``tail`` (None = any)."""
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"metrics.{name}: pred shape {pred.shape} != gt shape {gt.shape}")
    k = len(tail)
    if pred.ndim < k or any(t is not None and s != t for s, t in zip(pred.shape[-k:], tail)):
        want = "(..., " + ", ".join("N" if t is None else str(t) for t in tail) + ")"
        raise ValueError(f"metrics.{name}: expected arrays of shape {want}, got {pred.shape}")
    return pred, gt


def _reduce(name: str, per_frame: np.ndarray, valid, reduce: bool):
    """Weighted mean of per-frame values over all frame dims (see module docstring)."""
    if not reduce:
        return per_frame
    if valid is None:
        return float(per_frame.mean()) if per_frame.size else float("nan")
    w = np.asarray(valid, dtype=np.float64)
    try:
        w = np.broadcast_to(w, per_frame.shape)
    except ValueError:
        raise ValueError(
            f"metrics.{name}: valid shape {w.shape} does not broadcast to the frame dims "
            f"{per_frame.shape}"
        ) from None
    total = w.sum()
    if total <= 0:
        return float("nan")
    return float((per_frame * w).sum() / total)


def root_relative(positions, root: int = 0) -> np.ndarray:
    """Subtract joint ``root``'s position: ``(..., J, 3) -> (..., J, 3)`` (root becomes 0)."""
    p = np.asarray(positions)
    if p.ndim < 2 or p.shape[-1] != 3:
        raise ValueError(f"metrics.root_relative: expected (..., J, 3), got {p.shape}")
    return p - p[..., root : root + 1, :]


def procrustes_align(pred, gt) -> np.ndarray:
    """Per-frame similarity (scale, rotation, translation) alignment of ``pred`` onto ``gt``.

    ``pred, gt (..., J, 3) -> (..., J, 3)``: ``s * R @ pred_j + t`` minimising the squared
    distance to ``gt`` (Umeyama 1991), ``R`` a proper rotation (det +1: a reflection is
    never used, the smallest singular direction is flipped instead). Batched SVD, no loops.
    A frame whose ``pred`` joints all coincide gets ``s = 0`` (aligned to gt's centroid).
    """
    pred, gt = _check_pair("procrustes_align", pred, gt, (None, 3))
    mu_x = pred.mean(axis=-2, keepdims=True)
    mu_y = gt.mean(axis=-2, keepdims=True)
    x = pred - mu_x
    y = gt - mu_y
    # Cross-covariance Sigma = sum_j y_j x_j^T (the 1/J cancels in s below).
    sigma = np.einsum("...ji,...jk->...ik", y, x)
    u, d, vt = np.linalg.svd(sigma)
    # Reflection fix: S = diag(1, 1, sign(det(U V^T))).
    sign = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    sign = np.where(sign == 0, 1.0, sign)
    s_diag = np.ones(d.shape)
    s_diag[..., -1] = sign
    rot = np.einsum("...ij,...j,...jk->...ik", u, s_diag, vt)
    var_x = (x**2).sum(axis=(-2, -1))
    scale = np.where(var_x > 0, (d * s_diag).sum(-1) / np.where(var_x > 0, var_x, 1.0), 0.0)
    return scale[..., None, None] * np.einsum("...ik,...jk->...ji", rot, x) + mu_y


# --------------------------------------------------------------------------- position metrics


def mpjpe(pred, gt, valid=None, *, reduce: bool = True):
    """Mean per-joint position error: mean over joints of ``||pred - gt||``, then over frames.

    ``pred, gt (..., J, 3)``; ``valid`` frame weights (frame dims). Input units.
    """
    pred, gt = _check_pair("mpjpe", pred, gt, (None, 3))
    per_frame = np.linalg.norm(pred - gt, axis=-1).mean(axis=-1)
    return _reduce("mpjpe", per_frame, valid, reduce)


def mpvpe(pred_vertices, gt_vertices, valid=None, *, reduce: bool = True):
    """Mean per-vertex position error: :func:`mpjpe` on ``(..., V, 3)`` vertices."""
    return mpjpe(pred_vertices, gt_vertices, valid, reduce=reduce)


def pa_mpjpe(pred, gt, valid=None, *, reduce: bool = True):
    """MPJPE after per-frame Procrustes alignment (:func:`procrustes_align`) of pred onto gt."""
    pred, gt = _check_pair("pa_mpjpe", pred, gt, (None, 3))
    return mpjpe(procrustes_align(pred, gt), gt, valid, reduce=reduce)


def pck3d(pred, gt, threshold: float, valid=None, *, reduce: bool = True):
    """3D PCK: fraction (0..1) of joints with ``||pred - gt|| <= threshold`` (input units).

    Per frame the fraction over joints, then the (weighted) mean over frames.
    """
    pred, gt = _check_pair("pck3d", pred, gt, (None, 3))
    per_frame = (np.linalg.norm(pred - gt, axis=-1) <= threshold).mean(axis=-1)
    return _reduce("pck3d", per_frame, valid, reduce)


def pa_pck3d(pred, gt, threshold: float, valid=None, *, reduce: bool = True):
    """:func:`pck3d` after per-frame Procrustes alignment of pred onto gt."""
    pred, gt = _check_pair("pa_pck3d", pred, gt, (None, 3))
    return pck3d(procrustes_align(pred, gt), gt, threshold, valid, reduce=reduce)


def accel_error(pred, gt, valid=None, *, axis: int = -3, reduce: bool = True):
    """Acceleration error: mean over joints of ``||a_pred - a_gt||``, then over frames.

    ``pred, gt (..., T, J, 3)`` with time along ``axis`` (default -3, i.e. the dim just before
    joints; must be one of the frame dims). ``a[t] = x[t+1] - 2 x[t] + x[t-1]`` (second
    difference, units per frame^2, no fps scaling - the convention of HMMR/VIBE/PoseBERT), so the
    per-frame result has ``T - 2`` entries along the time axis (centre frames 1..T-2).
    ``valid`` frame weights (frame dims, with T along the same axis): the weight of an
    acceleration is the product of its three frames' weights, so padding never leaks in.
    Raises ValueError when ``T < 3``.
    """
    pred, gt = _check_pair("accel_error", pred, gt, (None, 3))
    nd = pred.ndim
    ax = axis + nd if axis < 0 else axis
    if not 0 <= ax < nd - 2:
        raise ValueError(
            f"metrics.accel_error: time axis {axis} is not a frame dim of shape {pred.shape}"
        )
    t = pred.shape[ax]
    if t < 3:
        raise ValueError(f"metrics.accel_error: needs at least 3 frames along axis {axis}, got {t}")

    def second_diff(a, k):
        sl = lambda s: (slice(None),) * k + (s,)  # noqa: E731
        return a[sl(slice(2, None))] - 2 * a[sl(slice(1, -1))] + a[sl(slice(None, -2))]

    per_frame = np.linalg.norm(second_diff(pred - gt, ax), axis=-1).mean(axis=-1)
    if valid is None or not reduce:
        return _reduce("accel_error", per_frame, None, reduce)
    w = np.asarray(valid, dtype=np.float64)
    try:
        w = np.broadcast_to(w, pred.shape[:-2])
    except ValueError:
        raise ValueError(
            f"metrics.accel_error: valid shape {w.shape} does not broadcast to the frame dims "
            f"{pred.shape[:-2]}"
        ) from None
    sl = lambda s: (slice(None),) * ax + (s,)  # noqa: E731
    w3 = w[sl(slice(2, None))] * w[sl(slice(1, -1))] * w[sl(slice(None, -2))]
    return _reduce("accel_error", per_frame, w3, True)


# --------------------------------------------------------------------------- rotation metrics


def rotation_error(pred_rotmats, gt_rotmats, valid=None, *, degrees: bool = True,
                   reduce: bool = True):
    """Geodesic angle between rotations, mean over joints, then over frames.

    ``pred_rotmats, gt_rotmats (..., J, 3, 3)``. The angle of ``R_pred^T R_gt`` is computed as
    ``atan2(|vee(A)|, (tr A - 1) / 2)`` with ``A = R_pred^T R_gt`` (accurate near 0 and pi,
    unlike ``arccos``). Degrees by default, radians with ``degrees=False``.
    """
    p, g = _check_pair("rotation_error", pred_rotmats, gt_rotmats, (None, 3, 3))
    a = np.einsum("...ji,...jk->...ik", p, g)
    cos = (np.trace(a, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = np.stack(
        [a[..., 2, 1] - a[..., 1, 2], a[..., 0, 2] - a[..., 2, 0], a[..., 1, 0] - a[..., 0, 1]],
        axis=-1,
    )
    sin = np.linalg.norm(vee, axis=-1) / 2.0
    ang = np.arctan2(sin, cos)
    if degrees:
        ang = np.degrees(ang)
    return _reduce("rotation_error", ang.mean(axis=-1), valid, reduce)


# --------------------------------------------------------------------------- in-betweening
# The LAFAN1 transition benchmark (Harvey et al. 2020, ubisoft-laforge-animation-dataset):
# L2Q and NPSS on global quaternions, L2P on global positions normalised by the training set's
# per-coordinate mean / std; every value averaged over the transition frames of every window.


def align_quat_signs(pred_quats, gt_quats) -> np.ndarray:
    """``pred_quats`` with each quaternion's sign flipped where that brings it closer to the
    ground truth's (q and -q are the same rotation). ``(..., 4)`` -> ``(..., 4)``."""
    p, g = _check_pair("align_quat_signs", pred_quats, gt_quats, (4,))
    return np.where(np.sum(p * g, axis=-1, keepdims=True) < 0, -p, p)


def l2q(pred_quats, gt_quats, valid=None, *, reduce: bool = True):
    """L2Q: per frame ``sqrt(sum_{j,c} (q - q_gt)^2)`` over all joints' global quaternions
    ``(..., J, 4)``, averaged over frames. Signs of ``pred`` are aligned to ``gt`` first
    (:func:`align_quat_signs`), so only the rotation counts, not its quaternion's sign."""
    p, g = _check_pair("l2q", pred_quats, gt_quats, (None, 4))
    p = align_quat_signs(p, g)
    per_frame = np.sqrt(np.sum((p - g) ** 2, axis=(-2, -1)))
    return _reduce("l2q", per_frame, valid, reduce)


def l2p(pred_pos, gt_pos, mean, std, valid=None, *, reduce: bool = True):
    """L2P: per frame the L2 norm over all J*3 global position coordinates of
    ``(x - mean) / std`` differences, averaged over frames.

    ``pred_pos, gt_pos (..., J, 3)``; ``mean, std`` of shape ``(J, 3)`` or ``(J*3,)`` (the
    training set's statistics; the mean cancels in the difference but is kept for the protocol).
    """
    p, g = _check_pair("l2p", pred_pos, gt_pos, (None, 3))
    shape = p.shape[-2:]
    mean = np.asarray(mean, np.float64).reshape(shape)
    std = np.asarray(std, np.float64).reshape(shape)
    if np.any(std <= 0):
        raise ValueError("metrics.l2p: std must be > 0 everywhere")
    d = ((p - mean) / std) - ((g - mean) / std)
    per_frame = np.sqrt(np.sum(d ** 2, axis=(-2, -1)))
    return _reduce("l2p", per_frame, valid, reduce)


def npss(gt_seq, pred_seq) -> float:
    """Normalised Power Spectrum Similarity (Gopalakrishnan et al. 2019) as the LAFAN1
    benchmark computes it: ``gt_seq, pred_seq (B, T, D)`` (e.g. flattened global quaternions).

    Per (sequence, feature): power = squared real part of the FFT along time, normalised to sum
    1, cumulated; the distance is the L1 norm between the two cumulative spectra (an earth
    mover's distance); the result is the average over (sequence, feature) weighted by the
    ground truth's total power. Identical sequences give 0.
    """
    g, p = _check_pair("npss", gt_seq, pred_seq, (None, None))
    if g.ndim != 3:
        raise ValueError(f"metrics.npss: expected (B, T, D) arrays, got {g.shape}")
    gp = np.real(np.fft.fft(g, axis=1)) ** 2
    pp = np.real(np.fft.fft(p, axis=1)) ** 2
    gt_total = gp.sum(axis=1)
    pred_total = pp.sum(axis=1)
    if not np.any(gt_total > 0):
        raise ValueError("metrics.npss: the ground truth has zero power everywhere (all-zero)")
    # An all-zero feature has no spectrum: its normalised power is taken as 0 (a ground-truth
    # one has weight 0 anyway).
    cdf_g = np.cumsum(gp / np.where(gt_total > 0, gt_total, 1.0)[:, None], axis=1)
    cdf_p = np.cumsum(pp / np.where(pred_total > 0, pred_total, 1.0)[:, None], axis=1)
    emd = np.abs(cdf_p - cdf_g).sum(axis=1)                      # (B, D)
    return float(np.average(emd, weights=gt_total))


# --------------------------------------------------------------------------- summary


def pose_metrics(pred_pos, gt_pos, valid=None, *, unit_scale: float = 1000.0,
                 pck_threshold: float = 150.0, time_axis: int = -3, root: int | None = None,
                 pred_rotmats=None, gt_rotmats=None) -> dict:
    """All position metrics of a prediction in one dict of floats (mm for metre inputs).

    Args:
      pred_pos, gt_pos: ``(..., J, 3)`` joint positions in input units (e.g. metres).
      valid: optional frame weights (frame dims), see the module docstring.
      unit_scale: multiplies positions before measuring (1000: m -> mm).
      pck_threshold: PCK threshold in *output* units (150 mm, as in the paper).
      time_axis: time axis for the acceleration error (default -3 for ``(..., T, J, 3)``).
      root: if an int, both inputs are made root-relative on that joint first (None: as given).
      pred_rotmats, gt_rotmats: optional ``(..., J, 3, 3)``; adds ``rot_error_deg``.

    Returns keys ``mpjpe, pa_mpjpe, pck3d, pa_pck3d`` (PCKs in percent, 0..100), ``accel``
    (per frame^2; only when there are >= 3 frames along ``time_axis``), ``rot_error_deg`` (only
    with rotations) and ``frames`` (the total frame weight).
    """
    pred, gt = _check_pair("pose_metrics", pred_pos, gt_pos, (None, 3))
    if root is not None:
        pred, gt = root_relative(pred, root), root_relative(gt, root)
    pred = pred * unit_scale
    gt = gt * unit_scale
    frame_shape = pred.shape[:-2]
    w = None
    if valid is not None:
        try:
            w = np.broadcast_to(np.asarray(valid, np.float64), frame_shape)
        except ValueError:
            raise ValueError(
                f"metrics.pose_metrics: valid shape {np.shape(valid)} does not broadcast to the "
                f"frame dims {frame_shape}"
            ) from None
    aligned = procrustes_align(pred, gt)
    out = {
        "mpjpe": mpjpe(pred, gt, w),
        "pa_mpjpe": mpjpe(aligned, gt, w),
        "pck3d": 100.0 * pck3d(pred, gt, pck_threshold, w),
        "pa_pck3d": 100.0 * pck3d(aligned, gt, pck_threshold, w),
    }
    nd = pred.ndim
    ax = time_axis + nd if time_axis < 0 else time_axis
    if 0 <= ax < nd - 2 and pred.shape[ax] >= 3:
        out["accel"] = accel_error(pred, gt, w, axis=time_axis)
    if pred_rotmats is not None or gt_rotmats is not None:
        if pred_rotmats is None or gt_rotmats is None:
            raise ValueError("metrics.pose_metrics: give both pred_rotmats and gt_rotmats")
        out["rot_error_deg"] = rotation_error(pred_rotmats, gt_rotmats, w)
    out["frames"] = float(np.prod(frame_shape)) if w is None else float(w.sum())
    return out
