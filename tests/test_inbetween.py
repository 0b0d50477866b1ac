"""The in-betweening scores' quaternion sign conventions against hand-computed values."""
import numpy as np
import pytest

from posebert_jax.evaluation import inbetween
from posebert_jax.evaluation.metrics import npss
from posebert_jax.maths.skeleton import Skeleton

ONE_JOINT = Skeleton(names=("Hips",), parents=(-1,), offsets=np.zeros((1, 3)))
N_PAST, N_TRANS = 3, 6


def _rot_z(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _case(total_deg: float):
    """A joint the ground truth holds still (identity) while the prediction turns it about z
    by up to `total_deg` over the transition; one window, context + transition + target."""
    L = N_PAST + N_TRANS + 1
    theta = np.zeros(L)
    theta[N_PAST:N_PAST + N_TRANS] = np.radians(total_deg) * np.arange(1, N_TRANS + 1) / N_TRANS
    pred = np.stack([_rot_z(t) for t in theta])[None, :, None]          # (1, L, 1, 3, 3)
    gt_q = np.zeros((1, L, 1, 4))
    gt_q[..., 3] = 1.0       # (x, y, z, w)
    gt_P = np.zeros((1, L, 1, 3))
    trans = slice(N_PAST, N_PAST + N_TRANS)
    res = inbetween._transition_scores(pred, np.zeros((1, L, 3)), gt_q, gt_P, ONE_JOINT, trans,
                                       np.zeros((1, 3)), np.ones((1, 3)))
    return res, theta[trans], gt_q[:, trans].reshape(1, N_TRANS, 4)


def test_released_l2q_npss_differ_from_the_aligned_ones_past_180_degrees():
    res, th, gt = _case(270.0)
    # continuous track from the context: q = (0, 0, sin t/2, cos t/2), |q - 1| = 2 sin(t/4)
    q = np.stack([0 * th, 0 * th, np.sin(th / 2), np.cos(th / 2)], -1)[None]
    assert res["l2q"] == pytest.approx(np.mean(2 * np.sin(th / 4)), rel=1e-9)
    # flipped toward the identity where cos(t/2) < 0: |-q - 1| = 2 cos(t/4)
    assert res["l2q_aligned"] == pytest.approx(
        np.mean(2 * np.minimum(np.sin(th / 4), np.cos(th / 4))), rel=1e-9)
    assert res["l2q_aligned"] < res["l2q"] - 0.1
    flipped = np.where((np.cos(th / 2) < 0)[None, :, None], -q, q)
    assert res["npss"] == pytest.approx(npss(gt, q), rel=1e-9)
    assert res["npss_aligned"] == pytest.approx(npss(gt, flipped), rel=1e-9)
    assert res["npss"] != pytest.approx(res["npss_aligned"])


def test_both_conventions_agree_within_180_degrees():
    res, th, _ = _case(150.0)
    assert res["l2q"] == pytest.approx(np.mean(2 * np.sin(th / 4)), rel=1e-9)
    assert res["l2q"] == pytest.approx(res["l2q_aligned"], rel=1e-12)
    assert res["npss"] == pytest.approx(res["npss_aligned"], rel=1e-12)


def test_sign_of_the_prediction_track_follows_the_context_not_the_quaternion_convention():
    # a ground truth whose quaternions carry the sign opposite to rotmat_to_quat's canonical one
    # (as a continuous track may): the prediction equal to it still scores 0 in both conventions
    L = N_PAST + N_TRANS + 1
    pred = np.stack([_rot_z(0.0)] * L)[None, :, None]
    gt_q = np.zeros((1, L, 1, 4))
    gt_q[..., 3] = -1.0
    trans = slice(N_PAST, N_PAST + N_TRANS)
    res = inbetween._transition_scores(pred, np.zeros((1, L, 3)), gt_q, np.zeros((1, L, 1, 3)),
                                       ONE_JOINT, trans, np.zeros((1, 3)), np.ones((1, 3)))
    assert res["l2q"] == pytest.approx(0.0, abs=1e-12)
    assert res["l2q_aligned"] == pytest.approx(0.0, abs=1e-12)
