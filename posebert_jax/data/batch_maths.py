"""Rotation maths over a whole batch, stored component-major: a (9, N) float32 array holds N
rotation matrices, row 3 i + j = entry (i, j). NumPy only.

Why: a batch has ~10^4 (frame, joint) rotations; NumPy on (N, 3, 3) arrays works on strided
views of 3-element rows and pays its per-call cost on each small gufunc, while one elementwise op
on a contiguous (N,) row costs ~N ns. Each function equals its `np_rotations` twin (tests).
"""
from __future__ import annotations

import numpy as np

from posebert_jax.maths import np_rotations as npr

__all__ = ["to_rows", "from_rows", "sixd_rows", "matmul_rows", "rotvec_rows", "slerp_rows"]

_EPS = 1e-8


def to_rows(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (9, N) float32 component rows."""
    return np.ascontiguousarray(np.asarray(R, np.float32).reshape(-1, 9).T)


def from_rows(M: np.ndarray, lead: tuple[int, ...]) -> np.ndarray:
    """(9, N) component rows -> (*lead, 3, 3) float32 matrices (contiguous)."""
    return np.ascontiguousarray(M.T).reshape(*lead, 3, 3)


def sixd_rows(x: np.ndarray) -> np.ndarray:
    """6D (..., 6) -> (9, N) rows: `np_rotations.sixd_to_rotmat` (Gram-Schmidt, 3rd = cross)."""
    c = np.ascontiguousarray(np.asarray(x, np.float32).reshape(-1, 6).T)
    a0, b0, a1, b1, a2, b2 = c  # the 6D layout is (R00, R01, R10, R11, R20, R21)
    n = 1.0 / np.maximum(np.sqrt(a0 * a0 + a1 * a1 + a2 * a2), _EPS)
    a0, a1, a2 = a0 * n, a1 * n, a2 * n
    d = a0 * b0 + a1 * b1 + a2 * b2
    b0, b1, b2 = b0 - d * a0, b1 - d * a1, b2 - d * a2
    n = 1.0 / np.maximum(np.sqrt(b0 * b0 + b1 * b1 + b2 * b2), _EPS)
    b0, b1, b2 = b0 * n, b1 * n, b2 * n
    return np.stack([a0, b0, a1 * b2 - a2 * b1,
                     a1, b1, a2 * b0 - a0 * b2,
                     a2, b2, a0 * b1 - a1 * b0])


def matmul_rows(A: np.ndarray, B: np.ndarray, *, transpose_a: bool = False) -> np.ndarray:
    """Rows of A @ B (or A^T @ B)."""
    out = np.empty(np.broadcast_shapes(A.shape, B.shape), np.float32)
    tmp = np.empty(out.shape[1:], np.float32)
    for i in range(3):
        for j in range(3):
            o = out[3 * i + j]
            for k in range(3):
                a = A[3 * k + i] if transpose_a else A[3 * i + k]
                np.multiply(a, B[3 * k + j], out=tmp if k else o)
                if k:
                    o += tmp
    return out


def rotvec_rows(v: np.ndarray) -> np.ndarray:
    """Axis-angle (3, N) rows -> rotation rows (Rodrigues, Taylor series near 0), as
    `np_rotations.rotvec_to_rotmat`."""
    x, y, z = v
    xx, yy, zz = x * x, y * y, z * z
    th2 = xx + yy + zz
    small = th2 < 1e-6
    th = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th).astype(np.float32)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / (th * th)).astype(np.float32)
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    ax, ay, az = a * x, a * y, a * z
    return np.stack([1.0 - b * (yy + zz), bxy - az, bxz + ay,
                     bxy + az, 1.0 - b * (xx + zz), byz - ax,
                     bxz - ay, byz + ax, 1.0 - b * (xx + yy)]).astype(np.float32, copy=False)


def slerp_rows(A: np.ndarray, B: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rows of `np_rotations.slerp_rotmat`(A, B, t): A @ exp(t log(A^T B)), t (N,); pairs beyond
    ~148 degrees apart go through that function's quaternion path."""
    Rr = matmul_rows(A, B, transpose_a=True)
    v = 0.5 * np.stack([Rr[7] - Rr[5], Rr[2] - Rr[6], Rr[3] - Rr[1]])  # sin(th) * axis
    s = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    c = 0.5 * (Rr[0] + Rr[4] + Rr[8] - 1.0)
    th = np.arctan2(s, c)
    scale = np.where(s > 1e-12, th / np.maximum(s, 1e-12), 1.0) * t
    out = matmul_rows(A, rotvec_rows((v * scale).astype(np.float32)))
    far = np.flatnonzero(c < -0.85)
    if far.size:
        out[:, far] = to_rows(npr.slerp_rotmat(from_rows(A[:, far], (far.size,)),
                                               from_rows(B[:, far], (far.size,)), t[far]))
    return np.where(t == 0, A, out).astype(np.float32, copy=False)
