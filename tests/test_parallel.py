"""Data parallelism (posebert_jax.parallel): 4 CPU devices match 1, checkpoints move between device
counts, batch/device mismatches are clear errors, and processes read disjoint shares of the data.

The 4-device runs happen in a subprocess: `--xla_force_host_platform_device_count` must be set
before JAX starts, and this test process (conftest) runs on one device -- the reference.
"""
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from motion_fixtures import TINY_SKELETON, smooth_motion, write_tiny_store

from posebert_jax import data as data_lib
from posebert_jax import parallel
from posebert_jax.config import ConfigError, apply_overrides, load_config
from posebert_jax.store import MotionStore, write_store

STEPS = 6  # train steps of the compared runs; the 4-device run also checkpoints at STEPS // 2
COMMON = ["train.batch_size=8", "train.eval_every=0", f"train.steps={STEPS}",
          f"ckpt.every={STEPS // 2}", "ckpt.keep=3", "train.log_every=1"]


def tiny_cfg(store_path, *extra):
    return apply_overrides(load_config("tiny"), [f"data.store={store_path!r}", *COMMON, *extra])


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


# ---------------------------------------------------------------------- the data side, no devices
@pytest.fixture(scope="module")
def id_store(tmp_path_factory):
    """One 199-frame training sequence whose root x coordinate is the frame number: with no
    augmentation, target_root[b, 0, 0] names the window start (192 windows of 8 frames)."""
    rot, _ = smooth_motion(np.random.default_rng(0), 199, TINY_SKELETON.num_joints)
    root = np.zeros((199, 3), np.float32)
    root[:, 0] = np.arange(199)
    path = tmp_path_factory.mktemp("ids") / "ids"
    write_store(path, name="ids", skeleton=TINY_SKELETON, fps=30.0, source="tests/test_parallel.py",
                sequences=[dict(name="s", split="train", rotmats=rot, root_translation=root,
                                clip="c.bvh")], extra_manifest={"up_axis": "y"})
    return MotionStore.open(path)


def _stream(store, batch_size, shard_index=0, shard_count=1, **kw):
    cfg = load_config("tiny")
    return iter(data_lib.make_train_dataset(
        store, "train", window=8, batch_size=batch_size, seed=3, data_cfg=cfg.data,
        mask_cfg=cfg.mask, aug_cfg=data_lib.no_augmentation(cfg.augment),
        shard_index=shard_index, shard_count=shard_count, **kw))


def test_process_shards_are_disjoint_and_cover_the_windows(id_store):
    """Two simulated processes (index 0 and 1 of 2, 4 rows each): over one epoch (24 steps of a
    global batch of 8 = 192 windows) they read disjoint windows that together are every window,
    and at each step exactly the windows (and per-window draws) of the one-process 8-row batch."""
    full = _stream(id_store, 8)
    shards = [_stream(id_store, 4, p, 2) for p in range(2)]
    starts = [[], []]
    for _ in range(24):
        g, parts = next(full), [next(s) for s in shards]
        for k in ("target_rotmats", "target_root", "mask", "valid"):
            np.testing.assert_array_equal(g[k], np.concatenate([parts[0][k], parts[1][k]]), k)
        for p in range(2):
            starts[p] += parts[p]["target_root"][:, 0, 0].astype(int).tolist()
    assert len(starts[0]) == len(set(starts[0])) == 96 and len(set(starts[1])) == 96
    assert not set(starts[0]) & set(starts[1])
    assert sorted(starts[0] + starts[1]) == list(range(192))
    # the iterator state is the step, whatever the process count: resuming on 1 process works
    assert shards[0].get_state() == shards[1].get_state() == full.get_state()
    with pytest.raises(ValueError, match="shard 2 of 2"):
        _stream(id_store, 4, 2, 2)


def test_one_process_one_device_changes_nothing(id_store):
    """On one device the placement functions are the identity and the stream is today's."""
    dp = parallel.setup(0, 8)
    assert dp.num_devices == 1 and not dp.active
    assert dp.stream_kwargs() == {"batch_size": 8, "shard_index": 0, "shard_count": 1}
    cfg = load_config("tiny")
    plain = iter(data_lib.make_train_dataset(   # the call train_and_evaluate made before
        id_store, "train", window=8, batch_size=8, seed=3, data_cfg=cfg.data, mask_cfg=cfg.mask,
        aug_cfg=data_lib.no_augmentation(cfg.augment)))
    sharded = _stream(id_store, **dp.stream_kwargs())
    for _ in range(3):
        a, b = next(plain), next(sharded)
        assert a.keys() == b.keys()
        placed = dp.put_batch(b)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])
            np.testing.assert_array_equal(np.asarray(placed[k]), a[k])
    tree = {"w": np.arange(3.0)}
    assert dp.replicate(tree) is tree
    d = dp.describe()
    assert d["num_devices"] == 1 and d["mesh"] == {"shape": {"data": 1}, "axis_names": ["data"]}


def test_bad_device_counts_are_clear_errors():
    n = jax.device_count()
    with pytest.raises(ConfigError, match=f"train.devices={n + 1} but only {n}"):
        parallel.setup(n + 1, 8)
    with pytest.raises(ConfigError, match="train.devices must be >= 0"):
        parallel.setup(-1, 8)


def test_distributed_launch_arguments(monkeypatch):
    """Without launch arguments nothing is initialised; an incomplete launch is a ConfigError
    naming what to pass (no coordinator is ever contacted here)."""
    for name in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(name, raising=False)
    assert parallel.initialize_distributed() is False
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ConfigError, match="JAX_NUM_PROCESSES='two' is not an integer"):
        parallel.initialize_distributed()
