"""NumPy twins of posebert_jax.maths.rotations for the data side (grain workers import no JAX).

Small vectorised functions over any leading dimensions ``...``. Float inputs keep their dtype
(float32 in, float32 out; float64 in, float64 out), except `axis_angle_rotmat`, which always
builds float32 matrices. Conventions match
``posebert_jax.maths.rotations`` and ``posebert_jax.maths.kinematics``: column vectors
(``x_world = R @ x_local``), quaternions scalar-last (x, y, z, w), 6D = the first two columns of
R flattened row-major (the official PoseBERT layout, ``R[..., :, :2].reshape(..., 6)``).

Used by the input representations, the data pipeline, augmentations, masking, the non-learned
baselines and the store.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

__all__ = ["rotmat_to_sixd", "sixd_to_rotmat", "rotvec_to_rotmat", "axis_angle_rotmat",
           "rotmat_to_quat", "quat_to_rotmat", "slerp_rotmat", "euler_to_rotmat",
           "forward_kinematics", "rest_positions"]

_EPS = 1e-8


def rotmat_to_sixd(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): first two columns flattened row-major (official PoseBERT layout).

    ``(R00, R01, R10, R11, R20, R21)``, == ``rotations.rotmat_to_sixd``.
    """
    R = np.asarray(R)
    return R[..., :, :2].reshape(*R.shape[:-2], 6)


def sixd_to_rotmat(x: np.ndarray, eps: float = _EPS) -> np.ndarray:
    """(..., 6) -> (..., 3, 3): reshape to (..., 3, 2), Gram-Schmidt on the 2 columns, 3rd = cross.

    Normalise column 0; remove its component from column 1 and normalise; column 2 = col0 x col1
    (== ``rotations.sixd_to_rotmat``). Exact inverse of `rotmat_to_sixd` on rotation matrices; any
    6 numbers with two independent columns give a rotation. ``eps`` guards zero-norm columns
    (degenerate inputs never give NaN). Float input keeps its dtype; other input gives float64.
    """
    x = np.asarray(x)
    if x.shape[-1] != 6:
        raise ValueError(f"np_rotations.sixd_to_rotmat: expected (..., 6), got {x.shape}")
    if x.dtype.kind != "f":
        x = x.astype(np.float64)
    dtype = x.dtype
    x = x.reshape(*x.shape[:-1], 3, 2)
    a, b = x[..., 0], x[..., 1]
    c0 = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), eps)
    b = b - np.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), eps)
    c2 = np.cross(c0, c1)
    return np.stack([c0, c1, c2], axis=-1).astype(dtype, copy=False)


def rotvec_to_rotmat(v: np.ndarray) -> np.ndarray:
    """Axis-angle (..., 3) (radians) -> (..., 3, 3), Rodrigues; Taylor series near angle 0.

    R = I + a [v]x + b [v]x^2 with a = sin(t)/t, b = (1 - cos t)/t^2, written out per element.
    Non-float input is computed in float32.
    """
    v = np.asarray(v)
    if v.dtype.kind != "f":
        v = v.astype(np.float32)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    xx, yy, zz = x * x, y * y, z * z
    th2 = xx + yy + zz
    small = th2 < 1e-6
    th = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / (th * th))
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    ax, ay, az = a * x, a * y, a * z
    R = np.stack([1.0 - b * (yy + zz), bxy - az, bxz + ay,
                  bxy + az, 1.0 - b * (xx + zz), byz - ax,
                  bxz - ay, byz + ax, 1.0 - b * (xx + yy)], axis=-1)
    return R.reshape(*v.shape[:-1], 3, 3).astype(v.dtype, copy=False)


def _axis_rotmat(angle: np.ndarray, axis: int) -> np.ndarray:
    """Elementary rotations (..., 3, 3) about coordinate axis 0, 1 or 2, in ``angle``'s dtype."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]  # the plane that rotates (right-handed)
    R = np.zeros((*angle.shape, 3, 3), angle.dtype)
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def axis_angle_rotmat(angle: np.ndarray, axis: int) -> np.ndarray:
    """Rotations (..., 3, 3) float32 by ``angle`` (...) radians about coordinate axis 0, 1 or 2."""
    return _axis_rotmat(np.asarray(angle, dtype=np.float32), axis)


def euler_to_rotmat(angles: np.ndarray, order: str, degrees: bool = True) -> np.ndarray:
    """Euler angles (..., len(order)) -> rotation matrices (..., 3, 3) (== ``rotations.euler_to_rotmat``).

    ``angles[..., i]`` goes with axis ``order[i]``. Uppercase order = intrinsic (the BVH/ASF
    meaning, SciPy's uppercase): "ZYX" -> Rz(a0) @ Ry(a1) @ Rx(a2); lowercase = extrinsic:
    "zyx" -> Rx(a2) @ Ry(a1) @ Rz(a0). Orders of 1 or 2 axes are accepted. Float input keeps its
    dtype; other input is computed in float64.
    """
    if not isinstance(order, str) or not 1 <= len(order) <= 3 or \
            not (order.isupper() or order.islower()) or any(c not in "xyzXYZ" for c in order):
        raise ValueError(f"np_rotations.euler_to_rotmat: order must be 1-3 letters from XYZ, all "
                         f"uppercase (intrinsic) or all lowercase (extrinsic), got {order!r}")
    a = np.asarray(angles)
    if a.dtype.kind != "f":
        a = a.astype(np.float64)
    if a.ndim < 1 or a.shape[-1] != len(order):
        raise ValueError(f"np_rotations.euler_to_rotmat: angles must have shape (..., {len(order)}) "
                         f"for order {order!r}, got {a.shape}")
    if degrees:
        a = np.deg2rad(a)
    mats = [_axis_rotmat(a[..., i], "xyz".index(c)) for i, c in enumerate(order.lower())]
    if order.islower():
        mats = mats[::-1]
    R = mats[0]
    for m in mats[1:]:
        R = R @ m
    return R


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> unit quaternions (..., 4) (x, y, z, w), w >= 0 (Shepperd's method)."""
    R = np.asarray(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # four candidate formulas; use the one with the largest pivot (numerically stable)
    cand = np.stack([
        np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1], 1.0 + tr], -1),
        np.stack([1.0 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0],
                  R[..., 0, 2] + R[..., 2, 0], R[..., 2, 1] - R[..., 1, 2]], -1),
        np.stack([R[..., 0, 1] + R[..., 1, 0], 1.0 - m00 + m11 - m22,
                  R[..., 1, 2] + R[..., 2, 1], R[..., 0, 2] - R[..., 2, 0]], -1),
        np.stack([R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1],
                  1.0 - m00 - m11 + m22, R[..., 1, 0] - R[..., 0, 1]], -1),
    ], axis=-2)  # (..., 4 candidates, 4)
    pivot = np.stack([tr, m00, m11, m22], -1)
    best = np.argmax(pivot, axis=-1)[..., None, None]
    q = np.take_along_axis(cand, np.broadcast_to(best, (*best.shape[:-2], 1, 4)), axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) (x, y, z, w), normalised here -> (..., 3, 3)."""
    q = np.asarray(q)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(*q.shape[:-1], 3, 3)


def _slerp_quat(R0: np.ndarray, R1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Slerp through unit quaternions (shortest path); accurate up to 180 degrees."""
    q0, q1 = rotmat_to_quat(R0), rotmat_to_quat(R1)
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    th = np.arccos(np.clip(np.abs(d), 0.0, 1.0))
    s = np.sin(th)
    tt = t[..., None]
    lin = s < 1e-4  # nearly equal rotations: normalised lerp is exact to float precision
    safe = np.where(lin, 1.0, s)
    w0 = np.where(lin, 1.0 - tt, np.sin((1.0 - tt) * th) / safe)
    w1 = np.where(lin, tt, np.sin(tt * th) / safe)
    return quat_to_rotmat(w0 * q0 + w1 * q1)


def slerp_rotmat(R0: np.ndarray, R1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation (shortest path) from R0 (t=0) to R1 (t=1): R0 @ exp(t log(R0^T R1)).

    R0, R1 (..., 3, 3); t broadcastable to the leading dims ``...``; the result has R0's float
    dtype (float32 for non-float R0). Where t == 0 exactly the result is R0 itself (bit-exact), so
    resampling at integer times copies frames. The relative rotation's log comes from its skew
    part and trace (cheap, exact below ~150 degrees); the rare pairs farther apart go through
    quaternions, which stay accurate up to 180 degrees.
    """
    R0, R1 = np.asarray(R0), np.asarray(R1)
    dtype = R0.dtype if R0.dtype.kind == "f" else np.float32
    t = np.broadcast_to(np.asarray(t, dtype), R0.shape[:-2])
    Rr = np.swapaxes(R0, -1, -2) @ R1
    v = 0.5 * np.stack([Rr[..., 2, 1] - Rr[..., 1, 2], Rr[..., 0, 2] - Rr[..., 2, 0],
                        Rr[..., 1, 0] - Rr[..., 0, 1]], axis=-1)          # sin(th) * axis
    s = np.sqrt(np.sum(v * v, axis=-1))
    c = 0.5 * (Rr[..., 0, 0] + Rr[..., 1, 1] + Rr[..., 2, 2] - 1.0)   # cos(th)
    th = np.arctan2(s, c)
    scale = np.where(s > 1e-12, th / np.maximum(s, 1e-12), 1.0)  # th / sin(th), -> 1 at th = 0
    out = R0 @ rotvec_to_rotmat((v * (scale * t)[..., None]).astype(dtype))
    far = c < -0.85  # beyond ~148 degrees the skew part loses the axis: use quaternions
    if np.any(far):
        out[far] = _slerp_quat(R0[far], R1[far], t[far])
    return np.where((t == 0)[..., None, None], R0, out).astype(dtype, copy=False)


def forward_kinematics(rotmats: np.ndarray, offsets: np.ndarray, parents: Sequence[int],
                       root_translation: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (..., J, 3, 3) -> (global rotations (..., J, 3, 3), positions (..., J, 3)).

    Same convention as ``kinematics.forward_kinematics``: the root sits at
    ``offsets[0] + root_translation`` and ``pos[j] = pos[parent] + G[parent] @ offsets[j]``.
    A Python loop over the J joints (not frames), vectorised over all leading dims; positions
    have the dtype of ``rotmats``.
    """
    rotmats = np.asarray(rotmats)
    offsets = np.asarray(offsets, dtype=rotmats.dtype)
    J = rotmats.shape[-3]
    if offsets.shape != (J, 3) or len(parents) != J:
        raise ValueError(f"np_rotations.forward_kinematics: rotmats {rotmats.shape}, offsets "
                         f"{offsets.shape} and {len(parents)} parents disagree on J")
    g = [None] * J
    p = [None] * J
    for j, par in enumerate(parents):
        if par < 0:
            g[j] = rotmats[..., j, :, :]
            base = np.broadcast_to(offsets[j], rotmats.shape[:-3] + (3,))
            p[j] = base + (0.0 if root_translation is None else np.asarray(root_translation))
        else:
            g[j] = g[par] @ rotmats[..., j, :, :]
            p[j] = p[par] + g[par] @ offsets[j]
    return np.stack(g, axis=-3), np.stack(p, axis=-2).astype(rotmats.dtype)


def rest_positions(offsets: np.ndarray, parents: Sequence[int]) -> np.ndarray:
    """Joint positions (J, 3) float64 of the rest pose (every rotation identity): the offsets
    summed along each joint's chain (``forward_kinematics`` with identity rotations)."""
    offsets = np.asarray(offsets, dtype=np.float64)
    pos = np.zeros_like(offsets)
    for j, p in enumerate(parents):  # over joints, not frames
        pos[j] = offsets[j] + (pos[p] if p >= 0 else 0.0)
    return pos
