"""`evaluate` refuses what it cannot score honestly before any work (a store on another
skeleton, a store with another joint count, a --json folder that does not exist) and records
which checkpoint it scored."""
import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pytest
from motion_fixtures import TINY_SKELETON, write_tiny_store

from posebert_jax.cli import main
from posebert_jax.data.store import write_store
from posebert_jax.maths.skeleton import Skeleton


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny run saved in checkpoints/ only (no validation, so no best/)."""
    root = tmp_path_factory.mktemp("eval")
    store = write_tiny_store(root / "tiny")
    wd = root / "run"
    assert main(["train", "--config", "tiny", "--workdir", str(wd), "--no-progress", "--set",
                 f"data.store={store!r}", "train.steps=4", "--set", "train.eval_every=0",
                 "--set", "ckpt.every=2"]) == 0
    return wd, store


def _store_like(path, skeleton, seed=0):
    """The tiny store's motion on another skeleton (same frames, same splits)."""
    from posebert_jax.data.store import MotionStore
    src = MotionStore.open(write_tiny_store(str(path) + "_src", seed=seed))
    seqs = [dict(name=s.name, split=s.split, clip=s.meta.get("clip", s.name),
                 rotmats=np.asarray(src.sequence_rotmats(i))[:, :skeleton.num_joints],
                 root_translation=np.asarray(src.sequence_root_translation(i)))
            for i, s in enumerate(src.sequences)]
    return write_store(path, name="other", skeleton=skeleton, fps=30.0, sequences=seqs,
                       source="test", extra_manifest={"up_axis": "y"})


def _evaluate(wd, *args):
    return main(["evaluate", "--workdir", str(wd), "--task", "denoise", "--no-report", *args])


def test_a_store_on_another_skeleton_is_refused_before_any_work(run, tmp_path, capsys):
    wd, _ = run
    other = Skeleton(TINY_SKELETON.names, (-1, 0, 1, 1), TINY_SKELETON.offsets)
    path = _store_like(tmp_path / "other", other)
    out = tmp_path / "r.json"
    assert _evaluate(wd, "--store", str(path), "--json", str(out)) == 2
    err = capsys.readouterr().err
    assert str(path) in err and str(wd) in err and "parents differ" in err, err
    assert "'LeftLeg'" in err and "'RightLeg'" in err and err.count("\n") == 1
    assert not out.exists()
    offsets = TINY_SKELETON.offsets * np.array([1.0, 2.0, 1.0])
    path = _store_like(tmp_path / "longer", Skeleton(TINY_SKELETON.names, TINY_SKELETON.parents,
                                                     offsets))
    assert _evaluate(wd, "--store", str(path)) == 2
    assert "rest offsets differ" in capsys.readouterr().err


def test_a_store_with_another_joint_count_names_both_sizes(run, tmp_path, capsys):
    wd, _ = run
    three = Skeleton(TINY_SKELETON.names[:3], TINY_SKELETON.parents[:3],
                     TINY_SKELETON.offsets[:3])
    path = _store_like(tmp_path / "three", three)
    assert _evaluate(wd, "--store", str(path)) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "3 joints" in err and "4" in err and err.count("\n") == 1, err


def test_the_same_store_elsewhere_is_accepted_and_the_scored_checkpoint_recorded(run, tmp_path):
    wd, store = run
    copy = _store_like(tmp_path / "copy", TINY_SKELETON)
    out = tmp_path / "r.json"
    assert _evaluate(wd, "--store", str(copy), "--json", str(out)) == 0
    meta = json.loads(out.read_text())["meta"]
    steps = sorted(int(p) for p in os.listdir(wd / "checkpoints") if p.isdigit())
    assert not (wd / "best").exists() or not os.listdir(wd / "best")
    assert meta["checkpoint"] == "last" and meta["step"] == steps[-1] == 4


def test_json_into_a_missing_folder_fails_before_the_work(run, tmp_path, capsys):
    wd, _ = run
    report = tmp_path / "report"
    assert main(["evaluate", "--workdir", str(wd), "--task", "denoise", "--out", str(report),
                 "--json", str(tmp_path / "nope" / "r.json")]) == 2
    err = capsys.readouterr().err
    assert "nope" in err and "does not exist" in err and err.count("\n") == 1, err
    assert not report.exists()


def test_skeleton_differences_hand_cases():
    from posebert_jax.evaluation.trained import skeleton_differences
    a = TINY_SKELETON
    assert skeleton_differences(a, a) == []
    b = Skeleton(("Hips", "Spine", "L", "R"), a.parents, a.offsets)
    (d,) = skeleton_differences(a, b)
    assert "2 ('L' vs the model's 'LeftLeg')" in d and "3 ('R'" in d and "Hips" not in d
    c = Skeleton(a.names, a.parents, a.offsets + np.array([0, 0, 0.5]))
    assert skeleton_differences(a, c, offsets=False) == []
    assert "rest offsets differ" in skeleton_differences(a, c)[0]


def test_a_run_saves_its_skeleton_and_is_compared_with_it_after_its_store_moved(run, tmp_path):
    import shutil

    from posebert_jax.config.loading import load_config
    from posebert_jax.evaluation.trained import SKELETON_FILE, trained_skeleton
    wd = Path(run[0])
    assert Skeleton.from_dict(json.loads((wd / SKELETON_FILE).read_text())) == TINY_SKELETON
    moved = tmp_path / "copy"
    shutil.copytree(wd, moved)
    cfg = load_config(str(moved / "config.json"))
    (moved / SKELETON_FILE).unlink()
    gone = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, store=str(tmp_path / "nope")))
    sk, why = trained_skeleton(moved, gone)
    assert sk is None and SKELETON_FILE in why  # without the saved file: unknown, never guessed
    shutil.copy(wd / SKELETON_FILE, moved / SKELETON_FILE)
    sk, where = trained_skeleton(moved, gone)
    assert sk == TINY_SKELETON and where.endswith(SKELETON_FILE)
