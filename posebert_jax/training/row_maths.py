"""Rotation maths for the device feed on component rows: a tuple of 9 arrays of one shape holds
a batch of rotation matrices (entry (i, j) = rows[3 i + j]); JAX.

Why: XLA:CPU vectorises elementwise loops over the long axis; on (..., 3, 3) arrays the minor
axes of 3 (or 2) leave it scalar code and shuffles, ~10x slower for the ~10^4 rotations of a
batch (measured: 6D -> matrix 1.1 ms as (N, 6), slerp 4.8 ms through quaternions). Each function
equals its `maths.rotations` / `maths.np_rotations` twin (tests/test_device_batches.py).
"""
from __future__ import annotations

import jax.numpy as jnp

__all__ = ["from_sixd", "to_matrices", "to_sixd", "matmul", "from_rotvec", "slerp"]

_EPS = 1e-12  # floor on squared column norms (`rotations.sixd_to_rotmat`)


def from_sixd(x):
    """6D (..., 6) (layout R00, R01, R10, R11, R20, R21) -> 9 rows of shape (...): Gram-Schmidt,
    third column the cross product."""
    a0, b0, a1, b1, a2, b2 = (x[..., i] for i in range(6))
    n = 1.0 / jnp.sqrt(jnp.maximum(a0 * a0 + a1 * a1 + a2 * a2, _EPS))
    a0, a1, a2 = a0 * n, a1 * n, a2 * n
    d = a0 * b0 + a1 * b1 + a2 * b2
    b0, b1, b2 = b0 - d * a0, b1 - d * a1, b2 - d * a2
    n = 1.0 / jnp.sqrt(jnp.maximum(b0 * b0 + b1 * b1 + b2 * b2, _EPS))
    b0, b1, b2 = b0 * n, b1 * n, b2 * n
    return (a0, b0, a1 * b2 - a2 * b1,
            a1, b1, a2 * b0 - a0 * b2,
            a2, b2, a0 * b1 - a1 * b0)


def to_matrices(r):
    """9 rows (...) -> (..., 3, 3)."""
    return jnp.stack(r, -1).reshape(*r[0].shape, 3, 3)


def to_sixd(r):
    """9 rows (...) -> 6D (..., 6)."""
    return jnp.stack([r[0], r[1], r[3], r[4], r[6], r[7]], -1)


def matmul(a, b, *, transpose_a: bool = False):
    """Rows of a @ b (or a^T @ b)."""
    def A(i, k):
        return a[3 * k + i] if transpose_a else a[3 * i + k]
    return tuple(A(i, 0) * b[j] + A(i, 1) * b[3 + j] + A(i, 2) * b[6 + j]
                 for i in range(3) for j in range(3))


def from_rotvec(x, y, z):
    """Axis-angle components -> rotation rows (Rodrigues, Taylor series near 0, as
    `rotations.rotvec_to_rotmat`)."""
    xx, yy, zz = x * x, y * y, z * z
    t2 = xx + yy + zz
    small = t2 < 1e-6
    t = jnp.sqrt(jnp.where(small, 1.0, t2))
    a = jnp.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0,
                  2.0 * jnp.square(jnp.sin(0.5 * t) / t))
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    ax, ay, az = a * x, a * y, a * z
    return (1.0 - b * (yy + zz), bxy - az, bxz + ay,
            bxy + az, 1.0 - b * (xx + zz), byz - ax,
            bxz - ay, byz + ax, 1.0 - b * (xx + yy))


def _axis_near_pi(r, c):
    """Unit rotation axis u of rows r (cos of the angle c) when the angle is near pi: from the
    symmetric part, (R + R^T) / 2 - c I = (1 - c) u u^T, the column of the largest diagonal
    entry, normalised, signed by the skew part (2 sin(angle) u)."""
    s01, s02, s12 = 0.5 * (r[1] + r[3]), 0.5 * (r[2] + r[6]), 0.5 * (r[5] + r[7])
    d0, d1, d2 = r[0] - c, r[4] - c, r[8] - c
    pick0 = (d0 >= d1) & (d0 >= d2)
    pick1 = ~pick0 & (d1 >= d2)
    cols = ((d0, s01, s02), (s01, d1, s12), (s02, s12, d2))
    u = tuple(jnp.where(pick0, cols[0][i], jnp.where(pick1, cols[1][i], cols[2][i]))
              for i in range(3))
    skew = (r[7] - r[5], r[2] - r[6], r[3] - r[1])
    sign = jnp.where(u[0] * skew[0] + u[1] * skew[1] + u[2] * skew[2] < 0, -1.0, 1.0)
    n = sign / jnp.sqrt(jnp.maximum(u[0] * u[0] + u[1] * u[1] + u[2] * u[2], _EPS))
    return u[0] * n, u[1] * n, u[2] * n


def slerp(a, b, t):
    """Rows of a @ exp(t log(a^T b)) (`np_rotations.slerp_rotmat`): the relative rotation's log
    from its skew part and trace, and, beyond ~148 degrees where the skew part loses the axis,
    from its symmetric part; exactly `a` where t == 0."""
    r = matmul(a, b, transpose_a=True)
    v = (0.5 * (r[7] - r[5]), 0.5 * (r[2] - r[6]), 0.5 * (r[3] - r[1]))  # sin(th) * axis
    s = jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    c = 0.5 * (r[0] + r[4] + r[8] - 1.0)
    th = jnp.arctan2(s, c)
    scale = jnp.where(s > 1e-12, th / jnp.maximum(s, 1e-12), 1.0)
    far = c < -0.85
    u = _axis_near_pi(r, c)
    w = tuple(jnp.where(far, u[i] * th, v[i] * scale) * t for i in range(3))
    out = matmul(a, from_rotvec(*w))
    return tuple(jnp.where(t == 0, a[i], out[i]) for i in range(9))
