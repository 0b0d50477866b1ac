"""Baselines against hand cases and independent references (SciPy rotations, QR, per-row loops)."""

import numpy as np
import pytest
import scipy.signal
from scipy.spatial.transform import Rotation

from posebert_jax.evaluation import baselines as B
from motion_fixtures import qr_orthonormalise


def _rotmats(rotvecs):
    """(..., 3) rotation vectors -> (..., 3, 3) via SciPy (independent of our code)."""
    rv = np.asarray(rotvecs, dtype=np.float64)
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(rv.shape[:-1] + (3, 3))


def _angle_deg(r1, r2):
    """Geodesic angle (degrees) between (..., 3, 3) rotations, via SciPy."""
    rel = np.einsum("...ji,...jk->...ik", r1, r2).reshape(-1, 3, 3)
    return np.degrees(Rotation.from_matrix(rel).magnitude()).reshape(np.shape(r1)[:-2])


def _smooth_sequence(n=40, joints=3, seed=0):
    """Rotations R_j(t) = exp(t * w_j) @ R_j(0) turning slowly about a fixed axis per joint."""
    rng = np.random.default_rng(seed)
    r0 = Rotation.random(joints, random_state=seed).as_matrix()
    axes = rng.normal(size=(joints, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    t = np.arange(n)[:, None, None]
    turn = _rotmats(0.02 * t * axes)  # 0.02 rad/frame
    return turn @ r0  # (n, J, 3, 3)




def _assert_rotations(r, atol=1e-6):
    eye = np.einsum("...ji,...jk->...ik", r, r)
    np.testing.assert_allclose(eye, np.broadcast_to(np.eye(3), eye.shape), atol=atol)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=atol)


# ----------------------------------------------------------------------------- filling


def test_fill_nearest_hand_cases():
    x = np.arange(8.0)[:, None] * np.array([1.0, 10.0])  # (8, 2): row t = (t, 10 t)
    mask = np.array([0, 1, 0, 0, 0, 1, 0, 0])
    # leading -> 1; 2 -> 1; 3 is a tie (1 vs 5) -> earlier 1; 4 -> 5; trailing -> 5.
    want = np.array([1, 1, 1, 1, 5, 5, 5, 5])
    out = B.fill_nearest(x, mask)
    np.testing.assert_array_equal(out[:, 0], want)
    np.testing.assert_array_equal(out[:, 1], 10 * want)
    np.testing.assert_array_equal(B.nearest_visible_index(mask), want)
    np.testing.assert_array_equal(B.fill_nearest(x, mask.astype(np.float32)), out)  # float mask
    np.testing.assert_array_equal(B.fill_nearest(x, np.ones(8, bool)), x)
    np.testing.assert_array_equal(B.nearest_visible_index([1, 0, 1]), [0, 0, 2])  # tie
    assert x[0, 0] == 0.0  # input untouched


def test_fill_nearest_batched_axis_and_errors():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(3, 6, 2, 2))
    mask = rng.random((3, 6)) > 0.5
    mask[:, 0] = True
    out = B.fill_nearest(x, mask, axis=1)
    for b in range(3):
        np.testing.assert_array_equal(out[b], B.fill_nearest(x[b], mask[b]))
    shared = B.fill_nearest(x, mask[0], axis=1)  # (N,) mask shared by the batch
    np.testing.assert_array_equal(shared[2], B.fill_nearest(x[2], mask[0]))
    with pytest.raises(ValueError, match="no visible frame"):
        B.fill_nearest(x[0], np.zeros(6))
    with pytest.raises(ValueError, match="mask shape"):
        B.fill_nearest(x[0], np.ones(5))


# ----------------------------------------------------------------------------- Savitzky-Golay


def test_savgol_smooth_sequence_nearly_unchanged():
    clean = _smooth_sequence()
    out = B.savgol_baseline(clean)
    assert out.shape == clean.shape
    _assert_rotations(out, atol=1e-10)
    assert _angle_deg(out, clean).max() < 0.01


def test_savgol_reduces_noise_and_matches_reference():
    clean = _smooth_sequence(n=60, joints=4, seed=4)
    noise = np.random.default_rng(5).normal(size=clean.shape[:2] + (3,)) * 0.05  # 0.05 rad
    noisy = clean @ _rotmats(noise)
    out = B.savgol_baseline(noisy, window=9, order=2)
    _assert_rotations(out, atol=1e-10)
    err_in, err_out = _angle_deg(noisy, clean).mean(), _angle_deg(out, clean).mean()
    assert err_out < 0.6 * err_in
    # Reference: SciPy filter on the 6D columns of each joint, then QR orthonormalisation.
    six = noisy[..., :, :2].reshape(60, 4, 6)
    ref = qr_orthonormalise(scipy.signal.savgol_filter(six, 9, 2, axis=0))
    np.testing.assert_allclose(out, ref, atol=1e-10)


def test_savgol_fills_masked_frames_from_nearest():
    clean = _smooth_sequence(n=20, joints=2, seed=6)
    corrupt = clean.copy()
    mask = np.ones(20, bool)
    mask[[0, 7, 8, 9, 19]] = False
    corrupt[~mask] = _rotmats(np.full(3, 2.0))  # garbage in masked frames must be ignored
    filled = clean.copy()
    for t, src in {0: 1, 7: 6, 8: 6, 9: 10, 19: 18}.items():  # 8: tie 6 vs 10 -> earlier
        filled[t] = clean[src]
    out = B.savgol_baseline(corrupt, mask)
    ref = qr_orthonormalise(
        scipy.signal.savgol_filter(filled[..., :, :2].reshape(20, 2, 6), 9, 2, axis=0))
    np.testing.assert_allclose(out, ref, atol=1e-10)
    assert _angle_deg(out, clean).max() < 2.0  # fills are within a few frames of motion


def test_savgol_batched_axis_sixd_and_dtype():
    rng = np.random.default_rng(7)
    seqs = np.stack([_smooth_sequence(n=12, joints=2, seed=s) for s in range(3)])  # (3,12,2,3,3)
    seqs = seqs @ _rotmats(0.05 * rng.normal(size=seqs.shape[:3] + (3,)))
    mask = rng.random((3, 12)) > 0.3
    mask[:, 5] = True
    out = B.savgol_baseline(seqs, mask)
    for b in range(3):
        np.testing.assert_allclose(out[b], B.savgol_baseline(seqs[b], mask[b]), atol=1e-12)
    six = seqs[..., :, :2].reshape(3, 12, 2, 6)
    np.testing.assert_allclose(B.savgol_baseline(six, mask), out, atol=1e-12)
    moved = B.savgol_baseline(np.moveaxis(seqs, 1, 0), axis=0)  # time first: (12, 3, 2, 3, 3)
    np.testing.assert_allclose(moved, np.moveaxis(B.savgol_baseline(seqs), 1, 0), atol=1e-12)
    out32 = B.savgol_baseline(seqs.astype(np.float32), mask)
    assert out32.dtype == np.float32
    np.testing.assert_allclose(out32, out, atol=1e-5)


@pytest.mark.parametrize("n,used", [(5, 5), (4, 3), (3, 3), (2, 0), (1, 0)])
def test_savgol_short_sequences(n, used):
    seq = Rotation.random(n * 2, random_state=n).as_matrix().reshape(n, 2, 3, 3)
    out = B.savgol_baseline(seq, window=9, order=2)
    assert out.shape == seq.shape
    _assert_rotations(out, atol=1e-10)
    if used:
        six = seq[..., :, :2].reshape(n, 2, 6)
        ref = qr_orthonormalise(scipy.signal.savgol_filter(six, used, 2, axis=0))
        np.testing.assert_allclose(out, ref, atol=1e-10)
    else:  # too short for an order-2 fit: returned as is
        np.testing.assert_allclose(out, seq, atol=1e-12)


def test_savgol_bad_arguments():
    seq = _smooth_sequence(n=10, joints=1)
    with pytest.raises(ValueError, match="odd"):
        B.savgol_baseline(seq, window=8)
    with pytest.raises(ValueError, match="expected rotations"):
        B.savgol_baseline(np.zeros((10, 3, 4)))
    with pytest.raises(ValueError, match="time axis"):
        B.savgol_baseline(seq, axis=-3)


# ----------------------------------------------------------------------------- median filter


def test_median_filter_removes_single_frame_spike():
    base = Rotation.random(3, random_state=8).as_matrix()
    seq = np.broadcast_to(base, (15, 3, 3, 3)).copy()
    seq[7, 1] = seq[7, 1] @ _rotmats([0.0, 0.0, np.pi / 2])  # one-frame 90-degree spike
    out = B.median_filter_baseline(seq, window=5)
    _assert_rotations(out, atol=1e-10)
    np.testing.assert_allclose(out, np.broadcast_to(base, seq.shape), atol=1e-12)
    # Short sequence and masks work too.
    mask = np.ones(15, bool)
    mask[7] = False
    np.testing.assert_allclose(B.median_filter_baseline(seq[:3], window=9),
                               np.broadcast_to(base, (3, 3, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(B.median_filter_baseline(seq, mask, window=1),
                               np.broadcast_to(base, seq.shape), atol=1e-12)


# ----------------------------------------------------------------------------- propagation


def test_hold_last_and_linear_extrapolate_hand_cases():
    x = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0])[:, None] * np.array([1.0, -2.0])
    mask = np.array([0, 1, 0, 1, 0, 0, 0])
    held = B.hold_last(x, mask)
    np.testing.assert_array_equal(held[:, 0], [1, 1, 1, 3, 3, 3, 3])  # leading -> first visible
    lin = B.linear_extrapolate(x, mask)
    # After frame 3 the velocity (x3 - x1) / 2 = 1/frame: exact for this linear signal.
    np.testing.assert_allclose(lin[3:], x[3:])
    np.testing.assert_allclose(lin[:3, 0], [1, 1, 1])  # before 3: single visible -> zero velocity
    one = B.linear_extrapolate(x, np.array([0, 0, 1, 0, 0, 0, 0]))
    np.testing.assert_allclose(one[:, 0], 2.0)
    both = B.linear_extrapolate(np.stack([x, 2 * x]), np.stack([mask, np.ones(7)]), axis=1)
    np.testing.assert_allclose(both[1], 2 * x)
    np.testing.assert_allclose(both[0], lin)


def test_velocity_baselines_extrapolate_constant_angular_velocity():
    clean = _smooth_sequence(n=10, joints=3, seed=9)
    # Body-frame constant velocity: R_t = R_0 exp(t w) (our convention) - build that too.
    w = np.array([[0.05, -0.02, 0.03], [0.0, 0.1, 0.0], [-0.04, 0.0, 0.02]])
    body = np.einsum("jab,tjbc->tjac", clean[0], _rotmats(np.arange(10)[:, None, None] * w))
    mask = np.zeros(10, bool)
    mask[:4] = True
    for seq in (clean, body):
        hold = B.no_velocity_baseline(seq, mask)
        np.testing.assert_allclose(hold[:4], seq[:4], atol=1e-12)
        np.testing.assert_allclose(hold[4:], np.broadcast_to(seq[3], (6, 3, 3, 3)), atol=1e-12)
    vel = B.velocity_baseline(body, mask)
    np.testing.assert_allclose(vel, body, atol=1e-9)
    # Non-adjacent anchors: visible {0, 3} -> rate per frame = log(R0^T R3) / 3.
    sparse = np.zeros(10, bool)
    sparse[[0, 3]] = True
    np.testing.assert_allclose(B.velocity_baseline(body, sparse)[3:], body[3:], atol=1e-9)
    # 6D-space extrapolation: close for slow motion, exact on visible frames, orthonormal.
    v6 = B.velocity_baseline(body, mask, space="sixd")
    _assert_rotations(v6, atol=1e-10)
    np.testing.assert_allclose(v6[:4], body[:4], atol=1e-12)
    err_hold = _angle_deg(B.no_velocity_baseline(body, mask), body)[4:]
    assert (_angle_deg(v6, body)[4:] < 0.2 * err_hold).all()  # 6D chords lag the arc a little
    with pytest.raises(ValueError, match="space"):
        B.velocity_baseline(body, mask, space="euler")


def test_damped_velocity_slows_by_the_damping_powers():
    """damping lam: under body-frame constant angular velocity w, frame 3 + s is
    R_3 exp((lam + ... + lam^s) w) (summed one power at a time here); lam = 1 is constant velocity."""
    clean = _smooth_sequence(n=10, joints=3, seed=9)
    w = np.array([[0.05, -0.02, 0.03], [0.0, 0.1, 0.0], [-0.04, 0.0, 0.02]])
    body = np.einsum("jab,tjbc->tjac", clean[0], _rotmats(np.arange(10)[:, None, None] * w))
    mask = np.zeros(10, bool)
    mask[:4] = True
    lam = 0.7
    got = B.velocity_baseline(body, mask, damping=lam)
    for s in range(1, 7):
        reach = sum(lam ** i for i in range(1, s + 1))
        want = np.einsum("jab,jbc->jac", body[3], _rotmats(reach * w))
        np.testing.assert_allclose(got[3 + s], want, atol=1e-9)
    np.testing.assert_allclose(got[:4], body[:4], atol=1e-12)
    np.testing.assert_allclose(B.velocity_baseline(body, mask, damping=1.0), body, atol=1e-9)
    for bad in (dict(damping=0.0), dict(damping=1.5), dict(damping=0.8, space="sixd")):
        with pytest.raises(ValueError, match="damping"):
            B.velocity_baseline(body, mask, **bad)


def test_velocity_baseline_batched_matches_rows():
    seqs = np.stack([_smooth_sequence(n=8, joints=2, seed=s) for s in (10, 11)])
    mask = np.array([[1, 1, 1, 0, 0, 1, 0, 0], [0, 1, 1, 1, 1, 0, 0, 0]], bool)
    out = B.velocity_baseline(seqs.astype(np.float32), mask)
    assert out.dtype == np.float32
    for b in range(2):
        np.testing.assert_allclose(out[b], B.velocity_baseline(seqs[b], mask[b]), atol=1e-5)
    np.testing.assert_allclose(out[mask], seqs[mask], atol=1e-6)  # visible frames kept


# --------------------------------------------------------------------------- slerp / linear fill


def test_fill_slerp_matches_scipy_slerp():
    from scipy.spatial.transform import Slerp
    n, J = 25, 3
    r = Rotation.random(n * J, random_state=4).as_matrix().reshape(n, J, 3, 3)
    mask = np.ones(n)
    mask[[0, 1, 5, 6, 7, 12, 20, 23, 24]] = 0
    out = B.fill_slerp(r, mask)
    vis = np.flatnonzero(mask)
    t = np.clip(np.arange(n), vis[0], vis[-1])  # ends are held, not extrapolated
    for j in range(J):
        ref = Slerp(vis, Rotation.from_matrix(r[vis, j]))(t).as_matrix()
        np.testing.assert_allclose(out[:, j], ref, atol=1e-9)
    np.testing.assert_array_equal(out[mask > 0], r[mask > 0])
    # 6D input and a batch with the time axis given
    six = r[..., :, :2].reshape(n, J, 6)
    np.testing.assert_allclose(B.fill_slerp(six, mask), out, atol=1e-9)
    both = B.fill_slerp(np.stack([r, r]), np.stack([mask, np.ones(n)]))
    np.testing.assert_allclose(both[0], out, atol=1e-12)
    np.testing.assert_allclose(both[1], r, atol=1e-12)


def test_fill_slerp_no_mask_is_identity_and_all_missing_errors():
    r = _smooth_sequence(10)
    np.testing.assert_array_equal(B.fill_slerp(r, np.ones(10)), r)
    with pytest.raises(ValueError, match="no visible frame"):
        B.fill_slerp(r, np.zeros(10))


def test_fill_linear_matches_np_interp():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(30, 4))
    mask = rng.random(30) > 0.6
    mask[3] = True
    out = B.fill_linear(x, mask)
    vis = np.flatnonzero(mask)
    ref = np.stack([np.interp(np.arange(30), vis, x[vis, k]) for k in range(4)], -1)
    np.testing.assert_allclose(out, ref, atol=1e-12)
    # time along axis 1 of a batch
    xb = np.stack([x, 2 * x])
    np.testing.assert_allclose(B.fill_linear(xb, mask, axis=1)[1], 2 * ref, atol=1e-12)
