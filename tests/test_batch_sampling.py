"""The batch-wide draws (`data.batch_sampling`, `pipeline.WindowDraws`) follow the documented
distributions: against the per-window reference functions of `masking` and against the
distributions themselves (chi-square / KS with fixed seeds and large samples, so no flakes)."""
import math
import uuid
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from posebert_jax.config.sections import AugmentConfig, Config, DataConfig, MaskConfig
from posebert_jax.data import augment as A
from posebert_jax.data import batch_sampling as BS
from posebert_jax.data import masking as M
from posebert_jax.data import pipeline as D
from posebert_jax.data.store import MotionStore, write_store
from posebert_jax.maths.skeleton import Skeleton
from sampling_fixtures import P_MIN, assert_same_mask_laws, runs_of_zeros, same_distribution

def reference_masks(cfg, n, T, count, seed):
    rng = np.random.default_rng(seed)
    return np.stack([M.sample_window_perturbation(rng, T, 1, n, cfg)[1] for _ in range(count)])


@pytest.mark.parametrize("blocks", [True, False])
def test_masked_fraction_uniform_within_bounds(blocks):
    T, lo, hi = 40, 0.1, 0.5
    m = BS.sample_block_masks(np.random.default_rng(0), np.full(20000, T), T, lo, hi,
                              blocks=blocks, block_len=(2, 6))
    k = (m == 0).sum(1)
    assert k.min() == 4 and k.max() == 20  # ceil(0.1 T) .. floor(0.5 T)
    counts = np.bincount(k, minlength=21)[4:]
    assert stats.chisquare(counts).pvalue > P_MIN


@pytest.mark.parametrize("mask_cfg", [
    MaskConfig(),
    MaskConfig(mask_upper=0.6, block_min=3, block_max=10),
    MaskConfig(mask_blocks=False, mask_lower=0.2, mask_upper=0.4),
    MaskConfig(tail_prob=0.5),
    MaskConfig(transition_prob=0.4, transition_min=3, transition_max=8, transition_context=4),
    MaskConfig(mask=False),
], ids=["default", "long_blocks", "no_blocks", "tail", "transition", "off"])
@pytest.mark.parametrize("n", [16, 11])
def test_batch_masks_match_the_per_window_reference(mask_cfg, n):
    """Same distribution of: masked count, run lengths, number of runs, per-frame masking."""
    T, count = 16, 6000
    ref = reference_masks(mask_cfg, n, T, count, seed=1)
    got = BS.sample_masks(np.random.default_rng(2), np.full(count, n), T, mask_cfg)
    assert got.shape == (count, T) and got.dtype == np.float32
    assert np.all(got[:, n:] == 0)  # padding is never visible
    assert_same_mask_laws(ref, got, n, T)


def test_long_windows_block_lengths_match_the_reference():
    """Many blocks per window: run lengths within [1, bmax] (only the last run is cut below
    bmin) and distributed as the per-window reference's; the blocks drawn before the cut are
    uniform in [bmin, bmax]."""
    T, bmin, bmax, count = 200, 2, 8, 3000
    cfg = MaskConfig(mask_lower=0.1, mask_upper=0.3, block_min=bmin, block_max=bmax)
    got = BS.sample_masks(np.random.default_rng(3), np.full(count, T), T, cfg)
    ref = reference_masks(cfg, T, T, count, seed=4)
    rg = [runs_of_zeros(m) for m in got]
    assert all(r.max() <= bmax and r[:-1].min() >= bmin for r in rg if len(r) > 1)
    ra = np.concatenate([runs_of_zeros(m) for m in ref])
    assert same_distribution(ra, np.concatenate(rg), bmax + 1) > P_MIN
    lens = BS._uniform_ints(np.random.default_rng(5), np.full(70000, bmin), bmax)
    assert stats.chisquare(np.bincount(lens)[bmin:]).pvalue > P_MIN


def test_transition_masks_match_the_reference_exactly_in_shape():
    rng = np.random.default_rng(4)
    n = np.array([1, 2, 3, 10, 40, 40])
    m = BS.sample_transition_masks(rng, n, 40, 10, 5, 30)
    assert m[0].sum() == m[1].sum() == 1 and m[0, 0] == m[1, 0] == 1
    for row, k in zip(m[2:], n[2:]):
        vis = np.flatnonzero(row)
        assert vis.max() < k
        c = len(vis) - 1  # the context run and one target frame
        assert np.all(np.diff(vis[:c]) == 1) and vis[c] - vis[c - 1] >= 2
        assert 1 <= vis[c] - vis[c - 1] - 1 <= 30


def test_noise_std_log_uniform_and_noise_prob():
    cfg = MaskConfig(noise_std=0.2, noise_std_min=0.01, noise_prob=0.6)
    B, T, J = 4000, 64, 50
    eps = BS.sample_eps(np.random.default_rng(5), B, T, J, cfg)
    assert eps.shape == (B, T, J, 3) and eps.dtype == np.float32
    std = eps.reshape(B, -1).std(1)
    noisy = std > 0
    assert stats.binomtest(int(noisy.sum()), B, 0.6).pvalue > P_MIN
    u = (np.log(std[noisy]) - math.log(0.01)) / (math.log(0.2) - math.log(0.01))
    assert stats.kstest(u, "uniform").pvalue > P_MIN
    # Gaussian per component at the window's std
    z = (eps[noisy][:50] / std[noisy][:50, None, None, None]).reshape(-1)
    assert stats.kstest(z[:20000], "norm").pvalue > P_MIN
    fixed = BS.sample_eps(np.random.default_rng(6), 200, T, J, MaskConfig(noise_std=0.05))
    np.testing.assert_allclose(fixed.reshape(200, -1).std(1), 0.05, rtol=0.03)
    assert BS.sample_eps(np.random.default_rng(6), 4, T, J, MaskConfig(noise=False)) is None


def test_joint_perturbation_fraction_and_std():
    cfg = MaskConfig(noise=False, joint_perturb=True, joint_perturb_fraction=0.15,
                     joint_perturb_std=0.5)
    B, T, J = 200, 16, 22
    eps = BS.sample_eps(np.random.default_rng(7), B, T, J, cfg)
    hit = np.any(eps != 0, -1)
    assert stats.binomtest(int(hit.sum()), hit.size, 0.15).pvalue > P_MIN
    vals = eps[hit].reshape(-1) / 0.5
    assert stats.kstest(vals, "norm").pvalue > P_MIN


def test_warp_and_reverse_equal_the_per_window_reference():
    rng = np.random.default_rng(8)
    T = 16
    L = np.array([31, 31, 31, 31, 9, 9])
    t0 = np.array([0.0, 3.25, 2.0, 0.0, 0.0, 0.0])
    speed = np.array([1.0, 1.7, 0.6, 2.0, 1.0, 1.0])
    nvalid = np.minimum(L, T)
    rev = np.array([False, True, False, True, False, True])
    i0, i1, w = BS.warp_and_reverse(t0, speed, L, nvalid, T, rev)
    for b in range(len(L)):
        if nvalid[b] == T:
            r0, r1, rw = A.warp_indices(T, speed[b], t0[b], L[b])
        else:
            r0 = r1 = np.minimum(np.arange(T), nvalid[b] - 1)
            rw = np.zeros(T, np.float32)
        if rev[b]:
            r = A.time_reverse(np.arange(T), nvalid[b])
            r0, r1, rw = r0[r], r1[r], rw[r]
        np.testing.assert_array_equal(i0[b], r0)
        np.testing.assert_array_equal(i1[b], r1)
        np.testing.assert_allclose(w[b], rw, atol=1e-6)
    del rng


def _ramp_store(tmp: Path):
    """Two long sequences whose root x is the frame number: a window's root shows its speed and
    direction."""
    names, parents = ("Hips", "LeftLeg", "RightLeg"), (-1, 0, 0)
    offsets = np.array([[0, 1, 0], [0.2, -0.5, 0], [-0.2, -0.5, 0]], np.float32)
    seqs = []
    for k, n in enumerate((400, 300)):
        root = np.zeros((n, 3), np.float32)
        root[:, 0] = np.arange(n)
        seqs.append(dict(name=f"s{k}", split="train", clip=f"c{k}", root_translation=root,
                         rotmats=np.broadcast_to(np.eye(3, dtype=np.float32), (n, 3, 3, 3))))
    path = write_store(tmp / uuid.uuid4().hex, name="ramp", fps=30.0, source="test",
                       skeleton=Skeleton(names, parents, offsets), sequences=seqs)
    return MotionStore.open(path)


def test_window_draws_augmentation_probabilities(tmp_path):
    store = _ramp_store(tmp_path)
    aug = AugmentConfig(time_warp_prob=0.3, reverse_prob=0.4, mirror_prob=0.7,
                        yaw_range_deg=90.0, speed_min=0.5, speed_max=2.0)
    T = 16
    context = int(math.ceil(aug.max_speed * (T - 1))) + 1
    src = D.WindowSource(store, "train", T, context=context)
    draws = D.WindowDraws(src, aug, MaskConfig(), num_joints=3)
    rng = np.random.default_rng(9)
    outs = [draws(rng.integers(0, len(src), 500), np.random.default_rng(100 + i))
            for i in range(8)]
    x = np.concatenate([o["root"][:, :, 0] for o in outs])
    step = np.diff(x, axis=1)
    np.testing.assert_allclose(step, np.broadcast_to(step[:, :1], step.shape), atol=1e-3)  # one speed
    speed, backwards = np.abs(step[:, 0]), step[:, 0] < 0
    n = len(speed)
    warped = np.abs(speed - 1.0) > 1e-4
    assert stats.binomtest(int(warped.sum()), n, 0.3).pvalue > P_MIN
    assert stats.binomtest(int(backwards.sum()), n, 0.4).pvalue > P_MIN
    # log-uniform speed in [0.5, 2] (windows near a sequence end are slowed to fit: excluded)
    u = (np.log(speed[warped]) - math.log(0.5)) / (math.log(2.0) - math.log(0.5))
    assert stats.kstest(u, "uniform").pvalue > P_MIN
    mirror = np.concatenate([o["mirror"] for o in outs])
    assert set(np.unique(mirror)) == {0.0, 1.0}
    assert stats.binomtest(int(mirror.sum()), n, 0.7).pvalue > P_MIN
    yaw = np.concatenate([o["yaw"] for o in outs])
    assert stats.kstest(yaw, "uniform", args=(-np.pi / 2, np.pi)).pvalue > P_MIN
    # off means off
    still = D.WindowDraws(src, AugmentConfig(yaw=False, mirror=False, time_warp=False,
                                             reverse=False), MaskConfig(), num_joints=3)
    o = still(np.arange(len(src)), np.random.default_rng(0))
    assert not o["mirror"].any() and not o["yaw"].any() and not o["w"].any()
    np.testing.assert_allclose(np.diff(o["root"][:, :, 0], axis=1), 1.0)


def test_shards_split_the_stream_into_disjoint_batches(tmp_path):
    store = _ramp_store(tmp_path)
    cfg = Config(data=DataConfig(window=16))
    full = iter(D.make_train_dataset(cfg, store, "train", batch_size=4, seed=2))
    ref = [next(full) for _ in range(6)]
    for i in range(2):
        it = iter(D.make_train_dataset(cfg, store, "train", batch_size=4, seed=2,
                                       shard_index=i, shard_count=2))
        for j in range(3):
            b = next(it)
            assert all(np.array_equal(b[k], ref[2 * j + i][k]) for k in b)


def test_batch_transform_noise_equals_the_reference(tmp_path):
    """inputs = 6D of R @ exp(eps) on the windows that drew noise, of R elsewhere (R: targets)."""
    from posebert_jax.data import representations as rep
    store = _ramp_store(tmp_path)
    src = D.WindowSource(store, "train", 16, context=31)
    mask_cfg = MaskConfig(mask=False, random_pose=False, noise_std=0.3, noise_prob=0.5)
    draws = D.WindowDraws(src, AugmentConfig(), mask_cfg, num_joints=3)
    enc = D.InputEncoder("rotations", store.skeleton)
    bt = D.BatchTransform(enc, mask_cfg)
    rng = np.random.default_rng(12)
    b = draws(np.arange(24), rng)
    b["rot6d_0"] = np.asarray(M.rotation_noise(rng, np.broadcast_to(np.eye(3, dtype=np.float32),
                                                                    (24, 16, 3, 3, 3)), 0.5)
                              [..., :, :2].reshape(24, 16, 3, 6))  # not the identity
    b["rot6d_1"] = b["rot6d_0"]
    out = bt(b, rng)
    ref = M.apply_rotation_noise(out["target_rotmats"], b["eps"])
    np.testing.assert_allclose(out["inputs"], rep.rotations_to_input(ref), atol=2e-6)
    clean = ~np.any(b["eps"].reshape(24, -1) != 0, 1)
    assert 0 < clean.sum() < 24
    np.testing.assert_array_equal(out["inputs"][clean],
                                  rep.rotations_to_input(out["target_rotmats"][clean]))
