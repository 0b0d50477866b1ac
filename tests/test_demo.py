"""The demo end to end on a generated store (its LAFAN1 download replaced): the baselines tuned
on validation, scored with those values, printed in report.md / report.json, and the animation."""
import json

import pytest
from motion_fixtures import TINY_SKELETON, write_tiny_store
from PIL import Image

import posebert_jax.demo as demo
from posebert_jax.data.store import MotionStore
from posebert_jax.evaluation.evaluate import DENOISE, evaluate_sequences, split_rotmats

SMALL = ["train.steps=2", "train.eval_every=2", "model.depth=1", "model.dim=32", "model.num_heads=2",
         "model.head_dim=16", "model.mlp_dim=32", "train.batch_size=4"]


def test_demo_tunes_the_baselines_on_validation_and_reports_them(tmp_path, monkeypatch):
    store = MotionStore.open(write_tiny_store(tmp_path / "store", lengths=(300, 150, 200, 160)))
    reads = []
    real = store.split_sequences
    monkeypatch.setattr(store, "split_sequences", lambda s, **kw: reads.append(s) or real(s, **kw))
    monkeypatch.setattr(demo, "ensure_lafan", lambda data_dir, cache_dir=None: store)
    md = demo.run_demo(tmp_path / "out", minutes=None, progress=False, overrides=SMALL).read_text()
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    t = rep["baseline_tuning"]
    assert t["tuned"] and t["split"] == "val" and "val" in reads
    sg = t["error_models"]["denoise"]["savgol"]["params"]
    # the test split's SG column is scored with the values tuned on validation
    ref = evaluate_sequences(split_rotmats(store, "test"), TINY_SKELETON, DENOISE,
                             methods=("savgol",), savgol_window=sg["window"],
                             savgol_order=sg["order"])
    assert rep["denoise"]["savgol"]["mpjpe"] == pytest.approx(ref["savgol"]["mpjpe"], rel=1e-9)
    row = next(line for line in md.splitlines() if line.startswith("| denoise |") and "(" in line)
    assert f"({sg['window']}, {sg['order']})" in row and "## Baselines" in md
    assert {"drop0", "drop90", "fill", "example"} <= set(t["error_models"])
    # the cross-clip rows have their own tuning, without the clip they score (all of test2.bvh)
    c = rep["baseline_tuning_cross_clip"]
    assert c["tuned"] and c["split"] == "val" and c["exclude_clips"] == ["test2.bvh"]
    csg = c["error_models"]["denoise"]["savgol"]["params"]
    ref = evaluate_sequences(split_rotmats(store, "cross_clip"), TINY_SKELETON, DENOISE,
                             methods=("savgol",), savgol_window=csg["window"],
                             savgol_order=csg["order"])
    assert rep["cross_clip_denoise"]["savgol"]["mpjpe"] == pytest.approx(ref["savgol"]["mpjpe"],
                                                                        rel=1e-9)
    assert "Cross-clip rows (tuned without test2.bvh)" in md
    im = Image.open(tmp_path / "out" / "animation.gif")
    assert im.n_frames > 1
