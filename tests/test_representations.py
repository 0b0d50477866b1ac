"""Representations, against SciPy and hand-built references (rotation maths: test_np_rotations)."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot

from posebert_jax.maths import np_rotations as npr
from posebert_jax.data import representations as rep
from posebert_jax.maths.skeleton import MANO_KEYPOINT_NAMES, SMPL_JOINT_NAMES


def rand_rot(n, seed=0):
    return Rot.random(n, random_state=seed).as_matrix()


# ------------------------------------------------------------------------------- rotations
def test_rotations_input_round_trip():
    R = rand_rot(2 * 4 * 24, 1).astype(np.float32).reshape(2, 4, 24, 3, 3)
    x = rep.rotations_to_input(R)
    assert x.shape == (2, 4, 144) and x.dtype == np.float32
    np.testing.assert_allclose(rep.input_to_rotmats(x), R, atol=1e-6)
    with pytest.raises(ValueError):
        rep.rotations_to_input(np.zeros((4, 3)))


# ------------------------------------------------------------------------------- keypoints
BODY_PARENTS = (-1, 0, 1, 0, 3, 0, 5, 6, 6, 6, 8, 9)
# a small body in a canonical pose: 0 pelvis, 1/2 left hip/knee, 3/4 right, 5 spine, 6 neck,
# 7 head, 8 left shoulder, 9 right shoulder, 10 left elbow, 11 right elbow
BODY_REST = np.array([[0, 0, 0], [0.1, -0.05, 0], [0.1, -0.5, 0.05], [-0.1, -0.05, 0],
                      [-0.1, -0.5, 0.02], [0, 0.25, -0.02], [0, 0.5, 0], [0, 0.7, 0.05],
                      [0.18, 0.47, 0], [-0.18, 0.47, 0], [0.45, 0.4, 0.1], [-0.45, 0.42, 0.1]])
BODY_SPEC = rep.CanonicalSpec(origin=0, y_joint=6, x_pos=8, x_neg=9)


def test_canonical_frame_spine_up_shoulders_x():
    rng = np.random.default_rng(0)
    Q = rand_rot(20, 7)
    t = rng.normal(size=(20, 1, 3))
    pts = np.einsum("nab,kb->nka", Q, BODY_REST) + t
    L = np.linalg.norm(BODY_REST - BODY_REST[[max(p, 0) for p in BODY_PARENTS]], axis=-1)
    x = rep.keypoints_to_input(pts, BODY_PARENTS, L, BODY_SPEC)
    assert x.shape == (20, 3 * 12 + 6)
    c = x[:, :36].reshape(20, 12, 3)
    np.testing.assert_allclose(c[:, 0], 0, atol=1e-6)                 # root at origin
    np.testing.assert_allclose(c[:, 6, [0, 2]], 0, atol=1e-6)         # neck on +Y
    assert np.all(c[:, 6, 1] > 0)
    d = c[:, 8] - c[:, 9]                                              # shoulders along +X
    np.testing.assert_allclose(d[:, [1, 2]], 0, atol=1e-6)
    assert np.all(d[:, 0] > 0)
    # the 3K part does not depend on the global pose; it equals the rest pose's canonical form
    np.testing.assert_allclose(c, np.broadcast_to(c[0], c.shape), atol=1e-5)
    # the 6D part is the rigid rotation: canonical frame of the rest body is rotated by Q
    R_rest = rep.canonical_rotation(BODY_REST, BODY_SPEC)
    np.testing.assert_allclose(npr.sixd_to_rotmat(x[:, 36:]), Q @ R_rest, atol=1e-5)


def test_bone_length_normalisation_and_inverse():
    rng = np.random.default_rng(1)
    pts = BODY_REST * rng.uniform(0.8, 1.2, size=(10, 12, 1)) + rng.normal(size=(10, 1, 3))
    L = np.linalg.norm(BODY_REST - BODY_REST[[max(p, 0) for p in BODY_PARENTS]], axis=-1)
    n = rep.normalise_bone_lengths(pts, BODY_PARENTS, L)
    par = [max(p, 0) for p in BODY_PARENTS]
    np.testing.assert_allclose(np.linalg.norm(n - n[:, par], axis=-1), np.broadcast_to(L, (10, 12)),
                               atol=1e-6)
    # directions kept
    b0, b1 = pts - pts[:, par], n - n[:, par]
    cos = np.sum(b0 * b1, -1)[:, 1:] / (np.linalg.norm(b0, axis=-1) * np.linalg.norm(b1, axis=-1))[:, 1:]
    np.testing.assert_allclose(cos, 1.0, atol=1e-6)
    x = rep.keypoints_to_input(pts, BODY_PARENTS, L, BODY_SPEC)
    # inverse: normalised keypoints, root at the origin, in the original orientation
    np.testing.assert_allclose(rep.input_to_keypoints(x), n - n[:, :1], atol=1e-5)
    # with the subject's own bone lengths the original (root-centred) keypoints come back
    own = np.linalg.norm(pts - pts[:, par], axis=-1)
    for i in range(3):
        back = rep.input_to_keypoints(x[i], BODY_PARENTS, own[i])
        np.testing.assert_allclose(back, pts[i] - pts[i, :1], atol=1e-5)


def test_canonical_spec_by_names():
    assert rep.canonical_spec(SMPL_JOINT_NAMES) == rep.SMPL_CANONICAL
    assert SMPL_JOINT_NAMES[rep.SMPL_CANONICAL.y_joint] == "neck"
    assert SMPL_JOINT_NAMES[rep.SMPL_CANONICAL.x_pos] == "left_shoulder"
    mano = rep.canonical_spec(MANO_KEYPOINT_NAMES)
    assert mano == rep.MANO_CANONICAL and mano.kind == "hand"
    assert [MANO_KEYPOINT_NAMES[i] for i in (mano.y_joint, mano.x_pos, mano.x_neg)] == [
        "middle1", "index1", "pinky1"]
    lafan = ("Hips", "LeftUpLeg", "RightUpLeg", "Spine", "Spine1", "Spine2", "Neck", "Head",
             "LeftShoulder", "LeftArm", "RightShoulder", "RightArm")
    s = rep.canonical_spec(lafan)
    assert (lafan[s.origin], lafan[s.y_joint], lafan[s.x_pos], lafan[s.x_neg]) == (
        "Hips", "Neck", "LeftArm", "RightArm")
    s = rep.canonical_spec(("Hips", "Spine", "Spine1", "LeftShoulder", "RightShoulder"))
    assert (s.y_joint, s.x_pos, s.x_neg) == (2, 3, 4)
    with pytest.raises(ValueError, match="cannot find"):
        rep.canonical_spec(("a", "b", "c"))


# ------------------------------------------------------------------------------------ camera
def test_project_to_2d_by_hand():
    p = np.array([[0.0, 0.0, 5.0], [1.0, -0.5, 4.0]])
    uv = rep.project_to_2d(p, focal=1500, image_size=(1000, 800))
    # pixel (u, v) = f (x, y) / z + (W/2, H/2); normalised: minus the centre, over half the
    # larger side (500)
    u = 1500 * 1.0 / 4.0 + 500
    v = 1500 * -0.5 / 4.0 + 400
    u1, v1 = (u - 500) / 500, (v - 400) / 500
    np.testing.assert_allclose(uv, [0, 0, u1, v1], atol=1e-6)


def test_translation_target_round_trip():
    rng = np.random.default_rng(0)
    p = np.concatenate([rng.uniform(-2, 2, (100, 2)), rng.uniform(1, 20, (100, 1))], -1)
    t = rep.translation_target(p, focal=1500, image_size=(1920, 1080))
    np.testing.assert_allclose(t[:, 2], np.log(1 / p[:, 2]), rtol=1e-6)
    np.testing.assert_allclose(t[:, :2], rep.project_to_2d(p[:, None], 1500, (1920, 1080)),
                               rtol=1e-6)
    np.testing.assert_allclose(rep.translation_from_target(t, 1500, (1920, 1080)), p, rtol=1e-5)
