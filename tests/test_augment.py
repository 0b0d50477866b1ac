"""Augmentations: mirroring (involution, FK-consistent), yaw, time-warp, reversal, camera."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot
from scipy.spatial.transform import Slerp

from posebert_jax.data import augment as A
from posebert_jax.maths import np_rotations as npr
from posebert_jax.data import representations as rep
from posebert_jax.maths.skeleton import SMPL_JOINT_NAMES, SMPL_PARENTS
from motion_fixtures import ref_fk




# LAFAN1-like: bones along local x, left/right differ in the sign of z; root offset off-plane
LAFAN_NAMES = ("Hips", "LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg", "Spine", "Neck",
               "LeftShoulder", "LeftArm", "RightShoulder", "RightArm")
LAFAN_PARENTS = (-1, 0, 1, 0, 3, 0, 5, 6, 7, 6, 9)
LAFAN_OFFSETS = np.array([[0.3, 0.9, -0.2], [0.0, 0.02, 0.1], [0.43, 0, 0], [0.0, 0.02, -0.1],
                          [0.43, 0, 0], [0.07, -0.03, 0], [0.5, 0, 0], [0.2, -0.01, 0.06],
                          [0.11, 0, 0], [0.2, -0.01, -0.06], [0.11, 0, 0]])


def smpl_offsets():
    """A symmetric SMPL-like T-pose: Y up, X lateral (left = +x)."""
    rng = np.random.default_rng(0)
    off = np.zeros((24, 3))
    for j, n in enumerate(SMPL_JOINT_NAMES):
        if n.startswith("left_"):
            off[j] = np.abs(rng.normal(size=3)) * [1, 0.3, 0.1] * 0.2 + [0.05, -0.1, 0]
        elif not n.startswith("right_"):
            off[j] = [0, 0.1 + 0.1 * rng.random(), 0.02 * rng.normal()]
    for j, n in enumerate(SMPL_JOINT_NAMES):
        if n.startswith("right_"):
            off[j] = off[SMPL_JOINT_NAMES.index("left_" + n[6:])] * [-1, 1, 1]
    off[0] = [0.01, 0.95, 0.03]
    return off


SKELETONS = {"lafan": (LAFAN_NAMES, LAFAN_PARENTS, LAFAN_OFFSETS),
             "smpl": (SMPL_JOINT_NAMES, SMPL_PARENTS, smpl_offsets())}


def motion(J, T=12, seed=0):
    rng = np.random.default_rng(seed)
    R = Rot.from_rotvec(rng.normal(size=(T * J, 3)) * 0.8).as_matrix().reshape(T, J, 3, 3)
    return R.astype(np.float32), rng.normal(size=(T, 3)).astype(np.float32)


def test_mirror_pairs_name_styles():
    def pairs(names):
        p = A.mirror_pairs(names)
        return {(names[i], names[j]) for i, j in enumerate(p) if i < j}
    assert pairs(("Hips", "LeftArm", "RightArm", "Spine")) == {("LeftArm", "RightArm")}
    assert pairs(("pelvis", "left_hip", "right_hip")) == {("left_hip", "right_hip")}
    assert pairs(("root", "lowerback", "lhumerus", "rhumerus")) == {("lhumerus", "rhumerus")}
    assert pairs(("mixamorig:LeftHand", "mixamorig:RightHand", "LHipJoint", "RHipJoint",
                  "Bip01_L_Foot", "Bip01_R_Foot", "arm.l", "arm.r")) == {
        ("mixamorig:LeftHand", "mixamorig:RightHand"), ("LHipJoint", "RHipJoint"),
        ("Bip01_L_Foot", "Bip01_R_Foot"), ("arm.l", "arm.r")}
    p = A.mirror_pairs(SMPL_JOINT_NAMES)
    assert np.array_equal(p[p], np.arange(24)) and (p != np.arange(24)).sum() == 18


@pytest.mark.parametrize("kind", ["lafan", "smpl"])
def test_mirror_is_fk_consistent_and_an_involution(kind):
    names, parents, offsets = SKELETONS[kind]
    spec = A.MirrorSpec.from_skeleton(names, parents, offsets, up_axis="y")
    assert spec.asymmetry < 1e-9
    assert list(spec.rest_sign) == ([1, 1, -1] if kind == "lafan" else [-1, 1, 1])
    R, t = motion(len(names))
    Rm, tm = A.mirror(R, t, spec)
    # proper rotations
    np.testing.assert_allclose(np.linalg.det(Rm), 1.0, atol=1e-5)
    # FK(mirror(motion)) == mirror(FK(motion)): reflect x and swap left/right
    p = ref_fk(R.astype(np.float64), offsets, parents, t)
    pm = ref_fk(Rm.astype(np.float64), offsets, parents, tm)
    np.testing.assert_allclose(pm, (p * [-1, 1, 1])[:, spec.perm], atol=1e-5)
    # twice is the identity
    R2, t2 = A.mirror(Rm, tm, spec)
    np.testing.assert_allclose(R2, R, atol=1e-6)
    np.testing.assert_allclose(t2, t, atol=1e-6)


def test_mirror_refuses_asymmetric_or_unpaired_skeletons():
    off = LAFAN_OFFSETS.copy()
    off[8] = [0.3, 0.1, 0.05]  # left arm differs from the right one
    with pytest.raises(ValueError, match="not left/right symmetric"):
        A.MirrorSpec.from_skeleton(LAFAN_NAMES, LAFAN_PARENTS, off)
    with pytest.raises(ValueError, match="no left/right"):
        A.MirrorSpec.from_skeleton(("wrist", "index1", "middle1"), (-1, 0, 0), np.ones((3, 3)))


def test_yaw_rotates_about_the_vertical_through_the_first_root():
    names, parents, offsets = SKELETONS["lafan"]
    R, t = motion(len(names), seed=1)
    angle = 0.7
    Ry, ty = A.yaw_rotate(R, t, offsets[0], angle, up_axis="y")
    p = ref_fk(R.astype(np.float64), offsets, parents, t)
    py = ref_fk(Ry.astype(np.float64), offsets, parents, ty)
    Q = Rot.from_rotvec([0, angle, 0]).as_matrix()
    pivot = p[0, 0] * [1, 0, 1]
    np.testing.assert_allclose(py, (p - pivot) @ Q.T + pivot, atol=1e-5)
    np.testing.assert_allclose(py[0, 0], p[0, 0], atol=1e-5)  # the first root stays put
    np.testing.assert_array_equal(Ry[:, 1:], R[:, 1:])       # only the root rotation changes
    # Z-up store: heights (z) unchanged
    Rz, tz = A.yaw_rotate(R, t, offsets[0], angle, up_axis="z")
    pz = ref_fk(Rz.astype(np.float64), offsets, parents, tz)
    np.testing.assert_allclose(pz[..., 2], p[..., 2], atol=1e-5)


def test_time_warp_speeds():
    """warp_indices + slerp (the rule `batch_sampling.warp_and_reverse` follows) vs SciPy's Slerp."""
    J, N = 4, 40
    R = Rot.from_rotvec(np.cumsum(np.random.default_rng(0).normal(size=(N, J, 3)) * 0.1, 0)
                        .reshape(-1, 3)).as_matrix().reshape(N, J, 3, 3).astype(np.float32)
    t = np.random.default_rng(1).normal(size=(N, 3)).astype(np.float32)

    def warp(speed, T, start=0.0):
        i0, i1, w = A.warp_indices(T, speed, start, N)
        Rw = npr.slerp_rotmat(R[i0], R[i1], np.broadcast_to(w[:, None], (T, J)))
        return Rw, t[i0] + w[:, None] * (t[i1] - t[i0]), w

    R1, t1, w1 = warp(1.0, 16, start=3)   # speed 1 at an integer start copies frames exactly
    assert not w1.any()
    np.testing.assert_array_equal(R1, R[3:19])
    np.testing.assert_array_equal(t1, t[3:19])
    R2, t2, _ = warp(2.0, 16)              # speed 2: every other frame
    np.testing.assert_allclose(R2, R[0:32:2], atol=1e-6)
    np.testing.assert_allclose(t2, t[0:32:2], atol=1e-6)
    Rh, th, _ = warp(0.5, 16)              # speed 0.5: odd frames are midpoints
    for j in range(J):
        s = Slerp(np.arange(N), Rot.from_matrix(R[:, j].astype(np.float64)))
        np.testing.assert_allclose(Rh[:, j], s(0.5 * np.arange(16)).as_matrix(), atol=1e-5)
    np.testing.assert_allclose(th[1], 0.5 * (t[0] + t[1]), atol=1e-6)
    i0, i1, w = A.warp_indices(8, 3.0, 30.0, N)  # times past the end are clipped to frame N-1
    assert i0[-1] == i1[-1] == N - 1 and w[-1] == 0


def test_time_reverse():
    x = np.arange(10)
    np.testing.assert_array_equal(A.time_reverse(x), x[::-1])
    np.testing.assert_array_equal(A.time_reverse(A.time_reverse(x)), x)
    # with padding after 6 real frames: reverse them, padding repeats the new last frame
    y = np.array([0, 1, 2, 3, 4, 5, 5, 5, 5, 5])
    np.testing.assert_array_equal(A.time_reverse(y, 6), [5, 4, 3, 2, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(A.time_reverse(A.time_reverse(y, 6), 6), y)


def test_camera_placement():
    names, parents, offsets = SKELETONS["lafan"]
    R, t = motion(len(names), seed=2)
    t = t * 0.1
    Rc, tc = A.place_in_camera(R, t, offsets[0], depth=4.0, image_xy=(0.2, -0.1), up_axis="y",
                               focal=1500, image_size=(1000, 1000), min_depth=0.5)
    root0 = tc[0] + offsets[0]
    np.testing.assert_allclose(root0[2], 4.0, atol=1e-5)
    np.testing.assert_allclose(rep.translation_target(root0, 1500, (1000, 1000))[:2], [0.2, -0.1],
                               atol=1e-5)
    # rigid: world up (+y) becomes image up (-y in the camera), distances preserved
    p = ref_fk(R.astype(np.float64), offsets, parents, t)
    pc = ref_fk(Rc.astype(np.float64), offsets, parents, tc)
    C = A.camera_rotation("y")
    np.testing.assert_allclose(C @ [0, 1, 0], [0, -1, 0])
    np.testing.assert_allclose(pc - pc[:, :1], (p - p[:, :1]) @ C.T, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(Rc), 1.0, atol=1e-5)
    # too close: pushed back to min_depth
    Rn, tn = A.place_in_camera(R, t, offsets[0], depth=0.6, up_axis="y", min_depth=0.5)
    assert ((tn + offsets[0])[:, 2]).min() >= 0.5 - 1e-5
