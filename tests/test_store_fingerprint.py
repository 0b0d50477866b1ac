"""A work dir records the fingerprint of its store (issue 19, unsafe 3): a resume on a store
whose frames or sequence table changed is refused naming what changed, unless accepted; a mean
pose that differs is one line; an old work dir without a fingerprint resumes and gets one."""
import dataclasses
import json
import shutil

import numpy as np
import pytest
from train_fixtures import shared_trainer, store_path, tiny_cfg, trainer_cache  # noqa: F401

from posebert_jax.common.files import read_json
from posebert_jax.config.loading import apply_overrides, load_config, to_dict
from posebert_jax.data.fingerprint import fingerprint_changes, store_fingerprint
from posebert_jax.data.store import MotionStore
from posebert_jax.training.checkpoint import CheckpointError, config_differences
from posebert_jax.training.loop import FINGERPRINT_NAME
from posebert_jax.training.train import train_and_evaluate

RUN = ["train.eval_every=2", "ckpt.every=2", "train.log_every=2"]


def _reverse_frames(store_dir, split):
    """Reverses the rotations of `split`'s sequences in place (same values, other order)."""
    seqs = json.loads((store_dir / "sequences.json").read_text())
    rot = np.load(store_dir / "rotations.npy", mmap_mode="r+")
    for s in seqs:
        if s["split"] == split:
            a, b = s["start"], s["start"] + s["length"]
            rot[a:b] = np.ascontiguousarray(rot[a:b][::-1])
    rot.flush()
    del rot


def _run_files(wd):
    return {p: p.read_bytes() for p in sorted(wd.rglob("*")) if p.is_file() and p.name != "train.lock"}


def test_fingerprint_sees_each_split_and_the_table(store_path, tmp_path):  # noqa: F811
    copy = tmp_path / "s"
    shutil.copytree(store_path, copy)
    fp = store_fingerprint(MotionStore.open(copy))
    assert sorted(fp["splits"]) == ["cross_clip", "test", "train", "val"]
    assert fingerprint_changes(fp, store_fingerprint(MotionStore.open(copy))) == []
    _reverse_frames(copy, "test")
    assert fingerprint_changes(fp, store_fingerprint(MotionStore.open(copy))) == \
        ["split 'test' (its frames)"]
    seqs = json.loads((copy / "sequences.json").read_text())
    seqs[0]["clip"] = "other.bvh"
    (copy / "sequences.json").write_text(json.dumps(seqs))
    assert fingerprint_changes(fp, store_fingerprint(MotionStore.open(copy)))[-1] == \
        "the sequence table (sequences.json)"


def test_a_resume_on_a_changed_store_is_refused_unless_accepted(store_path, tmp_path,  # noqa: F811
                                                                 shared_trainer):  # noqa: F811
    copy, wd = tmp_path / "store", tmp_path / "run"
    shutil.copytree(store_path, copy)
    train_and_evaluate(tiny_cfg(str(copy), "train.steps=4", *RUN), wd, progress=False)
    saved = read_json(wd / FINGERPRINT_NAME)
    assert saved == store_fingerprint(MotionStore.open(copy))
    _reverse_frames(copy, "val")  # best/ would compare losses on other validation windows
    before = _run_files(wd)
    with pytest.raises(CheckpointError, match=r"store_fingerprint.json: the store .* is not the "
                                              r"one this run was trained on: split 'val' \(its "
                                              r"frames\) changed.*accept-store-change"):
        train_and_evaluate(tiny_cfg(str(copy), "train.steps=6", *RUN), wd, progress=False)
    assert _run_files(wd) == before  # refused before anything was written
    res = train_and_evaluate(tiny_cfg(str(copy), "train.steps=6", *RUN), wd, progress=False,
                             accept_store_change=True)
    assert res["steps"] == 6
    assert read_json(wd / FINGERPRINT_NAME) == store_fingerprint(MotionStore.open(copy))
    _reverse_frames(copy, "train")
    with pytest.raises(CheckpointError, match=r"split 'train' \(its frames\) changed"):
        train_and_evaluate(tiny_cfg(str(copy), "train.steps=8", *RUN), wd, progress=False)


def test_accepting_a_changed_train_split_keeps_the_runs_mean_pose(store_path, tmp_path,  # noqa: F811
                                                                  shared_trainer):  # noqa: F811
    copy, wd = tmp_path / "store", tmp_path / "run"
    shutil.copytree(store_path, copy)
    cfg = tiny_cfg(str(copy), "train.steps=4", "model.init_from='mean'", *RUN)
    first = train_and_evaluate(cfg, wd, progress=False)
    seqs = json.loads((copy / "sequences.json").read_text())
    s = next(q for q in seqs if q["split"] == "train")
    rot = np.load(copy / "rotations.npy", mmap_mode="r+")
    rot[s["start"]:s["start"] + s["length"]] = rot[s["start"]]  # other frames: another mean pose
    rot.flush()
    del rot
    more = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=6))
    with pytest.raises(CheckpointError, match="split 'train'"):
        train_and_evaluate(more, wd, progress=False)
    res = train_and_evaluate(more, wd, progress=False, accept_store_change=True)
    assert res["steps"] == 6
    assert res["model_config"].mean_pose == first["model_config"].mean_pose


def test_an_old_work_dir_without_a_fingerprint_resumes_and_gets_one(store_path, tmp_path,  # noqa: F811
                                                                     shared_trainer):  # noqa: F811
    wd = tmp_path / "run"
    train_and_evaluate(tiny_cfg(store_path, "train.steps=4", *RUN), wd, progress=False)
    (wd / FINGERPRINT_NAME).unlink()
    res = train_and_evaluate(tiny_cfg(store_path, "train.steps=6", *RUN), wd, progress=False)
    assert res["steps"] == 6
    assert read_json(wd / FINGERPRINT_NAME) == store_fingerprint(MotionStore.open(store_path))


def test_a_different_mean_pose_is_one_line_not_its_floats():
    a = to_dict(apply_overrides(load_config("tiny"), []))
    b = json.loads(json.dumps(a))
    a["model"]["mean_pose"] = [0.0] * 264
    b["model"]["mean_pose"] = [0.0] * 263 + [0.5]
    (line,) = config_differences(a, b)
    assert line == "model.mean_pose: the mean pose differs (1 of 264 values, by up to 0.5)"
