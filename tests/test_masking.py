"""Masks and perturbations: bounds, contiguity, statistics, and inputs never modified."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot

from posebert_jax.data import masking as M
from posebert_jax.config.sections import MaskConfig


def runs_of_zeros(mask):
    """Lengths of the maximal runs of 0 in a 1-D mask (reference, plain Python)."""
    out, n = [], 0
    for v in list(mask) + [1]:
        if v == 0:
            n += 1
        elif n:
            out.append(n)
            n = 0
    return out


@pytest.mark.parametrize("T,lower,upper", [(16, 0.0, 0.25), (16, 0.1, 0.5), (76, 0.2, 0.4),
                                           (5, 0.0, 1.0), (16, 0.125, 0.125)])
@pytest.mark.parametrize("blocks", [True, False])
def test_mask_fraction_within_bounds(T, lower, upper, blocks):
    rng = np.random.default_rng(0)
    counts = set()
    for _ in range(300):
        m = M.sample_mask(rng, T, lower, upper, blocks=blocks, block_len=(2, 6))
        assert m.shape == (T,) and m.dtype == np.float32
        assert set(np.unique(m)) <= {0.0, 1.0}
        frac = 1 - m.mean()
        assert lower - 1e-9 <= frac <= upper + 1e-9
        counts.add(int(T - m.sum()))
    # every admissible count is drawn (uniform over the integers in [ceil(lT), floor(uT)])
    assert counts == set(range(int(np.ceil(lower * T - 1e-9)), int(np.floor(upper * T + 1e-9)) + 1))


def test_block_masks_are_contiguous_runs():
    rng = np.random.default_rng(1)
    bmin, bmax = 3, 5
    for _ in range(300):
        m = M.sample_mask(rng, 40, 0.2, 0.5, blocks=True, block_len=(bmin, bmax))
        runs = runs_of_zeros(m)
        # all runs have a drawn length, except at most one cut short to hit the exact count
        short = [r for r in runs if r < bmin]
        assert len(short) <= 1
        assert all(r <= bmax for r in runs)
    # T = 16, up to 4 frames, blocks of >= 2: at most 2 separate blocks
    for _ in range(200):
        assert len(runs_of_zeros(M.sample_mask(rng, 16, 0.0, 0.25, blocks=True,
                                               block_len=(2, 8)))) <= 2


def test_mask_deterministic_for_a_seed_and_random_across_seeds():
    a = [M.sample_mask(np.random.default_rng(5), 16, 0, 0.5) for _ in range(3)]
    assert all(np.array_equal(a[0], x) for x in a)
    # ... and not a constant: 40 seeds give many different masks, each frame masked sometimes
    masks = np.stack([M.sample_mask(np.random.default_rng(s), 16, 0.25, 0.5) for s in range(40)])
    assert len({m.tobytes() for m in masks}) > 30
    assert (masks == 0).any(0).all() and (masks == 1).any(0).all()


def test_rotation_noise_statistics_and_input_untouched():
    rng = np.random.default_rng(0)
    R = Rot.random(4000, random_state=0).as_matrix().astype(np.float32).reshape(100, 40, 3, 3)
    R0 = R.copy()
    std = 0.05
    N = M.rotation_noise(rng, R, std)
    np.testing.assert_array_equal(R, R0)
    # R^T N = exp(eps): its angle |eps| has the Maxwell mean 2 std sqrt(2 / pi)
    rel = Rot.from_matrix((np.swapaxes(R, -1, -2) @ N).reshape(-1, 3, 3).astype(np.float64))
    ang = np.linalg.norm(rel.as_rotvec(), axis=-1)
    assert abs(ang.mean() - 2 * std * np.sqrt(2 / np.pi)) < 0.002
    # rotvec components in the joint frame are N(0, std^2)
    assert abs(rel.as_rotvec().std() - std) < 0.002
    np.testing.assert_array_equal(M.rotation_noise(rng, R, 0.0), R)


def test_perturb_random_joints_fraction():
    rng = np.random.default_rng(2)
    R = np.broadcast_to(np.eye(3, dtype=np.float32), (200, 24, 3, 3)).copy()
    P = M.perturb_random_joints(rng, R, 0.1, 0.5)
    changed = np.abs(P - R).max(axis=(-1, -2)) > 1e-6
    assert abs(changed.mean() - 0.1) < 0.01
    np.testing.assert_array_equal(R, np.broadcast_to(np.eye(3), R.shape))


def test_replace_with_other_sequence():
    rng = np.random.default_rng(3)
    B, T = 6, 16
    poses = np.arange(B * T * 2, dtype=np.float32).reshape(B, T, 2)  # every frame unique
    orig = poses.copy()
    out, rep = M.replace_with_other_sequence(rng, poses, 0.3)
    np.testing.assert_array_equal(poses, orig)
    assert abs(rep.mean() - 0.3) < 0.1
    np.testing.assert_array_equal(out[~rep], poses[~rep])
    for b, t in zip(*np.nonzero(rep)):
        src = np.argwhere((poses == out[b, t]).all(-1))
        assert len(src) == 1 and src[0, 0] != b  # a pose of another sequence
    # B = 1: another frame of the same sequence
    out1, rep1 = M.replace_with_other_sequence(rng, poses[:1], 0.5)
    for b, t in zip(*np.nonzero(rep1)):
        src = np.argwhere((poses[:1] == out1[b, t]).all(-1))
        assert src[0, 1] != t
    same, none = M.replace_with_other_sequence(rng, poses, 0.0)
    np.testing.assert_array_equal(same, poses)
    assert not none.any()


def test_keypoint_noise():
    rng = np.random.default_rng(4)
    p = np.zeros((1000, 21, 3), np.float32)
    q = M.keypoint_noise(rng, p, 0.01)
    assert abs(q.std() - 0.01) < 5e-4
    assert not p.any()


def test_window_perturbation_padding_and_config():
    rng = np.random.default_rng(5)
    cfg = MaskConfig(mask_lower=0.5, mask_upper=0.5, joint_perturb=True, noise_prob=1.0)
    eps, mask = M.sample_window_perturbation(rng, 16, 5, 10, cfg)
    assert eps.shape == (16, 5, 3) and eps.dtype == mask.dtype == np.float32
    assert mask[10:].sum() == 0 and mask[:10].sum() == 5  # half of the 10 real frames, no padding
    assert np.abs(eps).max() > 0  # noise + joint perturbation are drawn
    eps, mask = M.sample_window_perturbation(rng, 16, 5, 16, MaskConfig(mask=False, noise=False))
    assert not eps.any() and mask.sum() == 16
    with pytest.raises(ValueError):
        MaskConfig(mask_lower=0.5, mask_upper=0.2)


def test_noise_std_range_is_log_uniform_per_window_and_default_unchanged():
    """noise_std_min > 0: each window's noise std is log-uniform in [min, max] (checked through
    the per-window sample std: its log spreads like a uniform's, quantiles within tolerance);
    noise_std_min = 0 keeps the fixed std and the same random stream as before the option."""
    lo, hi, T, J = 0.01, 0.1, 64, 22
    cfg = MaskConfig(mask=False, noise_std=hi, noise_std_min=lo)
    rng = np.random.default_rng(0)
    stds = np.array([M.sample_window_perturbation(rng, T, J, T, cfg)[0].std() for _ in range(400)])
    assert lo * 0.9 < stds.min() and stds.max() < hi * 1.1
    u = (np.log(stds) - np.log(lo)) / (np.log(hi) - np.log(lo))   # ~U[0, 1] (std of 4224 draws)
    np.testing.assert_allclose(np.quantile(u, [0.1, 0.25, 0.5, 0.75, 0.9]),
                               [0.1, 0.25, 0.5, 0.75, 0.9], atol=0.06)
    # default: fixed std, and the stream equals drawing the noise directly (no extra draw)
    fixed = MaskConfig(mask=False, noise_std=0.05)
    eps, _ = M.sample_window_perturbation(np.random.default_rng(3), T, J, T, fixed)
    ref = M.sample_rotation_noise(np.random.default_rng(3), (T, J), 0.05)
    np.testing.assert_array_equal(eps, ref)
    with pytest.raises(ValueError, match="noise_std_min"):
        MaskConfig(noise_std=0.05, noise_std_min=0.1)


def test_tail_masking_hides_the_window_end_at_its_rate_and_default_unchanged():
    """tail_prob: that fraction of windows ends in a masked run of block_min..block_max frames
    (cut to leave one visible frame); its length is uniform; the padding stays 0; tail_prob = 0
    draws nothing more (the default stream is unchanged)."""
    T, J, valid = 48, 3, 40
    cfg = MaskConfig(noise=False, mask_upper=0.0, tail_prob=0.3, block_min=2, block_max=32)
    rng = np.random.default_rng(0)
    tails = []
    for _ in range(2000):
        _, m = M.sample_window_perturbation(rng, T, J, valid, cfg)
        assert not m[valid:].any() and m[0] == 1.0
        k = valid - int(np.flatnonzero(m[:valid])[-1]) - 1   # masked frames at the end
        assert m[:valid - k].all()                            # mask_upper 0: nothing else hidden
        tails.append(k)
    tails = np.array(tails)
    assert abs(np.mean(tails > 0) - 0.3) < 0.04
    hit = tails[tails > 0]
    assert hit.min() >= 2 and hit.max() <= 32
    np.testing.assert_allclose(np.mean(hit), 17.0, atol=1.5)   # U{2..32}: mean 17
    # a 3-frame window with a tail of up to 32: one frame stays visible
    short = [M.sample_window_perturbation(rng, 8, J, 3, cfg)[1] for _ in range(200)]
    assert all(m[0] == 1.0 and not m[3:].any() for m in short)
    assert any(m[1:3].sum() == 0 for m in short)
    # default: the same stream as the plain block mask (no extra draw)
    plain = MaskConfig(noise=False)
    _, m0 = M.sample_window_perturbation(np.random.default_rng(5), T, J, valid, plain)
    ref = M.sample_mask(np.random.default_rng(5), valid, 0.0, 0.25, blocks=True, block_len=(2, 8))
    np.testing.assert_array_equal(m0[:valid], ref)
    with pytest.raises(ValueError, match="tail_prob"):
        MaskConfig(tail_prob=1.5)


def test_transition_masks_have_the_benchmark_shape():
    """transition_prob: that fraction of windows shows `context` visible frames, a gap of
    min..max masked ones and one visible target, nothing else (hand-checked run lengths); starts
    cover the window; short windows are cut, never left without a visible frame."""
    T, J = 48, 3
    cfg = MaskConfig(noise=False, transition_prob=0.5, transition_context=10,
                       transition_min=5, transition_max=30)
    rng = np.random.default_rng(1)
    shaped, gaps, starts = 0, [], []
    for _ in range(1000):
        _, m = M.sample_window_perturbation(rng, T, J, 44, cfg)
        assert not m[44:].any()
        vis = np.flatnonzero(m)
        if len(vis) == 11 and vis[9] - vis[0] == 9 and vis[10] - vis[9] > 1:
            shaped += 1
            gaps.append(vis[10] - vis[9] - 1)
            starts.append(vis[0])
    assert abs(shaped / 1000 - 0.5) < 0.06
    assert min(gaps) >= 5 and max(gaps) <= 30 and 15 < np.mean(gaps) < 20
    assert min(starts) == 0 and max(starts) > 20
    for n_valid in (1, 2, 3, 8, 12):
        m = M.sample_transition_mask(rng, n_valid, 10, 5, 30)
        assert m.sum() >= 1 and m.shape == (n_valid,)
    m = M.sample_transition_mask(np.random.default_rng(0), 8, 10, 5, 30)
    vis = np.flatnonzero(m)    # 8 frames: a gap of 5 or 6, context cut to fill the rest
    assert m.sum() == 8 - (vis[-1] - vis[-2] - 1) and vis[-1] - vis[-2] - 1 >= 5
    with pytest.raises(ValueError, match="transition"):
        MaskConfig(transition_min=0)
