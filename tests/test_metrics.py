"""Metrics against hand-computed cases and independent references (Horn quaternions, SciPy)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posebert_jax.evaluation import metrics as M


def _rng(seed=0):
    return np.random.default_rng(seed)


# ----------------------------------------------------------------------------- MPJPE


def test_mpjpe_hand_case():
    gt = np.zeros((2, 2, 3))
    pred = gt.copy()
    pred[0, 0] = [3.0, 4.0, 0.0]  # frame 0: errors 5, 0 -> 2.5
    pred[1, 1] = [0.0, 0.0, 1.0]  # frame 1: errors 0, 1 -> 0.5
    assert M.mpjpe(pred, gt) == pytest.approx(1.5)
    np.testing.assert_allclose(M.mpjpe(pred, gt, reduce=False), [2.5, 0.5])
    assert M.mpjpe(pred, gt, valid=[1.0, 0.0]) == pytest.approx(2.5)
    assert M.mpjpe(pred, gt, valid=[1.0, 3.0]) == pytest.approx((2.5 + 3 * 0.5) / 4)
    assert np.isnan(M.mpjpe(pred, gt, valid=[0, 0]))
    assert M.mpvpe(pred, gt) == pytest.approx(1.5)


def test_mpjpe_batched_valid_and_errors():
    rng = _rng(1)
    pred, gt = rng.normal(size=(2, 2, 3, 5, 3))
    per = np.linalg.norm(pred - gt, axis=-1).mean(-1)  # (2, 3)
    valid = np.array([[1, 1, 0], [1, 0, 0]], float)
    assert M.mpjpe(pred, gt, valid) == pytest.approx((per * valid).sum() / 3)
    # A (T,) mask broadcasts over the batch dim.
    assert M.mpjpe(pred, gt, np.array([1, 0, 0])) == pytest.approx(per[:, 0].mean())
    with pytest.raises(ValueError, match="mpjpe"):
        M.mpjpe(pred, gt[..., :4, :])
    with pytest.raises(ValueError, match="valid"):
        M.mpjpe(pred, gt, np.ones(4))
    with pytest.raises(ValueError, match="shape"):
        M.mpjpe(pred[..., :2], gt[..., :2])


def test_root_relative():
    p = np.arange(2 * 3 * 3, dtype=float).reshape(2, 3, 3)
    r = M.root_relative(p, root=1)
    np.testing.assert_allclose(r[:, 1], 0.0)
    np.testing.assert_allclose(r[:, 0], p[:, 0] - p[:, 1])


# ----------------------------------------------------------------------------- PA-MPJPE


def _horn_align(x, y):
    """Reference similarity alignment of x onto y (J, 3) by Horn's quaternion method (1987)."""
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    s = xc.T @ yc  # S[a, b] = sum x_a y_b
    sxx, sxy, sxz = s[0]
    syx, syy, syz = s[1]
    szx, szy, szz = s[2]
    n = np.array([
        [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
        [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
        [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
        [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
    ])
    w, v = np.linalg.eigh(n)
    q = v[:, np.argmax(w)]  # (w, x, y, z)
    rot = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    xr = xc @ rot.T
    scale = (xr * yc).sum() / (xc**2).sum()
    return scale * xr + my


def test_pa_mpjpe_similarity_copy_is_zero():
    rng = _rng(2)
    gt = rng.normal(size=(4, 6, 3))
    rots = Rotation.random(4, random_state=3).as_matrix()
    scale = np.array([0.5, 1.0, 2.0, 3.7])
    shift = rng.normal(size=(4, 1, 3))
    pred = scale[:, None, None] * np.einsum("fij,fkj->fki", rots, gt) + shift
    assert M.mpjpe(pred, gt) > 0.1
    assert M.pa_mpjpe(pred, gt) < 1e-9
    np.testing.assert_allclose(M.procrustes_align(pred, gt), gt, atol=1e-9)


def test_pa_mpjpe_matches_horn_reference_loop():
    rng = _rng(4)
    pred = rng.normal(size=(3, 5, 8, 3))
    gt = pred + 0.3 * rng.normal(size=pred.shape)
    gt[0, 0] = -pred[0, 0]  # includes a point reflection: needs the det fix
    gt[1, 1, :, 0] *= -1  # a mirror image
    ref = np.array([
        np.linalg.norm(_horn_align(p, g) - g, axis=-1).mean()
        for p, g in zip(pred.reshape(-1, 8, 3), gt.reshape(-1, 8, 3))
    ]).reshape(3, 5)
    np.testing.assert_allclose(M.pa_mpjpe(pred, gt, reduce=False), ref, rtol=1e-7, atol=1e-10)
    assert M.pa_mpjpe(pred, gt) == pytest.approx(ref.mean())
    # Never better than the unconstrained optimum nor worse than no alignment (per frame).
    assert np.all(M.pa_mpjpe(pred, gt, reduce=False) <= M.mpjpe(pred, gt, reduce=False) + 1e-12)


def test_pa_mpjpe_no_reflection():
    rng = _rng(5)
    gt = rng.normal(size=(10, 3))
    mirrored = gt * np.array([-1.0, 1.0, 1.0])
    aligned = M.procrustes_align(mirrored, gt)
    # A proper rotation cannot undo a mirror; the alignment stays a rotation (det > 0).
    assert M.mpjpe(aligned, gt) > 0.1
    xc = mirrored - mirrored.mean(0)
    yc = aligned - aligned.mean(0)
    r, *_ = np.linalg.lstsq(xc, yc, rcond=None)
    assert np.linalg.det(r) > 0


def test_procrustes_degenerate_frame_is_finite():
    gt = _rng(6).normal(size=(2, 4, 3))
    pred = np.zeros_like(gt)
    out = M.procrustes_align(pred, gt)
    assert np.isfinite(out).all()
    np.testing.assert_allclose(out, np.broadcast_to(gt.mean(-2, keepdims=True), gt.shape))


# ----------------------------------------------------------------------------- accel


def test_accel_zero_for_constant_velocity():
    t = np.arange(7.0)[:, None, None]
    gt = _rng(7).normal(size=(1, 4, 3)) + 0.1 * t * np.array([1.0, -2.0, 0.5])
    pred = gt + 0.3 + 0.05 * t  # different offset and velocity, same (zero) acceleration
    assert M.accel_error(pred, gt) == pytest.approx(0.0, abs=1e-12)


def test_accel_hand_case_and_valid():
    gt = np.zeros((5, 2, 3))
    pred = gt.copy()
    d = 2.0
    pred[2, 0, 1] = d  # spike: second differences at centres 1, 2, 3 are d, -2d, d
    per = M.accel_error(pred, gt, reduce=False)
    np.testing.assert_allclose(per, [d / 2, d, d / 2])  # mean over 2 joints
    assert M.accel_error(pred, gt) == pytest.approx(2 * d / 3)
    # Frame 4 invalid -> the acceleration centred on 3 uses it and is dropped.
    assert M.accel_error(pred, gt, valid=[1, 1, 1, 1, 0]) == pytest.approx(0.75 * d)


def test_accel_axis_and_batch():
    rng = _rng(8)
    pred, gt = rng.normal(size=(2, 6, 3, 4, 3))  # (T=6, B=3, J, 3) with axis=0
    a = lambda x: x[2:] - 2 * x[1:-1] + x[:-2]  # noqa: E731
    ref = np.linalg.norm(a(pred) - a(gt), axis=-1).mean()
    assert M.accel_error(pred, gt, axis=0) == pytest.approx(ref)
    moved = M.accel_error(np.moveaxis(pred, 0, 1), np.moveaxis(gt, 0, 1))  # (B, T, J, 3)
    assert moved == pytest.approx(ref)
    with pytest.raises(ValueError, match="3 frames"):
        M.accel_error(pred[:2], gt[:2], axis=0)
    with pytest.raises(ValueError, match="axis"):
        M.accel_error(pred, gt, axis=-2)


# ----------------------------------------------------------------------------- PCK


def test_pck_thresholds():
    gt = np.zeros((1, 4, 3))
    pred = gt.copy()
    pred[0, :, 0] = [0.05, 0.1, 0.2, 0.15]
    assert M.pck3d(pred, gt, 0.15) == pytest.approx(0.75)  # <= threshold counts
    assert M.pck3d(pred, gt, 0.12) == pytest.approx(0.5)
    assert M.pck3d(pred, gt, 0.01) == pytest.approx(0.0)
    assert M.pck3d(pred, gt, 1.0) == pytest.approx(1.0)


def test_pa_pck_recovers_similarity_copy():
    rng = _rng(9)
    gt = rng.normal(size=(3, 5, 3))
    rot = Rotation.random(random_state=1).as_matrix()
    pred = 2.0 * gt @ rot.T + 5.0
    assert M.pck3d(pred, gt, 0.15) < 0.5
    assert M.pa_pck3d(pred, gt, 0.15) == pytest.approx(1.0)


# ----------------------------------------------------------------------------- rotations


def test_rotation_error_known_angles():
    angles = np.array([0.0, 1e-4, 30.0, 90.0, 179.9, 180.0])
    th = np.radians(angles)
    pred = np.zeros((6, 1, 3, 3))  # Rz(theta) built by hand
    pred[:, 0, 0, 0] = pred[:, 0, 1, 1] = np.cos(th)
    pred[:, 0, 0, 1], pred[:, 0, 1, 0] = -np.sin(th), np.sin(th)
    pred[:, 0, 2, 2] = 1.0
    gt = np.broadcast_to(np.eye(3), pred.shape)
    np.testing.assert_allclose(M.rotation_error(pred, gt, reduce=False), angles, atol=1e-9)
    rand = Rotation.random(8, random_state=2)
    other = Rotation.random(8, random_state=3)
    ref = np.degrees((rand.inv() * other).magnitude())
    got = M.rotation_error(rand.as_matrix()[None], other.as_matrix()[None], reduce=False)
    assert got[0] == pytest.approx(ref.mean())
    assert M.rotation_error(rand.as_matrix()[None], other.as_matrix()[None],
                            degrees=False) == pytest.approx(np.radians(ref.mean()))


# ----------------------------------------------------------------------------- summary


def test_pose_metrics_mm_and_keys():
    rng = _rng(10)
    gt = rng.normal(size=(2, 8, 5, 3)) * 0.3  # metres
    pred = gt + rng.normal(size=gt.shape) * 0.02
    valid = np.ones((2, 8))
    valid[1, 5:] = 0
    out = M.pose_metrics(pred, gt, valid)
    assert set(out) == {"mpjpe", "pa_mpjpe", "pck3d", "pa_pck3d", "accel", "frames"}
    assert out["mpjpe"] == pytest.approx(1000 * M.mpjpe(pred, gt, valid))
    assert out["pa_mpjpe"] == pytest.approx(1000 * M.pa_mpjpe(pred, gt, valid))
    assert out["accel"] == pytest.approx(1000 * M.accel_error(pred, gt, valid))
    assert out["pck3d"] == pytest.approx(100 * M.pck3d(pred, gt, 0.15, valid))
    assert out["frames"] == 13.0
    assert out["pa_mpjpe"] <= out["mpjpe"]
    r = Rotation.random(2 * 8 * 5, random_state=0).as_matrix().reshape(2, 8, 5, 3, 3)
    out = M.pose_metrics(pred[:, :2], gt[:, :2], root=0, pred_rotmats=r[:, :2],
                         gt_rotmats=r[:, :2])
    assert "accel" not in out  # only 2 frames
    assert out["rot_error_deg"] == pytest.approx(0.0, abs=1e-6)
    assert out["mpjpe"] == pytest.approx(
        1000 * M.mpjpe(M.root_relative(pred[:, :2]), M.root_relative(gt[:, :2])))


def test_pose_metrics_bad_valid():
    x = np.zeros((4, 3, 3))
    with pytest.raises(ValueError, match="pose_metrics: valid"):
        M.pose_metrics(x, x, np.ones(5))


# --------------------------------------------------------------------------- in-betweening metrics


def test_l2q_hand_case_and_sign_invariance():
    from posebert_jax.evaluation.metrics import l2q
    gt = np.zeros((2, 2, 4))
    gt[..., 3] = 1.0                                    # identity quaternions (x, y, z, w)
    pred = gt.copy()
    pred[0, 0] = [np.sin(0.1), 0, 0, np.cos(0.1)]       # one joint of frame 0 off
    d = np.linalg.norm(pred[0, 0] - gt[0, 0])
    assert l2q(pred, gt) == pytest.approx(d / 2)         # frame 0: d, frame 1: 0
    flipped = pred.copy()
    flipped[1] *= -1                                    # q and -q: the same rotation
    assert l2q(flipped, gt) == pytest.approx(d / 2)
    assert l2q(gt, gt) == 0.0


def test_l2p_hand_case():
    from posebert_jax.evaluation.metrics import l2p
    gt = np.zeros((3, 2, 3))
    pred = gt.copy()
    pred[1, 0, 0] = 2.0
    std = np.ones((2, 3))
    std[0, 0] = 4.0                                     # that coordinate counts 2/4 = 0.5
    mean = np.full((2, 3), 7.0)                         # cancels
    assert l2p(pred, gt, mean, std) == pytest.approx(0.5 / 3)
    assert l2p(pred, gt, mean.reshape(-1), std.reshape(-1)) == pytest.approx(0.5 / 3)
    with pytest.raises(ValueError, match="std"):
        l2p(pred, gt, mean, np.zeros((2, 3)))


def test_npss_identical_is_zero_and_matches_a_loop_reference():
    from posebert_jax.evaluation.metrics import npss
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(3, 16, 5))
    assert npss(gt, gt) == pytest.approx(0.0, abs=1e-12)
    pred = gt + 0.3 * rng.normal(size=gt.shape)
    # independent per-(sequence, feature) loop: power spectra -> cdfs -> L1, weighted by power
    num = den = 0.0
    for b in range(3):
        for d in range(5):
            pg = np.real(np.fft.fft(gt[b, :, d])) ** 2
            pp = np.real(np.fft.fft(pred[b, :, d])) ** 2
            emd = np.abs(np.cumsum(pp / pp.sum()) - np.cumsum(pg / pg.sum())).sum()
            num += pg.sum() * emd
            den += pg.sum()
    assert npss(gt, pred) == pytest.approx(num / den, rel=1e-10)
    assert npss(gt, 5.0 * gt) == pytest.approx(0.0, abs=1e-12)  # scale-free: spectra normalised
