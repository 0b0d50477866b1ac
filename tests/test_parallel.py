"""Data parallelism (posebert_jax.training.parallel): 4 CPU devices match 1, checkpoints move between device
counts, batch/device mismatches are clear errors, and processes read disjoint shares of the data.

The 4-device runs happen in a subprocess: `--xla_force_host_platform_device_count` must be set
before JAX starts, and this test process (conftest) runs on one device -- the reference.
"""
import json
import os
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from motion_fixtures import TINY_SKELETON, smooth_motion, write_tiny_store

from posebert_jax.data import pipeline as data_lib
from posebert_jax.training import parallel
from posebert_jax.config.errors import ConfigError
from posebert_jax.config.loading import apply_overrides, load_config
from posebert_jax.data.store import MotionStore, write_store
from posebert_jax.training.train import Trainer, train_and_evaluate

STEPS = 6  # train steps of the compared runs; the 4-device run also checkpoints at STEPS // 2
COMMON = ["train.batch_size=8", "train.eval_every=0", f"train.steps={STEPS}",
          f"ckpt.every={STEPS // 2}", "ckpt.keep=3", "train.log_every=1", "mask.random_pose=False"]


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
    return iter(data_lib.make_train_dataset(
        load_config("tiny"), store, "train", batch_size=batch_size, seed=3, augment=False,
        shard_index=shard_index, shard_count=shard_count, **kw))


def test_process_shards_are_disjoint_and_cover_the_windows(id_store):
    """Two simulated processes (index 0 and 1 of 2, 4 rows each): over one epoch (24 steps of a
    global batch of 8 = 192 windows) they read disjoint windows that together are every window,
    and at each step exactly the windows of the one-process 8-row batch (the perturbations are
    drawn per batch, so a process holding half a batch draws its own masks and noise: same
    distributions, other values)."""
    full = _stream(id_store, 8)
    shards = [_stream(id_store, 4, p, 2) for p in range(2)]
    starts = [[], []]
    for _ in range(24):
        g, parts = next(full), [next(s) for s in shards]
        for k in ("target_rotmats", "target_root", "valid"):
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
    plain = iter(data_lib.make_train_dataset(   # the whole stream, no shard arguments
        load_config("tiny"), id_store, "train", batch_size=8, seed=3, augment=False))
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


# ------------------------------------------------------------------ 4 devices against 1 device
# Each child trains COMMON from scratch in OUT/NAME and saves its final parameters to OUT/NAME.npz.
# Single-process child (4 devices): also tries a batch of 6. Multi-process child (2 processes x 2
# devices, jax.distributed over localhost, gloo collectives): each process reads its own shard.
CHILD = textwrap.dedent("""
    import json, os, sys
    store, out, name, overrides, rank, port = sys.argv[1:7]
    import jax
    jax.config.update("jax_disable_most_optimizations", True)
    if port:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        from posebert_jax.training.parallel import initialize_distributed
        assert initialize_distributed(f"localhost:{port}", 2, int(rank))
    import numpy as np
    from posebert_jax.config.errors import ConfigError
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.training.train import train_and_evaluate
    assert jax.device_count() == 4, jax.devices()
    cfg = apply_overrides(load_config("tiny"), [f"data.store={store!r}", *json.loads(overrides)])
    res = train_and_evaluate(cfg, os.path.join(out, name), progress=False)
    leaves = jax.tree.leaves(res["last_params"])
    report = {"replicated": all(x.sharding.is_fully_replicated and len(x.sharding.device_set) == 4
                                for x in leaves)}
    if jax.process_index() == 0:
        np.savez(os.path.join(out, name + ".npz"), *[np.asarray(x.addressable_data(0))
                                                      for x in leaves])
    if not port:
        try:
            train_and_evaluate(apply_overrides(cfg, ["train.batch_size=6"]),
                               os.path.join(out, "bad"), progress=False)
        except ConfigError as e:
            report["error"] = str(e)
        report["bad_workdir_created"] = os.path.exists(os.path.join(out, "bad"))
    with open(os.path.join(out, f"{name}{rank}.json"), "w") as f:
        json.dump(report, f)
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _spawn(store_path, out, name, devices, rank="", port=""):
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
    return subprocess.Popen([sys.executable, "-c", CHILD, store_path, str(out), name,
                             json.dumps(COMMON), str(rank), str(port)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _params(path):
    with np.load(path) as z:
        return [z[f"arr_{i}"] for i in range(len(z.files))]


def _run_records(workdir):
    rows = [json.loads(x) for x in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r["kind"] == "run"]


def _describe(n, batch, processes=1):
    return {"num_devices": n, "mesh": {"shape": {"data": n}, "axis_names": ["data"]},
            "process_count": processes, "device_kind": "cpu", "global_batch": batch,
            "per_device_batch": batch // n}


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    return write_tiny_store(tmp_path_factory.mktemp("store") / "tiny")


def test_four_devices_match_one_and_their_checkpoints_resume_on_one(store_path, tmp_path):
    """Same seed, same global batch of 8, 6 steps: 1 process x 4 devices gives this 1-device
    process's parameters within float tolerance; 2 processes x 2 devices (subprocesses) train
    the same parameters too (the device feed keys each window's draws by its place in the stream,
    so a process holding half a batch draws exactly the one-process values); every run's step-3
    checkpoint, resumed here on 1 device, reaches that run's step-6 parameters; a batch of 6 on
    4 devices is refused before the work dir is created."""
    port = _free_port()
    children = [_spawn(store_path, tmp_path, "four", 4),
                *[_spawn(store_path, tmp_path, "multi", 2, rank, port) for rank in (0, 1)]]
    try:  # the 1-device reference runs here meanwhile
        assert jax.device_count() == 1
        one = train_and_evaluate(tiny_cfg(store_path), tmp_path / "one", progress=False)
        outs = [c.communicate(timeout=400)[0] for c in children]
    finally:
        for c in children:
            c.kill()
    for c, out in zip(children, outs):
        assert c.returncode == 0, out[-3000:]
    p1 = _leaves(one["last_params"])
    init = _leaves(Trainer(one["config"], one["model_config"]).init_state().params)
    assert max(np.max(np.abs(a - b)) for a, b in zip(p1, init)) > 1e-3  # training moved them
    four, multi = _params(tmp_path / "four.npz"), _params(tmp_path / "multi.npz")
    for a, b, c in zip(p1, four, multi):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(c, a, rtol=1e-4, atol=1e-5)
    reports = [json.loads((tmp_path / f).read_text()) for f in ("four.json", "multi0.json",
                                                                 "multi1.json")]
    assert all(r["replicated"] for r in reports)
    assert "train.batch_size=6 is not divisible by the 4 devices" in reports[0]["error"]
    assert not reports[0]["bad_workdir_created"]
    for name, want in (("four", _describe(4, 8)), ("multi", _describe(4, 8, 2))):
        (rec,) = _run_records(tmp_path / name)
        assert {k: rec[k] for k in want} == want and rec["step"] == 0 and rec["feed"] == "device"
    assert _run_records(tmp_path / "one")[0]["num_devices"] == 1

    for name, ref in (("four", four), ("multi", multi)):  # resume step 3 on this 1-device process
        resumed = tmp_path / f"{name}_resumed"
        shutil.copytree(tmp_path / name, resumed)
        shutil.rmtree(resumed / "checkpoints" / str(STEPS))
        res = train_and_evaluate(tiny_cfg(store_path), resumed, progress=False)
        assert res["steps"] == STEPS
        for a, b, c in zip(_leaves(res["last_params"]), ref, p1):  # the 1-device stream
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(a, c, rtol=1e-4, atol=1e-5)
        assert [(r["step"], r["num_devices"]) for r in _run_records(resumed)] == \
            [(0, 4), (STEPS // 2, 1)]
