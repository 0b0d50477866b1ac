"""The device feed (`training.device_batches`, `device_draws`, `row_maths`): its deterministic
part equals the host pipeline's NumPy maths on the same draws, its draws follow the laws of the
host's batch samplers (two-sample chi-square / KS with fixed seeds and large samples, so no
flakes), its batches do not depend on how the stream is sharded, and its stream resumes exactly."""
import dataclasses
import math
import uuid

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from posebert_jax.bench.inputs import _smooth_sequence, lafan_skeleton
from posebert_jax.config.loading import load_config
from posebert_jax.config.sections import AugmentConfig, MaskConfig
from posebert_jax.data import batch_sampling as BS
from posebert_jax.data import pipeline as D
from posebert_jax.data.store import MotionStore, write_store
from posebert_jax.maths import np_rotations as npr
from posebert_jax.training import device_batches as DB
from posebert_jax.training import device_draws as dd
from posebert_jax.training import row_maths as rm
from sampling_fixtures import P_MIN, assert_same_mask_laws, runs_of_zeros, same_distribution

def keys(n, seed=0):
    return jax.random.split(jax.random.key(seed), n)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    rng = np.random.default_rng(0)
    seqs = [_smooth_sequence(rng, 22, n, f"s{i}", "train") for i, n in enumerate([400, 250, 12])]
    path = write_store(tmp_path_factory.mktemp("dev") / uuid.uuid4().hex, name="dev",
                       skeleton=lafan_skeleton(), fps=30, sequences=seqs, source="synthetic")
    return MotionStore.open(path)


def _rows(R):
    return tuple(jnp.asarray(R.reshape(-1, 9)[:, k]) for k in range(9))


def _mats(rows):
    return np.asarray(rm.to_matrices(rows))


# ------------------------------------------------------------------------------ row maths
def test_row_maths_equal_the_numpy_rotations():
    rng = np.random.default_rng(1)
    n = 4000
    R0 = npr.rotvec_to_rotmat(rng.normal(size=(n, 3)).astype(np.float32))
    rel = rng.normal(size=(n, 3))
    rel /= np.linalg.norm(rel, axis=1, keepdims=True)
    ang = np.concatenate([rng.uniform(0, 0.3, n // 2), rng.uniform(2.6, np.pi - 1e-3, n // 2)])
    R1 = R0 @ npr.rotvec_to_rotmat((rel * ang[:, None]).astype(np.float32))  # far pairs too
    t = rng.uniform(0, 1, n).astype(np.float32)
    t[:100] = 0.0
    got = _mats(rm.slerp(_rows(R0), _rows(R1), jnp.asarray(t)))
    np.testing.assert_allclose(got, npr.slerp_rotmat(R0, R1, t), atol=2e-5)
    np.testing.assert_array_equal(got[:100], R0[:100])  # t == 0 copies the frame exactly
    x6 = rng.normal(size=(n, 6)).astype(np.float32)
    np.testing.assert_allclose(_mats(rm.from_sixd(jnp.asarray(x6))), npr.sixd_to_rotmat(x6),
                               atol=5e-6)
    v = np.concatenate([rng.normal(size=(n, 3)), 1e-5 * rng.normal(size=(100, 3))]).astype(np.float32)
    np.testing.assert_allclose(_mats(rm.from_rotvec(*jnp.asarray(v.T))), npr.rotvec_to_rotmat(v),
                               atol=2e-6)
    A, Bm = R0[:50], R1[:50]
    np.testing.assert_allclose(_mats(rm.matmul(_rows(A), _rows(Bm), transpose_a=True)),
                               np.swapaxes(A, -1, -2) @ Bm, atol=2e-6)


# ------------------------------------------------------------------------ apply = host maths
@pytest.mark.parametrize("variant", ["lafan", "joints", "plain"])
def test_apply_equals_the_host_batch_transform_on_the_same_draws(store, variant):
    """Same draws (the host's `WindowDraws`) -> the device's `apply` gives the host's
    `BatchTransform` batch: slerp, mirror, yaw, R @ exp(eps), 6D, masks."""
    cfg = load_config("lafan")
    mask = dataclasses.replace(cfg.mask, random_pose=False)
    if variant == "joints":
        mask = dataclasses.replace(mask, joint_perturb=True, noise_prob=1.0)
    aug = cfg.augment if variant != "plain" else D.no_augmentation(cfg.augment)
    cfg = dataclasses.replace(cfg, mask=mask, augment=aug)
    fn, n = D.train_batch_fn(cfg, store)
    feed = DB.DeviceFeed(cfg, store)
    idx = np.random.default_rng(2).integers(0, n, 48)
    d = fn.draws(idx, np.random.default_rng(3))
    ref = fn.transform(d, np.random.default_rng(4))
    jd = {k: jnp.asarray(v) for k, v in d.items() if v is not None}
    jd["rot6d_0"], jd["rot6d_1"] = (jnp.moveaxis(jd[k], -1, 0) for k in ("rot6d_0", "rot6d_1"))
    if "eps" in jd:
        jd["eps"] = jnp.moveaxis(jd["eps"], -1, 1)  # the device draws it component-first
    out = jax.jit(feed.apply)(jd)
    assert set(out) == set(ref)
    if variant == "lafan":
        assert d["mirror"].any() and d["yaw"].any() and (d["w"] > 0).any()
    for k in ref:
        np.testing.assert_allclose(np.asarray(out[k]), ref[k], atol=3e-6, err_msg=k)


def test_random_pose_swaps_whole_poses_from_other_windows(store):
    cfg = load_config("lafan")
    cfg = dataclasses.replace(cfg, mask=dataclasses.replace(
        cfg.mask, random_pose=True, random_pose_fraction=0.3, noise=False, mask=False),
        augment=D.no_augmentation(cfg.augment))
    feed = DB.DeviceFeed(cfg, store)
    arrays = feed.device_arrays()
    B = 64
    w = {"window": jnp.arange(B, dtype=jnp.int32) % len(feed),
         "position": jnp.arange(B, dtype=jnp.uint32)}
    d = jax.jit(feed.draws)(arrays, w, feed.data_key(0))
    out = jax.jit(feed.apply)(d)
    swap, row, frame = (np.asarray(d[k]) for k in ("swap", "swap_row", "swap_frame"))
    clean = np.asarray(out["target_rotmats"])[..., :, :2].reshape(B, 16, -1)
    x = np.asarray(out["inputs"])
    np.testing.assert_array_equal(x[~swap], clean[~swap])
    b, t = np.nonzero(swap)
    np.testing.assert_array_equal(x[b, t], clean[row[b, t], frame[b, t]])
    assert np.all(row[b, t] != b)
    assert stats.binomtest(int(swap.sum()), swap.size, 0.3).pvalue > P_MIN
    off = (row[b, t] - b) % B  # uniform over the other B - 1 windows
    assert stats.chisquare(np.bincount(off, minlength=B)[1:]).pvalue > P_MIN


# ------------------------------------------------------------------------ draws = host laws
@pytest.mark.parametrize("mask_cfg", [
    MaskConfig(),
    MaskConfig(mask_upper=0.6, block_min=3, block_max=10),
    MaskConfig(mask_blocks=False, mask_lower=0.2, mask_upper=0.4),
    MaskConfig(tail_prob=0.5),
    MaskConfig(transition_prob=0.4, transition_min=3, transition_max=8, transition_context=4),
    MaskConfig(mask=False),
], ids=["default", "long_blocks", "no_blocks", "tail", "transition", "off"])
@pytest.mark.parametrize("n", [16, 11])
def test_masks_follow_the_host_sampler(mask_cfg, n):
    T, count = 16, 6000
    ref = BS.sample_masks(np.random.default_rng(2), np.full(count, n), T, mask_cfg)
    got = np.asarray(jax.jit(jax.vmap(lambda k: dd.window_mask(k, n, T, mask_cfg)))(keys(count)))
    assert got.shape == (count, T) and np.all(got[:, n:] == 0)
    assert_same_mask_laws(ref, got, n, T)


def test_long_window_blocks_follow_the_host_sampler():
    T, count = 200, 3000
    cfg = MaskConfig(mask_lower=0.1, mask_upper=0.3, block_min=2, block_max=8)
    ref = BS.sample_masks(np.random.default_rng(3), np.full(count, T), T, cfg)
    got = np.asarray(jax.jit(jax.vmap(lambda k: dd.window_mask(k, T, T, cfg)))(keys(count, 1)))
    rg = [runs_of_zeros(m) for m in got]
    assert all(r.max() <= 8 and r[:-1].min() >= 2 for r in rg if len(r) > 1)
    assert same_distribution(np.concatenate([runs_of_zeros(m) for m in ref]),
                             np.concatenate(rg), 9) > P_MIN


def test_noise_laws():
    cfg = MaskConfig(noise_std=0.2, noise_std_min=0.01, noise_prob=0.6)
    B, T, J = 4000, 16, 22
    eps = np.asarray(jax.jit(jax.vmap(lambda k: dd.window_eps(k, T, J, cfg)))(keys(B, 2)))
    assert eps.shape == (B, 3, T, J)
    std = eps.reshape(B, -1).std(1)
    noisy = std > 0
    assert stats.binomtest(int(noisy.sum()), B, 0.6).pvalue > P_MIN
    u = (np.log(std[noisy]) - math.log(0.01)) / (math.log(0.2) - math.log(0.01))
    assert stats.kstest(u, "uniform").pvalue > 1e-3
    z = (eps[noisy][:40] / std[noisy][:40, None, None, None]).reshape(-1)
    assert stats.kstest(z, "norm").pvalue > P_MIN
    jcfg = MaskConfig(noise=False, joint_perturb=True, joint_perturb_fraction=0.15,
                      joint_perturb_std=0.5)
    e = np.asarray(jax.jit(jax.vmap(lambda k: dd.window_eps(k, T, J, jcfg)))(keys(300, 3)))
    hit = np.any(e != 0, 1)
    assert stats.binomtest(int(hit.sum()), hit.size, 0.15).pvalue > P_MIN
    assert stats.kstest(np.moveaxis(e, 1, -1)[hit].reshape(-1) / 0.5, "norm").pvalue > P_MIN
    assert dd.window_eps(jax.random.key(0), T, J, MaskConfig(noise=False)) is None


def test_timing_laws_and_window_fit():
    aug = AugmentConfig(time_warp_prob=0.3, speed_min=0.5, speed_max=2.0)
    T, count, L = 16, 20000, 200
    offset = np.random.default_rng(4).integers(0, 150, count)
    t0, speed, nv = jax.jit(jax.vmap(lambda k, o: dd.window_times(k, L, o, T, aug)))(
        keys(count, 4), jnp.asarray(offset))
    t0, speed = np.asarray(t0), np.asarray(speed)
    assert np.all(t0 >= 0) and np.all(t0 + speed * (T - 1) <= L - 1 + 1e-3) and np.all(nv == T)
    rt0, rspeed, _ = BS.sample_times(np.random.default_rng(5), np.full(count, L), offset, T, aug)
    warped, rwarped = np.abs(speed - 1) > 1e-6, np.abs(rspeed - 1) > 1e-6
    assert stats.binomtest(int(warped.sum()), count, 0.3).pvalue > P_MIN
    assert stats.ks_2samp(speed[warped], rspeed[rwarped]).pvalue > P_MIN
    assert stats.ks_2samp(t0, rt0).pvalue > P_MIN
    np.testing.assert_array_equal(t0[~warped], np.minimum(offset, L - T)[~warped])
    # short spans play as they are
    s = jax.vmap(lambda k: dd.window_times(k, 9, 0, T, aug))(keys(50, 6))
    assert np.all(np.asarray(s[1]) == 1.0) and np.all(np.asarray(s[2]) == 9)


def test_warp_and_reverse_equal_the_host():
    T = 16
    L = np.array([31, 31, 31, 31, 9, 9])
    t0 = np.array([0.0, 3.25, 2.0, 0.0, 0.0, 0.0])
    speed = np.array([1.0, 1.7, 0.6, 2.0, 1.0, 1.0])
    nvalid = np.minimum(L, T)
    rev = np.array([False, True, False, True, False, True])
    ref = BS.warp_and_reverse(t0, speed, L, nvalid, T, rev)
    got = jax.vmap(lambda *a: dd.warp_and_reverse(*a[:4], T, a[4]))(
        jnp.asarray(t0, jnp.float32), jnp.asarray(speed, jnp.float32), jnp.asarray(L),
        jnp.asarray(nvalid), jnp.asarray(rev))
    np.testing.assert_array_equal(np.asarray(got[0]), ref[0])
    np.testing.assert_array_equal(np.asarray(got[1]), ref[1])
    np.testing.assert_allclose(np.asarray(got[2]), ref[2], atol=5e-6)  # f32 times, f64 on the host


def test_augmentation_probabilities(store):
    cfg = load_config("lafan")
    cfg = dataclasses.replace(cfg, augment=dataclasses.replace(
        cfg.augment, reverse_prob=0.4, mirror_prob=0.7, yaw_range_deg=90.0))
    feed = DB.DeviceFeed(cfg, store)
    arrays = feed.device_arrays()
    B = 4000
    w = {"window": jnp.asarray(np.random.default_rng(6).integers(0, len(feed), B), jnp.int32),
         "position": jnp.arange(B, dtype=jnp.uint32)}
    d = jax.jit(feed.draws)(arrays, w, feed.data_key(1))
    mirror, yaw = np.asarray(d["mirror"]), np.asarray(d["yaw"])
    assert stats.binomtest(int(mirror.sum()), B, 0.7).pvalue > P_MIN
    assert stats.kstest(yaw, "uniform", args=(-np.pi / 2, np.pi)).pvalue > P_MIN


# ------------------------------------------------------------------------ stream and shards
def test_stream_is_sharding_free_and_resumes_exactly(store):
    cfg = dataclasses.replace(load_config("lafan"), mask=dataclasses.replace(
        load_config("lafan").mask, random_pose=False))
    feed = DB.DeviceFeed(cfg, store)
    full = iter(feed.stream(batch_size=8, seed=3))
    ref = [next(full) for _ in range(4)]
    parts = [iter(feed.stream(batch_size=4, seed=3, shard_index=i, shard_count=2)) for i in (0, 1)]
    arrays, key = feed.device_arrays(), feed.data_key(3)
    batch = jax.jit(feed.batch)
    for r in ref[:2]:
        halves = [next(p) for p in parts]
        for k in ("window", "position"):
            np.testing.assert_array_equal(np.concatenate([h[k] for h in halves]), r[k])
        whole = batch(arrays, r, key)  # per-window keys: a shard's rows are the whole's rows
        split = [batch(arrays, h, key) for h in halves]
        for k in whole:
            np.testing.assert_array_equal(np.concatenate([np.asarray(s[k]) for s in split]),
                                          np.asarray(whole[k]))
    it = iter(feed.stream(batch_size=8, seed=3))
    next(it)
    state = it.get_state()
    again = iter(feed.stream(batch_size=8, seed=3))
    again.set_state(state)
    for r in ref[1:]:
        got = next(again)
        np.testing.assert_array_equal(got["window"], r["window"])
        np.testing.assert_array_equal(got["position"], r["position"])


def test_feed_choice(store):
    cfg = load_config("lafan")
    assert DB.feed_kind(cfg, store) == "device"
    host = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, feed="host"))
    assert DB.feed_kind(host, store) == "host" and DB.DeviceFeed.for_config(host, store) is None
    kp = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, representation="keypoints3d"))
    assert DB.feed_kind(kp, store) == "host"
    forced = dataclasses.replace(kp, data=dataclasses.replace(kp.data, feed="device"))
    with pytest.raises(ValueError, match="data.feed='device' needs representation"):
        DB.feed_kind(forced, store)


def test_window_batches_cover_every_window_once_per_epoch():
    n, B = 37, 8  # batches run across epoch ends
    src = D.WindowBatches(n, B, seed=5)
    pos = np.concatenate([src[j]["position"] for j in range(3 * n)])
    win = np.concatenate([src[j]["window"] for j in range(3 * n)])
    np.testing.assert_array_equal(pos, np.arange(3 * n * B))
    epochs = win[: (len(win) // n) * n].reshape(-1, n)
    assert all(np.array_equal(np.sort(e), np.arange(n)) for e in epochs)  # a permutation each
    assert not np.array_equal(epochs[0], epochs[1])  # reshuffled every epoch
    again = D.WindowBatches(n, B, seed=5)
    np.testing.assert_array_equal(again[40]["window"], src[40]["window"])  # random access
    other = D.WindowBatches(n, B, seed=6)
    assert not np.array_equal(other[0]["window"], src[0]["window"])
