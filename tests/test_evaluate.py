"""Whole-sequence evaluation: window stitching, task inputs, metrics wiring, and the CLI."""
import json

import jax.numpy as jnp
import numpy as np
import pytest
from motion_fixtures import TINY_SKELETON, smooth_motion, write_tiny_store

from posebert_jax.cli import main
from posebert_jax.evaluation.evaluate import (DENOISE, FILL, TaskSpec, drop_mask, evaluate_sequences,
                                   make_task_input, predict_sequence, window_starts)
from posebert_jax.maths.np_rotations import sixd_to_rotmat
from posebert_jax.data.representations import rotations_to_input


@pytest.mark.parametrize("n, window, stride", [(5, 8, 4), (8, 8, 4), (37, 8, 4), (100, 16, 8)])
def test_window_starts_cover_every_frame(n, window, stride):
    starts = window_starts(n, window, stride)
    covered = np.zeros(max(n, window), bool)
    for s in starts:
        covered[s:s + window] = True
    assert covered[:n].all() and starts.min() == 0
    assert starts.max() + window == max(n, window)


def identity_predict(inputs, mask):
    B, T, D = inputs.shape
    return {"rotmats": jnp.asarray(sixd_to_rotmat(np.asarray(inputs).reshape(B, T, D // 6, 6))),
            "sixd": jnp.asarray(inputs), "tpos": jnp.broadcast_to(jnp.arange(T), (B, T))}


@pytest.mark.parametrize("n", [5, 16, 53])
@pytest.mark.parametrize("blend", ["centre", "average"])
def test_predict_sequence_stitches_windows_back_in_order(n, blend):
    rot, _ = smooth_motion(np.random.default_rng(0), n, 4)
    x = rotations_to_input(rot).astype(np.float32)
    out = predict_sequence(identity_predict, x, np.ones(n, np.float32), 16, blend=blend)
    np.testing.assert_allclose(out["rotmats"], rot, atol=1e-5)
    if n > 16 and blend == "centre":  # interior frames come from a window near its centre
        interior = out["tpos"][8:-8]
        assert interior.min() >= 4 and interior.max() <= 11


def test_average_blend_is_the_triangle_weighted_mean():
    n, T = 20, 8
    rng = np.random.default_rng(5)
    per_window = {}

    def predict(inputs, mask):  # a different random 6D per window, so blending shows
        vals = rng.normal(size=inputs.shape[:2] + (6,)).astype(np.float32)
        per_window["v"] = vals
        return {"sixd": jnp.asarray(vals)}

    out = predict_sequence(predict, np.zeros((n, 6), np.float32), np.ones(n, np.float32), T,
                           stride=2, batch_size=1000)
    starts = window_starts(n, T, 2)
    tri = 1 - np.abs(np.arange(T) - (T - 1) / 2) / (T / 2)
    f = 9  # a frame covered by several windows
    num = sum(tri[f - s] * per_window["v"][k, f - s] for k, s in enumerate(starts) if s <= f < s + T)
    den = sum(tri[f - s] for s in starts if s <= f < s + T)
    np.testing.assert_allclose(out["sixd"][f], num / den, rtol=1e-5)


def test_drop_mask_fraction_and_determinism():
    m1 = drop_mask(np.random.default_rng(3), 200, 0.3, 8)
    m2 = drop_mask(np.random.default_rng(3), 200, 0.3, 8)
    np.testing.assert_array_equal(m1, m2)
    assert 0.3 <= 1 - m1.mean() <= 0.36 and m1.sum() > 0
    rot, _ = smooth_motion(np.random.default_rng(1), 50, 4)
    noisy, mask = make_task_input(rot, FILL)
    np.testing.assert_array_equal(noisy, rot)  # fill: no noise on visible frames
    noisy, mask = make_task_input(rot, DENOISE)
    assert mask.all() and not np.allclose(noisy, rot)


def test_evaluate_sequences_identity_model_equals_input():
    rng = np.random.default_rng(2)
    seqs = [smooth_motion(rng, n, 4)[0] for n in (40, 70)]
    rep = evaluate_sequences(seqs, TINY_SKELETON, TaskSpec("denoise", noise_std=0.05),
                             predict_fn=identity_predict, window=16)
    assert rep["num_frames"] == 110
    assert rep["posebert"]["mpjpe"] == pytest.approx(rep["input"]["mpjpe"], rel=1e-4)
    assert rep["savgol"]["mpjpe"] < rep["input"]["mpjpe"]  # smooth motion: SG denoises
    fill = evaluate_sequences(seqs, TINY_SKELETON, FILL, predict_fn=identity_predict, window=16)
    assert fill["input"]["mpjpe_missing"] > fill["input"]["mpjpe"] > 0


def test_cli_info_train_evaluate(tmp_path, capsys):
    store = write_tiny_store(tmp_path / "store")
    assert main(["info", "--config", "tiny"]) == 0
    assert "parameters:" in capsys.readouterr().out
    assert main(["train", "--config", "tiny", "--workdir", str(tmp_path / "bad"),
                 "--set", "optim.nope=1"]) == 2
    assert "unknown config key" in capsys.readouterr().err
    assert main(["data", "--config", "tiny", "--set", f"data.store={store!r}", "--batches", "2"]) == 0
    out = capsys.readouterr().out
    assert "inputs (4, 8, 24) float32" in out and "windows/s" in out
    run = tmp_path / "run"
    assert main(["train", "--config", "tiny", "--workdir", str(run), "--no-progress", "--set",
                 f"data.store={store!r}", "train.steps=6", "--set", "train.eval_every=3"]) == 0
    saved = json.loads((run / "config.json").read_text())
    assert saved["train"]["steps"] == 6 and saved["train"]["eval_every"] == 3  # both --set kept
    assert main(["evaluate", "--workdir", str(run), "--splits", "test", "cross_clip",
                 "--task", "denoise", "fill", "--no-report", "--json", str(tmp_path / "r.json")]) == 0
    res = json.loads((tmp_path / "r.json").read_text())
    tables = {"test_denoise", "test_fill", "cross_clip_denoise", "cross_clip_fill"}
    assert tables <= set(res) and "drop_curve" not in res and not (run / "report.md").exists()
    assert all(np.isfinite(res[k]["posebert"]["mpjpe"]) for k in tables)
    assert main(["evaluate", "--workdir", str(tmp_path / "nothing")]) == 2
