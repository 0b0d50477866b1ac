"""Rotation maths as pure `jax.numpy` functions.

Conventions
-----------
* Every function accepts any number of leading batch dimensions ``...`` and NumPy or JAX
  arrays; it returns JAX arrays in the input's floating dtype (float32 or float64; integer
  inputs become float32).
* Rotation matrices act on column vectors: ``x_world = R @ x_local``.
* Quaternions are scalar-last ``(x, y, z, w)`` (SciPy's default). `rotmat_to_quat` returns the
  representative with ``w >= 0``.
* Rotation vectors (axis-angle) are ``axis * angle`` with the angle in radians.
* 6D is the PoseBERT/SPIN layout: the first two columns of ``R`` flattened row-major,
  ``R[..., :, :2].reshape(..., 6)``.
* Euler angles follow SciPy's convention: an uppercase order is intrinsic (``"ZYX"`` with
  angles ``(z, y, x)`` gives ``Rz(z) @ Ry(y) @ Rx(x)``, which is what BVH channels
  ``Zrotation Yrotation Xrotation`` mean); a lowercase order is extrinsic
  (``"zyx"`` gives ``Rx(x) @ Ry(y) @ Rz(z)``).

Every function is jit/vmap/grad-safe: no NaN values or gradients at the identity or at
180 degrees. Square roots and divisions that vanish there use the "double where" trick
(the unused branch sees a harmless argument, so its gradient is finite and then masked).
"""
from __future__ import annotations

import jax.numpy as jnp

__all__ = [
    "rotvec_to_rotmat", "rotmat_to_rotvec",
    "rotmat_to_sixd", "sixd_to_rotmat",
    "quat_to_rotmat", "rotmat_to_quat",
    "rotvec_to_quat", "quat_to_rotvec",
    "quat_multiply", "quat_conjugate", "quat_normalize", "quat_canonical",
    "euler_to_rotmat", "rotmat_to_euler", "axis_rotmat",
    "geodesic_distance", "rotation_angle",
    "quat_slerp", "slerp_rotmat",
    "skew",
]

# Below this squared angle, sin/cos ratios use Taylor series. With the terms kept, the
# truncation error is < 1e-19 there, i.e. exact in float64 too.
_SMALL_SQ = 1e-6


def _as_float(x):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    return x


def _check_last(x, n: int, name: str, fn: str):
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"rotations.{fn}: {name} must have shape (..., {n}), got {x.shape}")


def _check_mat(x, fn: str, name: str = "R"):
    if x.ndim < 2 or x.shape[-2:] != (3, 3):
        raise ValueError(f"rotations.{fn}: {name} must have shape (..., 3, 3), got {x.shape}")


def _safe_norm(x, axis=-1, keepdims=False):
    """Euclidean norm whose gradient is 0 (not NaN) at x = 0."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    is_zero = sq <= 0
    return jnp.where(is_zero, 0.0, jnp.sqrt(jnp.where(is_zero, 1.0, sq))).astype(x.dtype)


def skew(v):
    """Cross-product matrix: (..., 3) -> (..., 3, 3) with skew(v) @ u == cross(v, u)."""
    v = _as_float(v)
    _check_last(v, 3, "v", "skew")
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1),
                      jnp.stack([z, o, -x], -1),
                      jnp.stack([-y, x, o], -1)], -2)


# ----------------------------------------------------------------------------- axis-angle
def rotvec_to_rotmat(rotvec):
    """Rodrigues: rotation vectors (..., 3) -> rotation matrices (..., 3, 3).

    R = I + A K + B K^2 with K = skew(rotvec), A = sin(t)/t, B = (1 - cos t)/t^2; B is
    computed as 2 sin^2(t/2)/t^2 to avoid cancellation, both via Taylor series near t = 0.
    """
    v = _as_float(rotvec)
    _check_last(v, 3, "rotvec", "rotvec_to_rotmat")
    t2 = jnp.sum(v * v, axis=-1)
    small = t2 < _SMALL_SQ
    t = jnp.sqrt(jnp.where(small, 1.0, t2))  # double where: sqrt never sees 0
    a_big = jnp.sin(t) / t
    b_big = 2.0 * jnp.square(jnp.sin(0.5 * t) / t)
    a_small = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
    b_small = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
    a = jnp.where(small, a_small, a_big)[..., None, None]
    b = jnp.where(small, b_small, b_big)[..., None, None]
    k = skew(v)
    eye = jnp.eye(3, dtype=v.dtype)
    return eye + a * k + b * (k @ k)


def rotvec_to_quat(rotvec):
    """Rotation vectors (..., 3) -> unit quaternions (..., 4) xyzw with w >= 0 for |angle| <= pi."""
    v = _as_float(rotvec)
    _check_last(v, 3, "rotvec", "rotvec_to_quat")
    t2 = jnp.sum(v * v, axis=-1)
    small = t2 < _SMALL_SQ
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    s = jnp.where(small, 0.5 - t2 / 48.0 + t2 * t2 / 3840.0, jnp.sin(0.5 * t) / t)  # sin(t/2)/t
    w = jnp.where(small, 1.0 - t2 / 8.0 + t2 * t2 / 384.0, jnp.cos(0.5 * t))
    return jnp.concatenate([v * s[..., None], w[..., None]], axis=-1)


def quat_to_rotvec(q):
    """Quaternions (..., 4) xyzw (need not be unit) -> rotation vectors (..., 3), angle in [0, pi].

    angle = 2 atan2(|v|, |w|): well conditioned everywhere, including 180 degrees.
    """
    q = quat_canonical(quat_normalize(q))
    v, w = q[..., :3], q[..., 3]
    s2 = jnp.sum(v * v, axis=-1)
    small = s2 < _SMALL_SQ
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    big = 2.0 * jnp.arctan2(s, w) / s
    # Small |v| means w ~ 1: 2 atan(x)/s with x = s/w, series in x^2 = s2/w^2.
    w_safe = jnp.where(small, w, 1.0)
    x2 = s2 / (w_safe * w_safe)
    small_val = 2.0 / w_safe * (1.0 - x2 / 3.0 + x2 * x2 / 5.0)
    return v * jnp.where(small, small_val, big)[..., None]


def rotmat_to_rotvec(R):
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3), angle in [0, pi].

    Goes through the quaternion (Shepperd's method), which stays accurate near 180 degrees
    where the classic arccos/antisymmetric-part formula loses the axis. At exactly pi the
    sign of the axis is arbitrary (both are correct).
    """
    return quat_to_rotvec(rotmat_to_quat(R))


# ----------------------------------------------------------------------------- quaternions
def quat_normalize(q):
    """Scale quaternions (..., 4) to unit norm (zero quaternions stay zero, gradient finite)."""
    q = _as_float(q)
    _check_last(q, 4, "q", "quat_normalize")
    n = _safe_norm(q, keepdims=True)
    return q / jnp.where(n > 0, n, 1.0)


def quat_canonical(q):
    """Pick the representative with w >= 0 (q and -q are the same rotation)."""
    q = _as_float(q)
    _check_last(q, 4, "q", "quat_canonical")
    return jnp.where(q[..., 3:4] < 0, -q, q)


def quat_conjugate(q):
    """Inverse of a unit quaternion (..., 4) xyzw."""
    q = _as_float(q)
    _check_last(q, 4, "q", "quat_conjugate")
    return jnp.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_multiply(q1, q2):
    """Hamilton product (..., 4) xyzw: the rotation q1 applied after q2 (like R1 @ R2)."""
    q1, q2 = _as_float(q1), _as_float(q2)
    _check_last(q1, 4, "q1", "quat_multiply")
    _check_last(q2, 4, "q2", "quat_multiply")
    x1, y1, z1, w1 = (q1[..., i] for i in range(4))
    x2, y2, z2, w2 = (q2[..., i] for i in range(4))
    return jnp.stack([
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    ], axis=-1)


def quat_to_rotmat(q):
    """Quaternions (..., 4) xyzw -> rotation matrices (..., 3, 3). q is normalised first."""
    q = quat_normalize(q)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return jnp.stack([
        jnp.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], -1),
        jnp.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], -1),
        jnp.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], -1),
    ], -2)


def rotmat_to_quat(R):
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) xyzw with w >= 0.

    Shepperd's method: of the four candidate formulas, use the one whose square root has the
    largest argument (those four arguments sum to 4, so the chosen one is >= 1: always well
    conditioned). The other candidates get a clamped argument so their (masked) gradients
    stay finite.
    """
    R = _as_float(R)
    _check_mat(R, "rotmat_to_quat")
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    args = jnp.stack([1.0 + tr, 1.0 + 2 * r00 - tr, 1.0 + 2 * r11 - tr, 1.0 + 2 * r22 - tr], -1)
    choice = jnp.argmax(args, axis=-1)
    # 0.1 is far below the chosen argument (>= 1) and keeps unused branches finite.
    s = jnp.sqrt(jnp.maximum(args, 0.1))  # = 2|component| for the chosen branch
    h = 0.5 * s  # |component| of the chosen branch
    g = 0.5 / s  # 1 / (4 |component|)
    h_w, h_x, h_y, h_z = h[..., 0], h[..., 1], h[..., 2], h[..., 3]
    g_w, g_x, g_y, g_z = g[..., 0], g[..., 1], g[..., 2], g[..., 3]
    cand = jnp.stack([
        jnp.stack([(r21 - r12) * g_w, (r02 - r20) * g_w, (r10 - r01) * g_w, h_w], -1),  # w largest
        jnp.stack([h_x, (r01 + r10) * g_x, (r02 + r20) * g_x, (r21 - r12) * g_x], -1),  # x largest
        jnp.stack([(r01 + r10) * g_y, h_y, (r12 + r21) * g_y, (r02 - r20) * g_y], -1),  # y largest
        jnp.stack([(r02 + r20) * g_z, (r12 + r21) * g_z, h_z, (r10 - r01) * g_z], -1),  # z largest
    ], -2)  # (..., 4 candidates, 4)
    onehot = (choice[..., None] == jnp.arange(4)).astype(R.dtype)
    q = jnp.sum(cand * onehot[..., None], axis=-2)
    q = quat_normalize(q)  # exact rotations already give |q| = 1; absorbs small drift
    return quat_canonical(q)


# ----------------------------------------------------------------------------- 6D
def rotmat_to_sixd(R):
    """Rotation matrices (..., 3, 3) -> 6D (..., 6) = R[..., :, :2] flattened row-major."""
    R = _as_float(R)
    _check_mat(R, "rotmat_to_sixd")
    return R[..., :, :2].reshape(R.shape[:-2] + (6,))


def _normalize(v, eps):
    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    return v / jnp.sqrt(jnp.maximum(sq, eps))


def sixd_to_rotmat(x):
    """6D (..., 6) -> rotation matrices (..., 3, 3).

    Reshape to (..., 3, 2) (two columns), Gram-Schmidt: b1 = a1/|a1|,
    b2 = normalise(a2 - (b1.a2) b1), b3 = b1 x b2; columns [b1, b2, b3]. Degenerate input
    (zero or parallel columns) gives finite values and gradients, not NaN.
    """
    x = _as_float(x)
    _check_last(x, 6, "x", "sixd_to_rotmat")
    eps = 1e-24 if jnp.finfo(x.dtype).bits == 64 else 1e-12  # floor on |column|^2
    m = x.reshape(x.shape[:-1] + (3, 2))
    a1, a2 = m[..., 0], m[..., 1]
    b1 = _normalize(a1, eps)
    b2 = _normalize(a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1, eps)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)


# ----------------------------------------------------------------------------- Euler
_AXES = {"x": 0, "y": 1, "z": 2}


def axis_rotmat(angle, axis: str):
    """Elementary rotation about "x", "y" or "z": angles (...) radians -> (..., 3, 3)."""
    a = _as_float(angle)
    ax = axis.lower()
    if ax not in _AXES:
        raise ValueError(f"rotations.axis_rotmat: axis must be 'x', 'y' or 'z', got {axis!r}")
    c, s = jnp.cos(a), jnp.sin(a)
    o, l = jnp.zeros_like(a), jnp.ones_like(a)
    if ax == "x":
        rows = [[l, o, o], [o, c, -s], [o, s, c]]
    elif ax == "y":
        rows = [[c, o, s], [o, l, o], [-s, o, c]]
    else:
        rows = [[c, -s, o], [s, c, o], [o, o, l]]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def _parse_order(order: str, fn: str):
    if not isinstance(order, str) or not 1 <= len(order) <= 3 or \
            not (order.isupper() or order.islower()) or any(c not in "xyzXYZ" for c in order):
        raise ValueError(f"rotations.{fn}: order must be 1-3 letters from XYZ, all uppercase "
                         f"(intrinsic) or all lowercase (extrinsic), got {order!r}")
    return order.isupper()


def euler_to_rotmat(angles, order: str, degrees: bool = True):
    """Euler angles (..., len(order)) -> rotation matrices (..., 3, 3).

    `angles[..., i]` goes with axis `order[i]`. Uppercase order = intrinsic (BVH/ASF
    meaning, SciPy's uppercase): "ZYX" -> Rz(a0) @ Ry(a1) @ Rx(a2). Lowercase = extrinsic:
    "zyx" -> Rx(a2) @ Ry(a1) @ Rz(a0). Orders of 1 or 2 axes are accepted too (BVH/ASF
    joints with fewer rotation channels).
    """
    intrinsic = _parse_order(order, "euler_to_rotmat")
    a = _as_float(angles)
    if a.ndim < 1 or a.shape[-1] != len(order):
        raise ValueError(f"rotations.euler_to_rotmat: angles must have shape (..., {len(order)}) "
                         f"for order {order!r}, got {a.shape}")
    if degrees:
        a = jnp.deg2rad(a)
    mats = [axis_rotmat(a[..., i], c) for i, c in enumerate(order)]
    if not intrinsic:
        mats = mats[::-1]
    R = mats[0]
    for m in mats[1:]:
        R = R @ m
    return R


def rotmat_to_euler(R, order: str, degrees: bool = True):
    """Rotation matrices (..., 3, 3) -> Euler angles (..., 3), inverse of `euler_to_rotmat`.

    Only Tait-Bryan orders (three distinct axes, e.g. "ZYX", "xyz"). The middle angle lies in
    [-90, 90] degrees; at gimbal lock (middle angle = +-90) the last angle is set to 0.
    """
    intrinsic = _parse_order(order, "rotmat_to_euler")
    if len(order) != 3 or len(set(order.lower())) != 3:
        raise ValueError(f"rotations.rotmat_to_euler: needs three distinct axes, got {order!r}")
    R = _as_float(R)
    _check_mat(R, "rotmat_to_euler")
    o = order.lower()
    if not intrinsic:  # extrinsic abc == intrinsic cba with reversed angles
        o = o[::-1]
    i, j, k = (_AXES[c] for c in o)
    # R = Ri(a) Rj(b) Rk(c); sign from the permutation parity of (i, j, k).
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    sb = jnp.clip(sign * R[..., i, k], -1.0, 1.0)
    # cos(b) from the other two entries of row i / column k, robust near gimbal lock.
    cb = jnp.sqrt(jnp.maximum(0.5 * (R[..., i, i] ** 2 + R[..., i, j] ** 2
                                     + R[..., j, k] ** 2 + R[..., k, k] ** 2), 0.0))
    b = jnp.arctan2(sb, cb)
    lock = cb < 1e-6 if R.dtype == jnp.float64 else cb < 1e-4
    a_reg = jnp.arctan2(-sign * R[..., j, k], R[..., k, k])
    c_reg = jnp.arctan2(-sign * R[..., i, j], R[..., i, i])
    # Gimbal lock: only a +- c is determined; set c = 0 and read a from the j-row/col block.
    a_lock = jnp.arctan2(sign * R[..., k, j], R[..., j, j])
    a = jnp.where(lock, a_lock, a_reg)
    c = jnp.where(lock, 0.0, c_reg)
    out = jnp.stack([a, b, c], -1)
    if not intrinsic:
        out = out[..., ::-1]
    return jnp.rad2deg(out) if degrees else out


# ----------------------------------------------------------------------------- distances
def rotation_angle(R):
    """Rotation angle in [0, pi] of matrices (..., 3, 3).

    atan2(|vee(R - R^T)|, tr(R) - 1) = atan2(2 sin t, 2 cos t): accurate at 0 and at pi
    (unlike arccos), with finite gradients everywhere.
    """
    R = _as_float(R)
    _check_mat(R, "rotation_angle")
    v = jnp.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                   R[..., 1, 0] - R[..., 0, 1]], -1)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    return jnp.arctan2(_safe_norm(v), tr - 1.0)


def geodesic_distance(R1, R2):
    """Geodesic distance (radians, in [0, pi]) between rotation matrices (..., 3, 3)."""
    R1, R2 = _as_float(R1), _as_float(R2)
    _check_mat(R1, "geodesic_distance", "R1")
    _check_mat(R2, "geodesic_distance", "R2")
    return rotation_angle(jnp.swapaxes(R1, -1, -2) @ R2)


# ----------------------------------------------------------------------------- interpolation
def quat_slerp(q0, q1, t):
    """Spherical linear interpolation along the shortest path.

    q0, q1: (..., 4) xyzw (normalised here); t: (...) broadcastable to their batch shape,
    t = 0 gives q0, t = 1 gives q1 (or -q1). Returns unit quaternions (..., 4).
    Near-equal inputs fall back to normalised lerp (finite gradients at t-independent
    identity, no 0/0).
    """
    q0, q1 = quat_normalize(q0), quat_normalize(q1)
    t = _as_float(t)
    t = t.astype(jnp.result_type(q0.dtype, t.dtype))[..., None]
    d = jnp.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = jnp.where(d < 0, -q1, q1)  # shortest path
    d = jnp.abs(d)
    # sin(omega) = |q1 - d q0| (component of q1 orthogonal to q0), omega = atan2(sin, cos).
    perp = q1 - d * q0
    s2 = jnp.sum(perp * perp, axis=-1, keepdims=True)
    small = s2 < _SMALL_SQ
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    omega = jnp.arctan2(s, d)
    w0 = jnp.where(small, 1.0 - t, jnp.sin((1.0 - t) * omega) / s)
    w1 = jnp.where(small, t, jnp.sin(t * omega) / s)
    return quat_normalize(w0 * q0 + w1 * q1)


def slerp_rotmat(R0, R1, t):
    """Shortest-path interpolation of rotation matrices (..., 3, 3) at t (...) -> (..., 3, 3)."""
    return quat_to_rotmat(quat_slerp(rotmat_to_quat(R0), rotmat_to_quat(R1), t))
