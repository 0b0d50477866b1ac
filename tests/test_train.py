"""Training: the loss, optimisation on a fixed batch, exact resume, checkpoint errors."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from motion_fixtures import write_tiny_store

from posebert_jax.training.checkpoint import CheckpointError
from posebert_jax.config.loading import apply_overrides, load_config
from posebert_jax.data.store import MotionStore
from posebert_jax.training.step import pose_loss
from posebert_jax.training.train import Trainer, train_and_evaluate
from posebert_jax.data.derived import resolve_model_config


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    return write_tiny_store(tmp_path_factory.mktemp("store") / "tiny")


def tiny_cfg(store_path, *extra):
    return apply_overrides(load_config("tiny"), [f"data.store={store_path!r}", *extra])


def test_pose_loss_matches_hand_computation():
    rng = np.random.default_rng(0)
    B, T, J = 2, 3, 2
    pred = rng.normal(size=(B, T, J, 3, 3)).astype(np.float32)
    gt = rng.normal(size=(B, T, J, 3, 3)).astype(np.float32)
    mask = np.array([[1, 0, 1], [1, 1, 0]], np.float32)
    valid = np.array([[1, 1, 1], [1, 1, 0]], np.float32)
    batch = {"target_rotmats": gt, "mask": mask, "valid": valid}
    loss, m = pose_loss({"rotmats": pred}, batch, masked_weight=3.0)
    expected = 0.0
    for b in range(B):
        for t in range(T):
            w = valid[b, t] * (3.0 if mask[b, t] == 0 else 1.0)
            expected += w * np.sum((pred[b, t] - gt[b, t]) ** 2)
    np.testing.assert_allclose(float(loss), expected / B, rtol=1e-5)
    assert float(m["loss_pose"]) == pytest.approx(float(loss))


def test_pose_loss_hand_numbers():
    """1 joint, 3 frames: pred - gt = 1, 2, 3 everywhere (squared sums 9, 36, 81); frame 1 masked
    (weight 3), frame 2 padding (weight 0): (9 + 3 * 36) / 1 = 117."""
    gt = np.zeros((1, 3, 1, 3, 3), np.float32)
    pred = gt + np.array([1.0, 2.0, 3.0], np.float32)[None, :, None, None, None]
    batch = {"target_rotmats": gt, "mask": np.array([[1, 0, 1]], np.float32),
             "valid": np.array([[1, 1, 0]], np.float32)}
    loss, _ = pose_loss({"rotmats": pred}, batch, masked_weight=3.0)
    assert float(loss) == pytest.approx(117.0)
    loss, _ = pose_loss({"rotmats": pred}, batch)  # masked_weight 1: (9 + 36)
    assert float(loss) == pytest.approx(45.0)


def test_train_steps_reduce_loss_on_a_fixed_batch(store_path):
    cfg = tiny_cfg(store_path, "model.dropout=0.0")
    store = MotionStore.open(store_path)
    trainer = Trainer(cfg, resolve_model_config(cfg, store))
    from posebert_jax.data import pipeline as data_lib
    ds = data_lib.make_train_dataset(cfg, store, "train", batch_size=8, seed=0)
    batch = {k: jnp.asarray(v) for k, v in next(iter(ds)).items()}
    state = trainer.init_state()
    params, opt = state.params, state.opt_state
    first = float(trainer.eval_step(params, batch)["loss"])
    for s in range(40):
        params, opt, m = trainer.train_step(params, opt, batch, jnp.asarray(s))
    last = float(trainer.eval_step(params, batch)["loss"])
    assert np.isfinite(last) and last < 0.7 * first


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree.leaves(tree)]


@pytest.mark.parametrize("schedule", [[], ["optim.schedule='cosine'", "optim.warmup_steps=2",
                                          "optim.decay_steps=12"]])
def test_resume_is_exact(store_path, tmp_path, schedule):
    """2N steps in one go == N steps, stop, resume, N more steps (same parameters)."""
    common = ["train.eval_every=0", "ckpt.every=6", "train.log_every=3", *schedule]
    full = train_and_evaluate(tiny_cfg(store_path, "train.steps=12", *common), tmp_path / "a",
                              progress=False)
    train_and_evaluate(tiny_cfg(store_path, "train.steps=6", *common), tmp_path / "b", progress=False)
    resumed = train_and_evaluate(tiny_cfg(store_path, "train.steps=12", *common), tmp_path / "b",
                                 progress=False)
    assert full["steps"] == resumed["steps"] == 12
    for a, b in zip(_leaves(full["last_params"]), _leaves(resumed["last_params"])):
        np.testing.assert_array_equal(a, b)
    # ... and training really moved the parameters.
    init = Trainer(full["config"], full["model_config"]).init_state().params
    assert any(not np.array_equal(a, b) for a, b in zip(_leaves(init), _leaves(full["last_params"])))
    lines = [json.loads(x) for x in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [l["step"] for l in lines if l["kind"] == "train"] == [3, 6, 9, 12]


def test_best_checkpoint_and_outputs(store_path, tmp_path):
    res = train_and_evaluate(tiny_cfg(store_path, "train.steps=12", "train.eval_every=2",
                                      "optim.lr=3e-2"), tmp_path / "run", progress=False)
    val = [r for r in res["history"] if r["kind"] == "val"]
    assert [r["step"] for r in val] == [2, 4, 6, 8, 10, 12]
    best = min(val, key=lambda r: r["loss"])  # the lowest validation loss logged
    assert res["best_step"] == best["step"] and res["best_val_loss"] == best["loss"]
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["model"]["num_joints"] == 4 and saved["train"]["steps"] == 12
    assert sorted(p.name for p in (tmp_path / "run" / "best").iterdir()) == [str(best["step"])]
    # "params" are best/'s: they score the best validation loss again; "last_params" the last's.
    from posebert_jax.training.train import make_val_batches
    vb = make_val_batches(res["config"], MotionStore.open(store_path))
    assert res["trainer"].evaluate(res["params"], vb)["loss"] == pytest.approx(best["loss"], rel=1e-6)
    assert res["trainer"].evaluate(res["last_params"], vb)["loss"] == pytest.approx(val[-1]["loss"], rel=1e-6)


def test_corrupted_checkpoint_is_a_clear_error_and_is_kept(store_path, tmp_path):
    cfg = tiny_cfg(store_path, "train.steps=4", "train.eval_every=0", "ckpt.every=4")
    train_and_evaluate(cfg, tmp_path / "run", progress=False)
    ckpt_dir = tmp_path / "run" / "checkpoints" / "4" / "state"
    files = [p for p in ckpt_dir.rglob("*") if p.is_file() and p.stat().st_size > 0]
    for p in files:  # damage every data file of the state item
        p.write_bytes(b"\x00garbage" * 3)
    before = {p: p.read_bytes() for p in files}
    with pytest.raises(CheckpointError, match="checkpoints/4"):
        train_and_evaluate(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=8)),
                           tmp_path / "run", progress=False)
    assert {p: p.read_bytes() for p in files} == before


def test_work_dir_reuse_rules(store_path, tmp_path):
    cfg = ["train.steps=4", "train.eval_every=0"]
    train_and_evaluate(tiny_cfg(store_path, *cfg), tmp_path / "run", progress=False)
    with pytest.raises(CheckpointError, match="resume is off"):
        train_and_evaluate(tiny_cfg(store_path, *cfg, "ckpt.resume=False"), tmp_path / "run",
                           progress=False)
    cosine = ["optim.schedule='cosine'", "train.eval_every=0"]
    train_and_evaluate(tiny_cfg(store_path, "train.steps=4", *cosine), tmp_path / "cos", progress=False)
    with pytest.raises(CheckpointError, match="decay_steps"):
        train_and_evaluate(tiny_cfg(store_path, "train.steps=8", *cosine), tmp_path / "cos",
                           progress=False)
    # Training longer with the same constant schedule is a plain resume.
    res = train_and_evaluate(tiny_cfg(store_path, "train.steps=6", "train.eval_every=0"),
                             tmp_path / "run", progress=False)
    assert res["steps"] == 6


def test_incompatible_checkpoint_is_refused(store_path, tmp_path):
    train_and_evaluate(tiny_cfg(store_path, "train.steps=4", "train.eval_every=0"), tmp_path / "run",
                       progress=False)
    with pytest.raises(CheckpointError, match="model.dim"):
        train_and_evaluate(tiny_cfg(store_path, "train.steps=8", "train.eval_every=0", "model.dim=16",
                                    "model.num_heads=2", "model.head_dim=8"),
                           tmp_path / "run", progress=False)


def test_position_loss_matches_numpy_forward_kinematics():
    from motion_fixtures import TINY_SKELETON, smooth_motion

    from posebert_jax.maths.np_rotations import forward_kinematics as np_fk
    from posebert_jax.maths.kinematics import positions_root_at_origin
    rng = np.random.default_rng(4)
    pred, _ = smooth_motion(rng, 6, 4)
    gt, _ = smooth_motion(rng, 6, 4)
    pred, gt = pred.reshape(2, 3, 4, 3, 3), gt.reshape(2, 3, 4, 3, 3)
    ones = np.ones((2, 3), np.float32)
    batch = {"target_rotmats": gt, "mask": ones, "valid": ones}
    offsets = TINY_SKELETON.offsets.copy()
    offsets[0] = 0.0
    def fk(r):
        return positions_root_at_origin(r, TINY_SKELETON)
    loss, m = pose_loss({"rotmats": pred}, batch, position_weight=10.0, joint_positions=fk)
    p_pred = np_fk(pred.reshape(-1, 4, 3, 3), offsets, TINY_SKELETON.parents)[1]
    p_gt = np_fk(gt.reshape(-1, 4, 3, 3), offsets, TINY_SKELETON.parents)[1]
    expected_pos = np.sum((p_pred - p_gt) ** 2) / 2
    np.testing.assert_allclose(float(m["loss_positions"]), expected_pos, rtol=1e-4)
    np.testing.assert_allclose(float(loss), float(m["loss_pose"]) + 10 * expected_pos, rtol=1e-4)
    with pytest.raises(ValueError, match="skeleton"):
        pose_loss({"rotmats": pred}, batch, position_weight=1.0)
