"""posebert_jax.maths.rotations against SciPy's Rotation (an independent implementation)."""
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from posebert_jax.maths import rotations

ATOL32 = 2e-5

# Tests call jitted versions: one XLA compile per function and shape is far cheaper on this
# CPU than compiling every primitive of an eager call. `rotations` itself is used where eager
# behaviour (errors, plain calls) is what is tested.
_STATIC = {"euler_to_rotmat": ("order", "degrees"), "rotmat_to_euler": ("order", "degrees"),
           "axis_rotmat": ("axis",)}
rot = types.SimpleNamespace(**{
    name: jax.jit(getattr(rotations, name), static_argnames=_STATIC.get(name, ()))
    for name in rotations.__all__})


def _rng(seed=0):
    return np.random.default_rng(seed)


def _random_rotvecs(n, seed=0):
    """Random rotation vectors including tiny angles and angles close to pi."""
    rng = _rng(seed)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, n - 8),
                             [0.0, 1e-8, 1e-5, 1e-3, 0.1, np.pi - 1e-3, np.pi - 1e-5, np.pi]])
    return axes * angles[:, None]


def _canon(q):
    return np.where(q[..., 3:] < 0, -q, q)


def test_rotvec_to_rotmat_matches_scipy():
    v = _random_rotvecs(200)
    want = Rotation.from_rotvec(v).as_matrix()
    got = np.asarray(rot.rotvec_to_rotmat(v.astype(np.float32)))
    np.testing.assert_allclose(got, want, atol=ATOL32)


def test_rotmat_to_rotvec_matches_scipy_and_handles_pi():
    v = _random_rotvecs(200, seed=1)
    R = Rotation.from_rotvec(v).as_matrix().astype(np.float32)
    got = np.asarray(rot.rotmat_to_rotvec(R))
    # Away from pi the rotation vector is unique.
    angle = np.linalg.norm(v, axis=-1)
    far = angle < np.pi - 1e-2
    np.testing.assert_allclose(got[far], Rotation.from_matrix(R[far]).as_rotvec(), atol=ATOL32)
    # Near pi +-axis are (nearly) equivalent: compare the rotations and the angles.
    np.testing.assert_allclose(Rotation.from_rotvec(got).as_matrix(), R, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), angle, atol=1e-4)
    # Exactly 180 degrees about each axis.
    for axis in np.eye(3):
        Rpi = Rotation.from_rotvec(np.pi * axis).as_matrix()
        g = np.asarray(rot.rotmat_to_rotvec(Rpi.astype(np.float32)))
        np.testing.assert_allclose(np.abs(g), np.pi * axis, atol=1e-5)


def test_quaternions_match_scipy():
    r = Rotation.random(200, random_state=2)
    q, R = r.as_quat(), r.as_matrix()
    np.testing.assert_allclose(np.asarray(rot.quat_to_rotmat(q.astype(np.float32))), R, atol=ATOL32)
    got = np.asarray(rot.rotmat_to_quat(R.astype(np.float32)))
    np.testing.assert_allclose(got, _canon(q), atol=ATOL32)
    assert (got[:, 3] >= 0).all()
    # Non-unit quaternions are normalised (SciPy does the same).
    np.testing.assert_allclose(np.asarray(rot.quat_to_rotmat(3.0 * q)), R, atol=1e-5)
    # rotvec <-> quat
    v = r.as_rotvec()
    np.testing.assert_allclose(np.asarray(rot.rotvec_to_quat(v)), _canon(q), atol=ATOL32)
    np.testing.assert_allclose(np.asarray(rot.quat_to_rotvec(q)), v, atol=ATOL32)


def test_quat_multiply_and_conjugate_match_scipy():
    a, b = Rotation.random(50, random_state=3), Rotation.random(50, random_state=4)
    got = np.asarray(rot.quat_multiply(a.as_quat(), b.as_quat()))
    np.testing.assert_allclose(_canon(got), _canon((a * b).as_quat()), atol=ATOL32)
    np.testing.assert_allclose(np.asarray(rot.quat_conjugate(a.as_quat())),
                               a.inv().as_quat(), atol=ATOL32)


@pytest.mark.parametrize("order", ["ZYX", "XYZ", "ZXY", "YXZ", "YZX", "XZY", "ZXZ",
                                   "xyz", "zyx", "zxy"])
@pytest.mark.parametrize("degrees", [True, False])
def test_euler_to_rotmat_matches_scipy(order, degrees):
    rng = _rng(5)
    a = rng.uniform(-np.pi, np.pi, size=(64, 3))
    if degrees:
        a = np.rad2deg(a)
    want = Rotation.from_euler(order, a, degrees=degrees).as_matrix()
    got = np.asarray(rot.euler_to_rotmat(a.astype(np.float32), order=order, degrees=degrees))
    np.testing.assert_allclose(got, want, atol=ATOL32)


def test_euler_bvh_semantics_hand_computed():
    # BVH "Zrotation Yrotation Xrotation" with (z, y, x) means Rz(z) @ Ry(y) @ Rx(x).
    z, y, x = 30.0, -50.0, 70.0

    def Rz(t):
        c, s = np.cos(np.deg2rad(t)), np.sin(np.deg2rad(t))
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    def Ry(t):
        c, s = np.cos(np.deg2rad(t)), np.sin(np.deg2rad(t))
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    def Rx(t):
        c, s = np.cos(np.deg2rad(t)), np.sin(np.deg2rad(t))
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

    got = np.asarray(rot.euler_to_rotmat(np.array([z, y, x]), order="ZYX"))
    np.testing.assert_allclose(got, Rz(z) @ Ry(y) @ Rx(x), atol=1e-6)
    # Fewer channels (e.g. a BVH joint with only Xrotation Zrotation).
    got2 = np.asarray(rot.euler_to_rotmat(np.array([x, z]), order="XZ"))
    np.testing.assert_allclose(got2, Rx(x) @ Rz(z), atol=1e-6)
    got1 = np.asarray(rot.euler_to_rotmat(np.array([y]), order="Y"))
    np.testing.assert_allclose(got1, Ry(y), atol=1e-6)


@pytest.mark.parametrize("order", ["ZYX", "XYZ", "ZXY", "YXZ", "xyz", "zyx"])
def test_rotmat_to_euler_inverts_and_matches_scipy(order):
    r = Rotation.random(100, random_state=6)
    R = r.as_matrix().astype(np.float32)
    e = np.asarray(rot.rotmat_to_euler(R, order=order))
    np.testing.assert_allclose(np.asarray(rot.euler_to_rotmat(e, order=order)), R, atol=ATOL32)
    np.testing.assert_allclose(e, r.as_euler(order, degrees=True), atol=1e-3)
    # Gimbal lock still gives a valid decomposition.
    for mid in [90.0, -90.0]:
        Rl = Rotation.from_euler(order, [20.0, mid, 35.0], degrees=True).as_matrix()
        el = np.asarray(rot.rotmat_to_euler(Rl, order=order))
        np.testing.assert_allclose(el[1], mid, atol=1e-3)
        np.testing.assert_allclose(np.asarray(rot.euler_to_rotmat(el, order=order)), Rl, atol=1e-5)


def test_sixd_layout_and_round_trip():
    R = Rotation.random(100, random_state=7).as_matrix().astype(np.float32)
    x = np.asarray(rot.rotmat_to_sixd(R))
    np.testing.assert_array_equal(x, R[..., :, :2].reshape(-1, 6))
    np.testing.assert_allclose(np.asarray(rot.sixd_to_rotmat(x)), R, atol=ATOL32)


def test_sixd_to_rotmat_gram_schmidt_reference():
    x = _rng(8).normal(size=(100, 6))
    m = x.reshape(-1, 3, 2)
    a1, a2 = m[..., 0], m[..., 1]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    b2 = a2 - np.sum(b1 * a2, -1, keepdims=True) * b1
    b2 /= np.linalg.norm(b2, axis=-1, keepdims=True)
    want = np.stack([b1, b2, np.cross(b1, b2)], -1)
    got = np.asarray(rot.sixd_to_rotmat(x.astype(np.float32)))
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(got @ np.swapaxes(got, -1, -2), np.broadcast_to(np.eye(3), got.shape),
                               atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(got), 1.0, atol=1e-5)


def test_outputs_orthonormal_det_one():
    v = _random_rotvecs(100, seed=9)
    q = Rotation.random(100, random_state=9).as_quat()
    e = _rng(9).uniform(-180, 180, (100, 3))
    for R in [rot.rotvec_to_rotmat(v), rot.quat_to_rotmat(q), rot.euler_to_rotmat(e, order="ZYX")]:
        R = np.asarray(R, dtype=np.float64)
        np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                                   atol=1e-5)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)


def test_leading_dims_and_unbatched():
    v = _random_rotvecs(24, seed=10).reshape(2, 3, 4, 3)
    R = rot.rotvec_to_rotmat(v)
    assert R.shape == (2, 3, 4, 3, 3)
    assert rot.rotmat_to_rotvec(R).shape == (2, 3, 4, 3)
    assert rot.rotmat_to_sixd(R).shape == (2, 3, 4, 6)
    assert rot.sixd_to_rotmat(rot.rotmat_to_sixd(R)).shape == (2, 3, 4, 3, 3)
    assert rot.rotmat_to_quat(R).shape == (2, 3, 4, 4)
    assert rot.geodesic_distance(R, R).shape == (2, 3, 4)
    assert rot.slerp_rotmat(R, R, np.full((2, 3, 4), 0.5)).shape == (2, 3, 4, 3, 3)
    assert rot.euler_to_rotmat(np.zeros((2, 3, 4, 3)), "ZYX").shape == (2, 3, 4, 3, 3)
    assert rot.rotvec_to_rotmat(np.zeros(3)).shape == (3, 3)
    assert rot.rotmat_to_rotvec(np.eye(3)).shape == (3,)
    assert rot.rotvec_to_rotmat(np.zeros(3, dtype=np.int32)).dtype == jnp.float32


def test_float64_preserved_and_accurate():
    with jax.enable_x64(True):
        v = _random_rotvecs(100, seed=11)
        R = Rotation.from_rotvec(v).as_matrix()
        fns = [
            (rot.rotvec_to_rotmat(v), R),
            (rot.quat_to_rotmat(Rotation.from_matrix(R).as_quat()), R),
            (rot.sixd_to_rotmat(rot.rotmat_to_sixd(R)), R),
            (rot.euler_to_rotmat(Rotation.from_matrix(R).as_euler("ZYX"), "ZYX", degrees=False), R),
            (rot.rotvec_to_rotmat(rot.rotmat_to_rotvec(R)), R),
        ]
        for got, want in fns:
            assert got.dtype == jnp.float64
            np.testing.assert_allclose(np.asarray(got), want, atol=1e-12)
        d = rot.geodesic_distance(R, R)
        assert d.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(d), 0.0, atol=1e-7)
    # And float32 in, float32 out, outside the context.
    assert rot.rotvec_to_rotmat(np.zeros(3, np.float32)).dtype == jnp.float32


def test_round_trips():
    v = _random_rotvecs(100, seed=12)
    far = np.linalg.norm(v, axis=-1) < np.pi - 1e-2
    v32 = v.astype(np.float32)
    np.testing.assert_allclose(np.asarray(rot.rotmat_to_rotvec(rot.rotvec_to_rotmat(v32)))[far],
                               v[far], atol=1e-4)
    np.testing.assert_allclose(np.asarray(rot.quat_to_rotvec(rot.rotvec_to_quat(v32)))[far],
                               v[far], atol=1e-4)
    R = Rotation.from_rotvec(v).as_matrix().astype(np.float32)
    np.testing.assert_allclose(np.asarray(rot.quat_to_rotmat(rot.rotmat_to_quat(R))), R, atol=ATOL32)


def _special_mats():
    eye = np.eye(3, dtype=np.float32)
    pis = [Rotation.from_rotvec(np.pi * a).as_matrix().astype(np.float32) for a in np.eye(3)]
    diag = Rotation.from_rotvec(np.pi * np.ones(3) / np.sqrt(3)).as_matrix().astype(np.float32)
    return [eye, *pis, diag]


@pytest.mark.parametrize("name,fn", [
    ("rotmat_to_rotvec", lambda R: rot.rotmat_to_rotvec(R).sum()),
    ("rotmat_to_quat", lambda R: (rot.rotmat_to_quat(R) * jnp.arange(1.0, 5.0)).sum()),
    ("sixd", lambda R: (rot.sixd_to_rotmat(rot.rotmat_to_sixd(R)) ** 2 * jnp.arange(9.0).reshape(3, 3)).sum()),
    ("geodesic_to_identity", lambda R: rot.geodesic_distance(jnp.eye(3), R)),
    ("geodesic_to_self", lambda R: rot.geodesic_distance(R, R)),
    ("slerp", lambda R: rot.slerp_rotmat(R, R, 0.3).sum()),
    ("slerp_to_identity", lambda R: rot.slerp_rotmat(jnp.eye(3), R, 0.3).sum()),
    ("euler", lambda R: rot.rotmat_to_euler(R, order="ZYX").sum()),
])
def test_finite_gradients_at_identity_and_pi(name, fn):
    g = jax.jit(jax.grad(fn))
    for R in _special_mats():
        if name == "euler" and not np.allclose(R, np.eye(3)):
            continue  # Euler angles have gimbal lock; only the identity is required here
        grad = np.asarray(g(jnp.asarray(R)))
        assert np.isfinite(grad).all(), (name, R)
        assert np.isfinite(np.asarray(fn(jnp.asarray(R)))).all()


def test_finite_gradients_rotvec_functions():
    def f(v):
        return (rot.rotvec_to_rotmat(v).sum() + rot.rotvec_to_quat(v).sum()
                + rot.quat_to_rotvec(rot.rotvec_to_quat(v)).sum())
    g = jax.jit(jax.grad(f))
    for v in [np.zeros(3), np.array([1e-7, 0, 0]), np.array([np.pi, 0, 0]),
              np.pi * np.ones(3) / np.sqrt(3)]:
        assert np.isfinite(np.asarray(g(jnp.asarray(v, jnp.float32)))).all()
    # At the identity d R / d v = skew(e_i) exactly.
    J = np.asarray(jax.jacfwd(rot.rotvec_to_rotmat)(jnp.zeros(3)))
    for i, e in enumerate(np.eye(3)):
        np.testing.assert_allclose(J[..., i], np.cross(e, np.eye(3), axis=0), atol=1e-6)
    # sixd_to_rotmat on degenerate input is finite too.
    gs = jax.grad(lambda x: rot.sixd_to_rotmat(x).sum())(jnp.zeros(6))
    assert np.isfinite(np.asarray(gs)).all()


def test_geodesic_distance_matches_scipy():
    a, b = Rotation.random(100, random_state=13), Rotation.random(100, random_state=14)
    want = (a.inv() * b).magnitude()
    got = np.asarray(rot.geodesic_distance(a.as_matrix().astype(np.float32),
                                           b.as_matrix().astype(np.float32)))
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(np.asarray(rot.geodesic_distance(b.as_matrix(), a.as_matrix())), want, atol=1e-5)
    # Exact small and near-pi angles (where arccos would be inaccurate).
    for ang in [0.0, 1e-4, 0.5, np.pi - 1e-4, np.pi]:
        R = Rotation.from_rotvec([0, ang, 0]).as_matrix()
        np.testing.assert_allclose(float(rot.geodesic_distance(np.eye(3), R.astype(np.float32))), ang,
                                   atol=1e-6)


def test_slerp_matches_scipy():
    keys = Rotation.random(2, random_state=15)
    t = np.linspace(0, 1, 11)
    want = Slerp([0, 1], keys)(t).as_matrix()
    R0 = np.broadcast_to(keys[0].as_matrix(), (11, 3, 3))
    R1 = np.broadcast_to(keys[1].as_matrix(), (11, 3, 3))
    got = np.asarray(rot.slerp_rotmat(R0.astype(np.float32), R1.astype(np.float32), t.astype(np.float32)))
    np.testing.assert_allclose(got, want, atol=ATOL32)
    # Quaternion slerp: endpoints and shortest path (q1 and -q1 give the same path).
    q0, q1 = keys.as_quat()
    qa = np.asarray(rot.quat_slerp(q0, q1, t))
    qb = np.asarray(rot.quat_slerp(q0, -q1, t))
    np.testing.assert_allclose(np.abs(np.sum(qa * qb, -1)), 1.0, atol=1e-6)
    np.testing.assert_allclose(Rotation.from_quat(qa).as_matrix(), want, atol=ATOL32)
    np.testing.assert_allclose(qa[0], q0, atol=1e-6)
    # Many pairs batched, with per-pair t.
    a, b = Rotation.random(20, random_state=16), Rotation.random(20, random_state=17)
    tt = _rng(18).uniform(size=20)
    want2 = np.stack([Slerp([0, 1], Rotation.concatenate([a[i], b[i]]))(tt[i]).as_matrix()
                      for i in range(20)])
    np.testing.assert_allclose(np.asarray(rot.slerp_rotmat(a.as_matrix(), b.as_matrix(), tt)), want2,
                               atol=ATOL32)
    # Identical endpoints (small-angle branch).
    np.testing.assert_allclose(np.asarray(rot.slerp_rotmat(R0, R0, t)), R0, atol=1e-5)


def test_jit_and_vmap():
    v = _random_rotvecs(16, seed=19).astype(np.float32)
    R = np.asarray(rot.rotvec_to_rotmat(v))
    np.testing.assert_allclose(np.asarray(jax.jit(rotations.rotvec_to_rotmat)(v)), R, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(rotations.rotvec_to_rotmat))(v)), R, atol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(rotations.rotmat_to_rotvec))(R)),
                               np.asarray(rot.rotmat_to_rotvec(R)), atol=1e-6)
    e = jax.jit(rotations.euler_to_rotmat, static_argnames=("order", "degrees"))(np.zeros((4, 3)), order="ZYX")
    np.testing.assert_allclose(np.asarray(e), np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-7)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="rotvec"):
        rotations.rotvec_to_rotmat(np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        rotations.rotmat_to_quat(np.zeros((4, 3, 2)))
    with pytest.raises(ValueError, match="6"):
        rotations.sixd_to_rotmat(np.zeros(5))
    with pytest.raises(ValueError, match="order"):
        rotations.euler_to_rotmat(np.zeros(3), order="ZyX")
    with pytest.raises(ValueError, match="order"):
        rotations.euler_to_rotmat(np.zeros(3), order="ABC")
    with pytest.raises(ValueError, match="angles"):
        rotations.euler_to_rotmat(np.zeros(2), order="ZYX")
    with pytest.raises(ValueError, match="distinct"):
        rotations.rotmat_to_euler(np.eye(3), "ZXZ")
