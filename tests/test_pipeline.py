"""The grain training pipeline on tiny stores."""
import json
import pickle
import tempfile
import uuid
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot

from posebert_jax.data import pipeline as D
from posebert_jax.config.sections import Config, DataConfig, REPRESENTATIONS
from posebert_jax.maths import np_rotations as npr
from posebert_jax.data import representations as rep
from posebert_jax.config.sections import AugmentConfig
from posebert_jax.config.sections import MaskConfig
from posebert_jax.maths.skeleton import Skeleton
from posebert_jax.data.store import MotionStore, write_store

NAMES = ("Hips", "LeftUpLeg", "LeftLeg", "RightUpLeg", "RightLeg", "Spine", "Neck",
         "LeftShoulder", "LeftArm", "RightShoulder", "RightArm")
PARENTS = (-1, 0, 1, 0, 3, 0, 5, 6, 7, 6, 9)
OFFSETS = np.array([[0.1, 0.9, -0.2], [0.0, 0.02, 0.1], [0.43, 0, 0], [0.0, 0.02, -0.1],
                    [0.43, 0, 0], [0.07, -0.03, 0], [0.5, 0, 0], [0.2, -0.01, 0.06],
                    [0.11, 0, 0], [0.2, -0.01, -0.06], [0.11, 0, 0]])
J = len(NAMES)
OFF = dict(mask=False, noise=False, random_pose=False, joint_perturb=False, keypoint_noise=False)
CLEAN_MASK = MaskConfig(**OFF)
NO_AUG = AugmentConfig(yaw=False, mirror=False, time_warp=False, reverse=False)


def make_sequences(lengths, splits, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for k, (n, sp) in enumerate(zip(lengths, splits)):
        rv = np.cumsum(rng.normal(size=(n, J, 3)) * 0.05, 0) + rng.normal(size=(1, J, 3)) * 0.5
        R = Rot.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(n, J, 3, 3).astype(np.float32)
        tr = np.cumsum(rng.normal(size=(n, 3)) * 0.01, 0).astype(np.float32)
        out.append(dict(name=f"seq{k}", split=sp, clip=f"clip{k}.bvh", rotmats=R,
                        root_translation=tr))
    return out


_TMP = tempfile.TemporaryDirectory(prefix="posebert-test-data-")  # removed at exit


def fake_store(lengths=(60, 40, 10), splits=("train", "train", "train"), seed=0):
    """A real (small) store on disk holding these sequences; ``.rotmats`` (F, J, 3, 3) are the
    float32 rotations written to it, for the tests' references."""
    seqs = make_sequences(lengths, splits, seed)
    path = write_store(Path(_TMP.name) / uuid.uuid4().hex, name="t", fps=30.0, source="test",
                       skeleton=Skeleton(NAMES, PARENTS, OFFSETS), sequences=seqs)
    st = MotionStore.open(path)
    st.rotmats = np.concatenate([s["rotmats"] for s in seqs])
    return st


@pytest.fixture(scope="module")
def store():
    return fake_store()


def config(*, data=DataConfig(), mask=MaskConfig(), augment=AugmentConfig()) -> Config:
    """A Config with these pipeline sections (the window: data.window, 16 by default)."""
    return Config(data=data, mask=mask, augment=augment)


def take(ds, n):
    it = iter(ds)
    return [next(it) for _ in range(n)]


def same(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("representation", REPRESENTATIONS)
def test_batch_keys_shapes_dtypes(store, representation):
    cfg = DataConfig(representation=representation)
    b = take(D.make_train_dataset(config(data=cfg), store, "train", batch_size=4, seed=0), 1)[0]
    keys = set(D.BATCH_KEYS) | ({"target_transl"} if representation.endswith("+2d") else set())
    assert set(b) == keys
    din = D.input_dim(cfg, num_joints=J)
    shapes = dict(inputs=(4, 16, din), mask=(4, 16), valid=(4, 16), target_rotmats=(4, 16, J, 3, 3),
                  target_root=(4, 16, 3), target_transl=(4, 16, 3))
    for k, v in b.items():
        assert v.shape == shapes[k] and v.dtype == np.float32, k
        assert np.all(np.isfinite(v)), k
    # masked frames carry no input
    assert not np.any(b["inputs"][b["mask"] == 0])
    R = b["target_rotmats"]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)


def test_deterministic_for_a_seed(store):
    a = take(D.make_train_dataset(config(), store, "train", batch_size=4, seed=7), 3)
    b = take(D.make_train_dataset(config(), store, "train", batch_size=4, seed=7), 3)
    c = take(D.make_train_dataset(config(), store, "train", batch_size=4, seed=8), 3)
    assert all(same(x, y) for x, y in zip(a, b))
    assert not same(a[0], c[0])


def test_checkpoint_restore_mid_epoch(store):
    kw = dict(batch_size=4, seed=3)
    it = iter(D.make_train_dataset(config(), store, "train", **kw))
    for _ in range(5):  # 5 x 4 of ~72 windows: mid-epoch
        next(it)
    state = json.loads(json.dumps(it.get_state()))  # JSON-serialisable
    expected = [next(it) for _ in range(4)]
    it2 = iter(D.make_train_dataset(config(), store, "train", **kw))
    it2.set_state(state)
    assert all(same(x, next(it2)) for x in expected)


def test_epochs_reshuffled_and_infinite():
    st = fake_store(lengths=(64, 32), splits=("train", "train"))
    cfg = DataConfig(stride=16)  # windows: starts 0,16,32,48 and 0,16 -> 6 windows
    ds = D.make_train_dataset(config(data=cfg, mask=CLEAN_MASK, augment=NO_AUG), st, "train",
                              batch_size=2, seed=1)
    batches = take(ds, 3 * 4)  # 4 epochs of 3 batches: infinite stream
    keys = [tuple(np.round(r[0], 6)) for b in batches for r in b["target_root"]]
    epochs = [keys[i:i + 6] for i in range(0, 24, 6)]
    assert all(sorted(e) == sorted(epochs[0]) for e in epochs)  # each epoch: every window once
    assert len(set(epochs[0])) == 6
    assert len({tuple(e) for e in epochs}) > 1                   # but in a new order


def find_window(store, R):
    """(global frame start) of the store window equal to R (T, J, 3, 3), or None."""
    T = len(R)
    for s in store.sequences:
        for a in range(s.start, s.start + s.length - T + 1):
            if np.allclose(store.rotmats[a:a + T], R, atol=1e-6):
                return a
    return None


def test_clean_pipeline_reproduces_the_store(store):
    cfg = config(data=DataConfig(pad_short=False), mask=CLEAN_MASK, augment=NO_AUG)
    b = take(D.make_train_dataset(cfg, store, "train", batch_size=8, seed=0), 1)[0]
    for i in range(8):
        a = find_window(store, b["target_rotmats"][i])
        assert a is not None
        np.testing.assert_allclose(b["target_root"][i], store.root_translation[a:a + 16], atol=1e-6)
    np.testing.assert_allclose(b["inputs"], rep.rotations_to_input(b["target_rotmats"]), atol=1e-6)
    assert b["mask"].min() == 1 and b["valid"].min() == 1


def test_perturbations_leave_targets_untouched(store):
    mask_cfg = MaskConfig(joint_perturb=True, random_pose_fraction=0.3)
    cfg = config(data=DataConfig(pad_short=False), mask=mask_cfg, augment=NO_AUG)
    b = take(D.make_train_dataset(cfg, store, "train", batch_size=8, seed=0), 1)[0]
    for i in range(8):  # targets are exact store windows ...
        assert find_window(store, b["target_rotmats"][i]) is not None
    clean = rep.rotations_to_input(b["target_rotmats"])
    vis = b["mask"] > 0
    assert (b["mask"] == 0).any()
    assert np.abs(b["inputs"][vis] - clean[vis]).mean() > 0.01  # ... inputs are perturbed
    # the store itself is untouched
    np.testing.assert_array_equal(store.rotations, npr.rotmat_to_sixd(store.rotmats))


def test_augmentations_keep_valid_motion(store):
    aug = AugmentConfig(time_warp_prob=1.0)
    b = take(D.make_train_dataset(config(mask=CLEAN_MASK, augment=aug), store, "train",
                                  batch_size=16, seed=0), 2)
    for x in b:
        R = x["target_rotmats"]
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
        # bone lengths of the FK positions stay the skeleton's (rigid body, valid motion)
        p = npr.forward_kinematics(R, OFFSETS, PARENTS, x["target_root"])[1]
        L = np.linalg.norm(p[..., 1:, :] - p[..., [max(q, 0) for q in PARENTS[1:]], :], axis=-1)
        np.testing.assert_allclose(L, np.broadcast_to(np.linalg.norm(OFFSETS[1:], axis=-1),
                                                      L.shape), atol=1e-5)
        np.testing.assert_allclose(x["inputs"], rep.rotations_to_input(R) * x["mask"][..., None],
                                   atol=1e-6)


def test_padding_short_sequences():
    st = fake_store(lengths=(10,), splits=("train",))
    b = take(D.make_train_dataset(config(augment=NO_AUG), st, "train", batch_size=2, seed=0), 1)[0]
    assert np.all(b["valid"][:, :10] == 1) and np.all(b["valid"][:, 10:] == 0)
    assert np.all(b["mask"][:, 10:] == 0) and not b["inputs"][:, 10:].any()
    # padding repeats the last real frame, so targets stay rotations; real frames are the clip
    np.testing.assert_allclose(b["target_rotmats"][0, 10:],
                               np.broadcast_to(st.rotmats[9], (6, J, 3, 3)), atol=1e-6)
    np.testing.assert_allclose(b["target_rotmats"][0, :10], st.rotmats, atol=1e-6)
    with pytest.raises(ValueError, match="no sequence of at least"):
        D.make_train_dataset(config(data=DataConfig(pad_short=False)), st, "train", batch_size=2,
                             seed=0)


def test_windows_and_sequence_selection():
    st = fake_store(lengths=(30, 20, 25), splits=("train", "train", "test"))
    src = D.WindowSource(st, "train", 16, stride=4)
    # starts 0,4,8,12,14 (flush with the end) and 0,4 (flush: 4)
    assert list(zip(src.seq_index, src.starts)) == [(0, 0), (0, 4), (0, 8), (0, 12), (0, 14),
                                                    (1, 0), (1, 4)]
    assert len(D.WindowSource(st, ["train", "test"], 16, stride=100)) == 2 + 2 + 2
    assert set(D.WindowSource(st, "train", 16, exclude_clips=("clip0.bvh",)).seq_index) == {1}
    assert set(D.WindowSource(st, ["train", "test"], 16, clips=("clip2*",)).seq_index) == {2}
    assert set(D.WindowSource(st, "train", 16, sequence_filter=lambda s: s.name == "seq1")
               .seq_index) == {1}
    with pytest.raises(ValueError, match="no split"):
        D.WindowSource(st, "val", 16)
    with pytest.raises(ValueError, match="no sequences left"):
        D.WindowSource(st, "train", 16, clips=("nothing",))
    # the split list and clip filters reach make_train_dataset through DataConfig
    cfg = config(data=DataConfig(exclude_clips=("clip0.bvh",)), mask=CLEAN_MASK, augment=NO_AUG)
    b = take(D.make_train_dataset(cfg, st, ["test"], batch_size=2, seed=0), 1)[0]
    assert all(find_window(st, r) >= 50 for r in b["target_rotmats"])  # only seq2 frames


def test_on_disk_store_and_pickling(tmp_path):
    from posebert_jax.data.store import MotionStore, write_store
    seqs = make_sequences((40, 20), ("train", "train"))
    path = write_store(tmp_path / "s", name="t", skeleton=Skeleton(NAMES, PARENTS, OFFSETS),
                       fps=30, sequences=seqs, source="test")
    st = MotionStore.open(path)
    src = D.WindowSource(st, "train", 16)
    blob = pickle.dumps(src)
    assert len(blob) < 20_000  # the memory maps are not copied to the workers
    src2 = pickle.loads(blob)
    for i in (0, len(src) - 1):
        a, b = src[i], src2[i]
        assert all(np.array_equal(a[k], b[k]) for k in a)
    # a store path works like an opened store
    x = take(D.make_train_dataset(config(), str(path), "train", batch_size=2, seed=0), 1)[0]
    y = take(D.make_train_dataset(config(), st, "train", batch_size=2, seed=0), 1)[0]
    assert same(x, y)


def test_worker_processes_give_the_same_batches(store):
    kw = dict(batch_size=4, seed=11)
    ref = take(D.make_train_dataset(config(), store, "train", **kw), 4)
    it = iter(D.make_train_dataset(config(), store, "train", num_workers=2, **kw))
    got = [next(it) for _ in range(2)]
    state = json.loads(json.dumps(it.get_state()))
    got += [next(it) for _ in range(2)]
    it.close()
    assert all(same(a, b) for a, b in zip(ref, got))
    it2 = iter(D.make_train_dataset(config(), store, "train", num_workers=2, **kw))
    it2.set_state(state)
    again = [next(it2) for _ in range(2)]
    it2.close()
    del it, it2
    assert all(same(a, b) for a, b in zip(ref[2:], again))


def test_config_helpers():
    assert D.input_dim(DataConfig(), num_joints=24) == 144
    assert D.input_dim(DataConfig(representation="keypoints3d"), num_joints=21) == 69
    assert D.input_dim(DataConfig(representation="keypoints3d+2d"), num_joints=22) == 116
    assert DataConfig(representation="keypoints3d+2d").use_camera
    assert not DataConfig().use_camera
    n = D.no_augmentation(AugmentConfig())
    assert not (n.yaw or n.mirror or n.time_warp or n.reverse or n.random_placement)
    with pytest.raises(ValueError):
        DataConfig(representation="quaternions")


def store_time(store, r):
    """Fractional global frame time of a root position r on the store's piecewise-linear
    root trajectory (reference for time-warp checks)."""
    best = (np.inf, None)
    for s in store.sequences:
        a = np.arange(s.start, s.start + s.length - 1)
        p0, d = store.root_translation[a], store.root_translation[a + 1] - store.root_translation[a]
        w = np.clip(np.sum((r - p0) * d, -1) / np.sum(d * d, -1), 0, 1)
        res = np.linalg.norm(p0 + w[:, None] * d - r, axis=-1)
        k = int(np.argmin(res))
        if res[k] < best[0]:
            best = (res[k], a[k] + w[k])
    assert best[0] < 1e-5
    return best[1]


@pytest.mark.parametrize("reverse", [False, True])
def test_time_warped_windows_follow_the_store_motion(store, reverse):
    from scipy.spatial.transform import Slerp
    aug = AugmentConfig(yaw=False, mirror=False, time_warp_prob=1.0, reverse=reverse,
                        reverse_prob=1.0)
    cfg = config(data=DataConfig(pad_short=False), mask=CLEAN_MASK, augment=aug)
    b = take(D.make_train_dataset(cfg, store, "train", batch_size=6, seed=2), 1)[0]
    speeds = []
    for R, root in zip(b["target_rotmats"], b["target_root"]):
        tau = np.array([store_time(store, r) for r in root])
        step = np.diff(tau)
        np.testing.assert_allclose(step, step[0], atol=1e-3)  # constant speed ...
        speeds.append(abs(step[0]))
        assert (step[0] < 0) == reverse                       # ... backwards when reversed
        for j in (0, 5, 10):  # rotations are the slerp of the store frames at those times
            s = Slerp(np.arange(len(store.rotmats)),
                      Rot.from_matrix(store.rotmats[:, j].astype(np.float64)))
            np.testing.assert_allclose(R[:, j], s(tau).as_matrix(), atol=2e-3)
    assert 0.5 - 1e-3 <= min(speeds) and max(speeds) <= 2.0 + 1e-3 and np.ptp(speeds) > 0.1
