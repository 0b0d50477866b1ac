"""Whether given matrices are rotations: the one test offline `refine` and `StreamingRefiner`
apply to their input, so that both take the same frames as observed."""
from __future__ import annotations

import numpy as np

__all__ = ["ROTATION_TOL", "orthonormality_error", "rotation_frames_valid"]

# |R^T R - I| above this is not a rotation that float32 rounding or a renormalised export
# could produce (those stay below 1e-4): it is a scaled, sheared or damaged matrix.
ROTATION_TOL = 1e-2


def orthonormality_error(M: np.ndarray) -> np.ndarray:
    """max |M^T M - I| over the last two axes of (..., 3, k) column stacks (k = 2 or 3), in
    float64 (an overflowing or non-finite entry gives inf or NaN, which no test passes)."""
    M = np.asarray(M, np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        g = np.swapaxes(M, -1, -2) @ M
        return np.abs(g - np.eye(M.shape[-1])).max(axis=(-1, -2))


def rotation_frames_valid(R: np.ndarray, tol: float = ROTATION_TOL) -> np.ndarray:
    """(F,) bool for (F, J, 3, 3): every joint's matrix orthonormal within `tol` with det > 0."""
    R = np.asarray(R, np.float64)
    err = orthonormality_error(R).reshape(len(R), -1)
    with np.errstate(over="ignore", invalid="ignore"):
        det = np.linalg.det(np.nan_to_num(R, nan=0.0, posinf=0.0, neginf=0.0)).reshape(len(R), -1)
    return np.all(err <= tol, axis=1) & np.all(det > 0, axis=1)
