"""NumPy rotation helpers (posebert_jax.maths.np_rotations) against SciPy, QR, per-frame loops and their
JAX twins (posebert_jax.maths.rotations, posebert_jax.maths.kinematics)."""
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot
from scipy.spatial.transform import Slerp

from posebert_jax.maths import kinematics
from posebert_jax.maths import np_rotations as npr
from posebert_jax.maths import rotations as jrot
from motion_fixtures import qr_orthonormalise, ref_fk


def rand_rot(n, seed=0):
    return Rot.random(n, random_state=seed).as_matrix()




# ------------------------------------------------------------------------------------ 6D
def test_sixd_layout_and_round_trip():
    R = rand_rot(50).astype(np.float32).reshape(5, 10, 3, 3)
    x = npr.rotmat_to_sixd(R)
    # official layout: first two columns, row-major -> (R00, R01, R10, R11, R20, R21)
    np.testing.assert_array_equal(x[0, 0], [R[0, 0, 0, 0], R[0, 0, 0, 1], R[0, 0, 1, 0],
                                            R[0, 0, 1, 1], R[0, 0, 2, 0], R[0, 0, 2, 1]])
    np.testing.assert_allclose(npr.sixd_to_rotmat(x), R, atol=1e-6)
    # Gram-Schmidt of arbitrary 6 numbers is a rotation
    y = npr.sixd_to_rotmat(np.random.default_rng(0).normal(size=(20, 6)))
    np.testing.assert_allclose(y @ np.swapaxes(y, -1, -2), np.broadcast_to(np.eye(3), y.shape),
                               atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(y), 1.0, atol=1e-6)


def test_sixd_roundtrip_and_gram_schmidt_reference():
    r = Rot.random(5, random_state=2).as_matrix()
    six = npr.rotmat_to_sixd(r)
    np.testing.assert_array_equal(six[:, :2], r[:, 0, :2])  # layout R[..., :, :2] flattened
    np.testing.assert_allclose(npr.sixd_to_rotmat(six), r, atol=1e-12)
    noisy = six + 0.2 * np.random.default_rng(3).normal(size=six.shape)
    np.testing.assert_allclose(npr.sixd_to_rotmat(noisy), qr_orthonormalise(noisy), atol=1e-12)


def test_sixd_matches_jax_rotations():
    rng = np.random.default_rng(4)
    R = rand_rot(60, 8).astype(np.float32).reshape(3, 20, 3, 3)
    np.testing.assert_array_equal(npr.rotmat_to_sixd(R), np.asarray(jrot.rotmat_to_sixd(R)))
    x = rng.normal(size=(3, 20, 6)).astype(np.float32)
    np.testing.assert_allclose(npr.sixd_to_rotmat(x), np.asarray(jrot.sixd_to_rotmat(x)),
                               atol=1e-5)


def test_sixd_dtypes_and_degenerate_input():
    x = np.random.default_rng(5).normal(size=(4, 6))
    for dt in (np.float32, np.float64):
        assert npr.sixd_to_rotmat(x.astype(dt)).dtype == dt
        assert npr.rotmat_to_sixd(npr.sixd_to_rotmat(x.astype(dt))).dtype == dt
    assert npr.sixd_to_rotmat(np.arange(12).reshape(2, 6)).dtype == np.float64
    # zero-norm columns are guarded: finite output, never NaN
    for dt in (np.float32, np.float64):
        z = npr.sixd_to_rotmat(np.zeros((3, 6), dt))
        assert z.dtype == dt and np.isfinite(z).all()
    with pytest.raises(ValueError, match="expected"):
        npr.sixd_to_rotmat(np.zeros((2, 5)))


# --------------------------------------------------------------------- axis-angle, quaternions
def test_rotvec_and_quat_against_scipy():
    rng = np.random.default_rng(0)
    for scale in (3.0, 1e-5, 0.0):
        v = rng.normal(size=(200, 3)) * scale
        np.testing.assert_allclose(npr.rotvec_to_rotmat(v), Rot.from_rotvec(v).as_matrix(),
                                   atol=1e-12)
    R = rand_rot(300, 2)
    # include the 180-degree cases, where naive formulas break
    R = np.concatenate([R, Rot.from_rotvec(np.pi * np.array(
        [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.6, 0.8, 0]])).as_matrix()])
    q = npr.rotmat_to_quat(R)
    ref = Rot.from_matrix(R).as_quat()
    ref = np.where(ref[:, 3:] < 0, -ref, ref)
    same = np.minimum(np.abs(q - ref).max(-1), np.abs(q + ref).max(-1))  # w = 0: both signs
    assert same.max() < 1e-9
    np.testing.assert_allclose(npr.quat_to_rotmat(q), R, atol=1e-9)
    for axis in range(3):
        e = np.zeros(3)
        e[axis] = 0.7
        np.testing.assert_allclose(npr.axis_angle_rotmat(np.array(0.7), axis),
                                   Rot.from_rotvec(e).as_matrix(), atol=1e-6)


def test_rotvec_quat_match_jax_rotations_and_keep_dtype():
    rng = np.random.default_rng(6)
    v = (rng.normal(size=(100, 3)) * 2).astype(np.float32)
    np.testing.assert_allclose(npr.rotvec_to_rotmat(v), np.asarray(jrot.rotvec_to_rotmat(v)),
                               atol=1e-5)
    R = rand_rot(100, 9).astype(np.float32)
    np.testing.assert_allclose(npr.rotmat_to_quat(R), np.asarray(jrot.rotmat_to_quat(R)),
                               atol=1e-5)
    for axis, name in enumerate("xyz"):
        np.testing.assert_allclose(npr.axis_angle_rotmat(v[:, 0], axis),
                                   np.asarray(jrot.axis_rotmat(v[:, 0], name)), atol=1e-6)
    for dt in (np.float32, np.float64):
        assert npr.rotvec_to_rotmat(v.astype(dt)).dtype == dt
        assert npr.rotmat_to_quat(R.astype(dt)).dtype == dt
        assert npr.quat_to_rotmat(npr.rotmat_to_quat(R.astype(dt))).dtype == dt
        assert npr.axis_angle_rotmat(v[:, 0].astype(dt), 1).dtype == np.float32
    assert npr.rotvec_to_rotmat(np.zeros((2, 3), int)).dtype == np.float32


# ----------------------------------------------------------------------------------- slerp
def test_slerp_against_scipy_including_far_pairs():
    rng = np.random.default_rng(3)
    R0 = Rot.random(400, random_state=4)
    # near pairs (like consecutive frames) and arbitrary pairs (up to ~180 degrees)
    R1 = Rot.concatenate([R0[:200] * Rot.from_rotvec(rng.normal(size=(200, 3)) * 0.1),
                          Rot.random(200, random_state=5)])
    t = rng.random(400)
    out = npr.slerp_rotmat(R0.as_matrix(), R1.as_matrix(), t)
    ref = np.stack([Slerp([0, 1], Rot.concatenate([R0[i], R1[i]]))(t[i]).as_matrix()
                    for i in range(400)])
    np.testing.assert_allclose(out, ref, atol=1e-9)
    # t = 0 is exactly R0, t = 1 is R1
    A = R0.as_matrix().astype(np.float32)
    np.testing.assert_array_equal(npr.slerp_rotmat(A, R1.as_matrix(), np.zeros(400)), A)
    np.testing.assert_allclose(npr.slerp_rotmat(R0.as_matrix(), R1.as_matrix(), np.ones(400)),
                               R1.as_matrix(), atol=1e-9)


def test_slerp_matches_jax_rotations_and_keeps_dtype():
    rng = np.random.default_rng(7)
    R0 = rand_rot(200, 10).astype(np.float32)
    R1 = rand_rot(200, 11).astype(np.float32)
    t = rng.random(200).astype(np.float32)
    out = npr.slerp_rotmat(R0, R1, t)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, np.asarray(jrot.slerp_rotmat(R0, R1, t)), atol=1e-4)
    assert npr.slerp_rotmat(R0.astype(np.float64), R1, t).dtype == np.float64


# ------------------------------------------------------------------------ forward kinematics


def test_forward_kinematics():
    parents = (-1, 0, 1, 0, 3, 3)
    offsets = np.random.default_rng(0).normal(size=(6, 3))
    R = rand_rot(7 * 6, 6).reshape(7, 6, 3, 3)
    root = np.random.default_rng(1).normal(size=(7, 3))
    G, p = npr.forward_kinematics(R, offsets, parents, root)
    np.testing.assert_allclose(p, ref_fk(R, offsets, parents, root), atol=1e-12)
    np.testing.assert_allclose(G[:, 2], R[:, 0] @ R[:, 1] @ R[:, 2], atol=1e-12)
    with pytest.raises(ValueError, match="disagree on J"):
        npr.forward_kinematics(R, offsets[:5], parents, root)


def test_forward_kinematics_matches_jax_kinematics():
    parents = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 8)
    rng = np.random.default_rng(2)
    offsets = rng.normal(size=(11, 3)).astype(np.float32)
    R = rand_rot(2 * 5 * 11, 12).astype(np.float32).reshape(2, 5, 11, 3, 3)
    root = rng.normal(size=(2, 5, 3)).astype(np.float32)
    G, p = npr.forward_kinematics(R, offsets, parents, root)
    assert G.dtype == p.dtype == np.float32
    Gj, pj = kinematics.forward_kinematics(jnp.asarray(R), jnp.asarray(offsets), parents,
                                           jnp.asarray(root))
    np.testing.assert_allclose(G, np.asarray(Gj), atol=1e-5)
    np.testing.assert_allclose(p, np.asarray(pj), atol=1e-5)
    # no root translation: the root sits at offsets[0]
    _, p0 = npr.forward_kinematics(R, offsets, parents)
    np.testing.assert_allclose(p0[..., 0, :], np.broadcast_to(offsets[0], (2, 5, 3)), atol=0)
    assert npr.forward_kinematics(R.astype(np.float64), offsets, parents, root)[1].dtype == \
        np.float64


# ---------------------------------------------------------------------------------- Euler, rest
@pytest.mark.parametrize("order", ["ZXY", "XYZ", "zyx", "xzy", "ZX", "yz", "Y", "x"])
def test_euler_against_scipy_and_the_jax_twin(order):
    ang = np.random.default_rng(7).uniform(-180, 180, (64, len(order)))
    R = npr.euler_to_rotmat(ang, order)  # uppercase intrinsic, lowercase extrinsic (SciPy's)
    np.testing.assert_allclose(R, Rot.from_euler(order, ang, degrees=True).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(npr.euler_to_rotmat(np.deg2rad(ang), order, degrees=False), R,
                               atol=1e-12)
    assert npr.euler_to_rotmat(ang.astype(np.float32), order).dtype == np.float32
    np.testing.assert_allclose(npr.euler_to_rotmat(ang.astype(np.float32), order),
                               np.asarray(jrot.euler_to_rotmat(ang.astype(np.float32), order)),
                               atol=1e-5)
    with pytest.raises(ValueError, match="order"):
        npr.euler_to_rotmat(ang, "XyZ")
    with pytest.raises(ValueError, match="shape"):
        npr.euler_to_rotmat(ang[:, :1], "XYZ")


def test_rest_positions_by_hand():
    # a chain 0 -> 1 -> 2 plus a branch 0 -> 3: positions are the offsets summed to the root
    off = np.array([[1.0, 0, 0], [0, 2, 0], [0, 0, 3], [-1, -1, 0]])
    np.testing.assert_array_equal(npr.rest_positions(off, (-1, 0, 1, 0)),
                                  [[1, 0, 0], [1, 2, 0], [1, 2, 3], [0, -1, 0]])
