"""Component-row rotation maths (`data.batch_maths`) against the `np_rotations` references."""
import numpy as np
from scipy.spatial.transform import Rotation as Rot

from posebert_jax.data import batch_maths as BM
from posebert_jax.maths import np_rotations as npr


def rotations(n, seed, scale=None):
    rng = np.random.default_rng(seed)
    if scale is None:
        return Rot.random(n, random_state=seed).as_matrix().astype(np.float32)
    return Rot.from_rotvec(rng.normal(size=(n, 3)) * scale).as_matrix().astype(np.float32)


def test_rows_round_trip_and_sixd():
    R = rotations(500, 0).reshape(5, 10, 10, 3, 3)
    np.testing.assert_array_equal(BM.from_rows(BM.to_rows(R), (5, 10, 10)), R)
    x = np.random.default_rng(1).normal(size=(7, 11, 6)).astype(np.float32)  # any 6 numbers
    np.testing.assert_allclose(BM.from_rows(BM.sixd_rows(x), (7, 11)), npr.sixd_to_rotmat(x),
                               atol=2e-6)
    np.testing.assert_allclose(BM.from_rows(BM.sixd_rows(npr.rotmat_to_sixd(R)), (5, 10, 10)),
                               R, atol=2e-6)


def test_matmul_and_rotvec_rows():
    A, B = rotations(300, 2), rotations(300, 3)
    a, b = BM.to_rows(A), BM.to_rows(B)
    np.testing.assert_allclose(BM.from_rows(BM.matmul_rows(a, b), (300,)), A @ B, atol=2e-6)
    np.testing.assert_allclose(BM.from_rows(BM.matmul_rows(a, b, transpose_a=True), (300,)),
                               np.swapaxes(A, -1, -2) @ B, atol=2e-6)
    v = np.random.default_rng(4).normal(size=(300, 3)).astype(np.float32)
    v[:5] *= 1e-5  # the Taylor branch
    np.testing.assert_allclose(BM.from_rows(BM.rotvec_rows(np.ascontiguousarray(v.T)), (300,)),
                               npr.rotvec_to_rotmat(v), atol=2e-6)


def test_slerp_rows_equal_slerp_rotmat_near_and_far():
    n = 400
    A = rotations(n, 5)
    B = A @ np.concatenate([rotations(n // 2, 6, scale=0.3), rotations(n // 2, 7)])  # near, far
    t = np.random.default_rng(8).random(n).astype(np.float32)
    t[:20] = 0.0
    t[20:40] = 1.0
    got = BM.from_rows(BM.slerp_rows(BM.to_rows(A), BM.to_rows(B), t), (n,))
    np.testing.assert_allclose(got, npr.slerp_rotmat(A, B, t), atol=2e-5)
    np.testing.assert_array_equal(got[:20], A[:20])  # t == 0 copies the frame exactly
    np.testing.assert_allclose(got[20:40], B[20:40], atol=2e-5)
    # a hand case: half-way about z between 0 and 90 degrees is 45 degrees
    z = lambda deg: Rot.from_euler("z", deg, degrees=True).as_matrix().astype(np.float32)
    half = BM.from_rows(BM.slerp_rows(BM.to_rows(z(0)[None]), BM.to_rows(z(90)[None]),
                                      np.float32([0.5])), (1,))
    np.testing.assert_allclose(half[0], z(45), atol=1e-6)
