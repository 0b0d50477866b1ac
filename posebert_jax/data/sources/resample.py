"""Resampling a motion to another frame rate: slerp for rotations, linear for the root."""
from __future__ import annotations

import math

import numpy as np

from posebert_jax.maths.np_rotations import slerp_rotmat

__all__ = ["resample"]


def resample(rotmats: np.ndarray, root_translation: np.ndarray, src_fps: float,
             dst_fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample a motion from ``src_fps`` to ``dst_fps``.

    Output frame k sits at time k / dst_fps, i.e. at source position u = k * src_fps / dst_fps,
    for every k with u <= N - 1. Rotations are interpolated by slerp between frames floor(u) and
    floor(u) + 1 (shortest path on SO(3)), the root translation linearly. Output frames that land
    exactly on a source frame copy it bit for bit, so 120 -> 30 fps is exactly every 4th frame. Slerp is
    `np_rotations.slerp_rotmat`, computed in float64.

    Args:
      rotmats: (N, J, 3, 3) local rotations. root_translation: (N, 3).
      src_fps, dst_fps: frame rates (> 0).
    Returns:
      (rotmats (M, J, 3, 3), root_translation (M, 3)) in the input dtypes,
      M = floor((N - 1) * dst_fps / src_fps) + 1.
    """
    rotmats = np.asarray(rotmats)
    root_translation = np.asarray(root_translation)
    for label, f in (("src_fps", src_fps), ("dst_fps", dst_fps)):
        if not (isinstance(f, (int, float, np.number)) and np.isfinite(f) and f > 0):
            raise ValueError(f"resample: {label} must be a positive frame rate, got {f!r}")
    if rotmats.ndim != 4 or rotmats.shape[-2:] != (3, 3) or root_translation.shape != (rotmats.shape[0], 3):
        raise ValueError(f"resample: expected rotmats (N, J, 3, 3) and root_translation (N, 3), got "
                         f"{rotmats.shape} and {root_translation.shape}")
    n = rotmats.shape[0]
    if n == 0:
        raise ValueError("resample: empty motion (0 frames)")
    if src_fps == dst_fps:
        return rotmats.copy(), root_translation.copy()
    ratio = float(src_fps) / float(dst_fps)
    m = int(math.floor((n - 1) / ratio + 1e-9)) + 1
    u = np.arange(m, dtype=np.float64) * ratio
    i0 = np.minimum(np.floor(u + 1e-9).astype(np.int64), n - 1)
    frac = u - i0
    exact = np.abs(frac) < 1e-9  # lands on a source frame (up to float noise): copy it
    frac = np.where(exact, 0.0, frac)
    i1 = np.minimum(i0 + 1, n - 1)

    out_R = rotmats[i0].copy()
    out_t = root_translation[i0].copy()
    w = ~exact
    if w.any():
        # shortest-path slerp (np_rotations), in float64, between the two neighbouring frames
        R0 = rotmats[i0[w]].astype(np.float64)
        R1 = rotmats[i1[w]].astype(np.float64)
        f = np.broadcast_to(frac[w][:, None], R0.shape[:2])
        out_R[w] = slerp_rotmat(R0, R1, f).astype(rotmats.dtype)
        t0 = root_translation[i0[w]].astype(np.float64)
        t1 = root_translation[i1[w]].astype(np.float64)
        out_t[w] = (t0 + (t1 - t0) * frac[w][:, None]).astype(root_translation.dtype)
    return out_R, out_t
