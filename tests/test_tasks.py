"""Every evaluation task on generated motion: output schema and one property each, the one
evaluation path for every input representation, the report writer and the CLI."""
import json

import jax.numpy as jnp
import numpy as np
import pytest
from motion_fixtures import TINY_SKELETON, smooth_motion, write_tiny_store
from scipy.spatial.transform import Rotation

from posebert_jax.evaluation import inbetween, tasks
from posebert_jax.evaluation.evaluate import (SequenceModel, TaskSpec, evaluate_sequences, make_task_input,
                                   random_drop_mask)
from posebert_jax.maths.np_rotations import rotmat_to_sixd, sixd_to_rotmat

J = TINY_SKELETON.num_joints


def identity_predict(inputs, mask):
    """A 'model' returning its (6D) input: PoseBERT's output equals what it was given."""
    B, T, D = inputs.shape
    x = np.asarray(inputs).reshape(B, T, D // 6, 6)
    return {"rotmats": jnp.asarray(sixd_to_rotmat(x)), "sixd": jnp.asarray(inputs)}


def oracle_model(clean_windows):
    """A 'model' that returns the ground truth of the windows it is run on (run_windows only)."""
    def predict(inputs, mask):
        B, T = mask.shape
        r = clean_windows[:B, :T]
        pad = T - r.shape[1]
        r = np.concatenate([r, np.broadcast_to(np.eye(3), (B, pad, J, 3, 3))], 1)
        return {"rotmats": jnp.asarray(r), "sixd": jnp.asarray(rotmat_to_sixd(r).reshape(B, T, -1))}
    return predict


def constant_velocity_motion(n, seed=0, root_speed=(0.01, 0.0, 0.02)):
    """R_j(t) = R_j(0) exp(t w_j) (constant angular velocity, local frame) and a linear root."""
    rng = np.random.default_rng(seed)
    r0 = Rotation.random(J, random_state=seed).as_matrix()
    w = rng.normal(scale=0.03, size=(J, 3))
    t = np.arange(n)[:, None, None]
    turn = Rotation.from_rotvec((t * w).reshape(-1, 3)).as_matrix().reshape(n, J, 3, 3)
    rot = np.einsum("jab,tjbc->tjac", r0, turn)
    root = np.arange(n)[:, None] * np.asarray(root_speed)[None]
    return rot.astype(np.float64), root


@pytest.fixture(scope="module")
def motion():
    rng = np.random.default_rng(1)
    seqs, roots = zip(*[smooth_motion(rng, n, J) for n in (90, 70)])
    return list(seqs), list(roots)


# ------------------------------------------------------------------------ the one path


def test_random_drop_mask_exact_count_keeps_a_frame():
    m = random_drop_mask(np.random.default_rng(0), 50, 0.3)
    assert (m == 0).sum() == 15
    assert random_drop_mask(np.random.default_rng(0), 10, 0.99).sum() == 1
    with pytest.raises(ValueError, match="drop_fraction"):
        TaskSpec("x", drop_fraction=1.0)


def test_identity_model_equals_input_for_every_method_schema(motion):
    seqs, roots = motion
    model = SequenceModel(identity_predict, 16)
    rep = evaluate_sequences(seqs, TINY_SKELETON, TaskSpec("d", noise_std=0.05), model=model,
                             roots=roots)
    assert set(rep) >= {"input", "slerp", "savgol", "median", "posebert", "num_frames", "task"}
    assert rep["posebert"]["mpjpe"] == pytest.approx(rep["input"]["mpjpe"], rel=1e-4)
    assert rep["slerp"]["mpjpe"] == rep["input"]["mpjpe"]  # nothing missing: both are the input
    assert rep["savgol"]["mpjpe"] < rep["input"]["mpjpe"]


@pytest.mark.parametrize("representation", ["keypoints3d", "keypoints3d+2d"])
def test_keypoint_models_run_on_the_same_path(tmp_path, representation, motion):
    """A keypoint-input model (untrained) gets inputs from its own encoder; the camera variant
    places each sequence in front of the camera first and is scored in that frame."""
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.evaluation.evaluate import sequence_model
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.train import Trainer
    from posebert_jax.data.derived import resolve_model_config
    from posebert_jax.maths.skeleton import Skeleton
    from posebert_jax.data.store import write_store
    arms = Skeleton(("Hips", "Spine", "LeftArm", "RightArm"), (-1, 0, 1, 1),
                    np.array([[0, 1.0, 0], [0, 0.4, 0], [0.2, 0.1, 0], [-0.2, 0.1, 0]]))
    seqs, roots = motion
    path = write_store(tmp_path / "s", name="arms", skeleton=arms, fps=30.0, source="test",
                       sequences=[dict(name=f"s{i}", split=sp, rotmats=r, root_translation=t)
                                  for i, (r, t, sp) in enumerate(zip(seqs, roots, ("train", "test")))],
                       extra_manifest={"up_axis": "y"})
    store = MotionStore.open(path)
    cfg = apply_overrides(load_config("tiny"), [f"data.store={str(store.path)!r}",
                                                f"data.representation={representation!r}"])
    mc = resolve_model_config(cfg, store)
    trainer = Trainer(cfg, mc, store.skeleton)
    model = sequence_model(trainer, trainer.init_params, cfg, store.skeleton)
    assert model.representation == representation and model.camera == representation.endswith("2d")
    x = model.encode(*model.place(seqs[0], roots[0]), np.ones(len(seqs[0])))
    assert x.shape == (len(seqs[0]), mc.input_dim)
    if model.camera:
        rot, root = model.place(seqs[0], roots[0])
        assert (root + store.skeleton.offsets[0])[0, 2] > 1.0  # in front of the camera
    rep = evaluate_sequences(seqs, store.skeleton, TaskSpec("f", drop_fraction=0.3), model=model,
                             roots=roots)
    assert np.isfinite(rep["posebert"]["mpjpe"]) and np.isfinite(rep["posebert"]["mpjpe_missing"])


def test_frame_step_model_runs_every_phase(motion):
    seqs, roots = motion
    model = SequenceModel(identity_predict, 8, frame_step=3)
    noisy, mask = make_task_input(seqs[0], TaskSpec("d", noise_std=0.05))
    np.testing.assert_allclose(model.run(noisy, roots[0], mask), noisy, atol=1e-5)


# ------------------------------------------------------------------------ drop curve


def test_drop_curve_schema_and_rate_zero_equals_input(motion):
    seqs, roots = motion
    rows = tasks.drop_curve(seqs, TINY_SKELETON, SequenceModel(identity_predict, 16), roots=roots,
                            rates=(0.0, 0.3, 0.6))
    assert [r["rate"] for r in rows] == [0.0, 0.3, 0.6]
    for r in rows:
        assert set(r) == {"rate", "nearest", "slerp", "savgol", "median", "posebert", "gain"}
    r0 = rows[0]  # nothing dropped: every fill method is the input itself
    assert r0["slerp"] == r0["nearest"]
    assert r0["posebert"] == pytest.approx(r0["nearest"], rel=1e-4)
    assert r0["gain"]["slerp"] == 0.0
    # dropped frames of a smooth motion: slerp fill beats holding the nearest frame
    assert rows[2]["slerp"] < rows[2]["nearest"]
    assert rows[2]["gain"]["slerp"] == pytest.approx(1 - rows[2]["slerp"] / rows[2]["nearest"])


# ------------------------------------------------------------------------ future prediction


def test_velocity_propagation_exact_on_constant_angular_velocity():
    rot, root = constant_velocity_motion(60)
    res = tasks.future([rot.astype(np.float32)], TINY_SKELETON, None, roots=[root],
                       observed=15, horizons=(5, 10, 30), noise_std=0.0, stride=5)
    assert [r["horizon"] for r in res["rows"]] == [5, 10, 30]
    for r in res["rows"]:
        assert set(r) == {"horizon", "posebert", "no_velocity", "velocity", "damped_velocity"}
        assert r["posebert"] is None
        assert r["velocity"] < 1e-3                     # mm: exact up to float32
        assert r["no_velocity"] > 1.0
        # damped: it moves on (closer than holding) but falls behind the constant motion
        assert r["velocity"] < r["damped_velocity"] < r["no_velocity"]
    assert res["rows"][2]["no_velocity"] > res["rows"][0]["no_velocity"]


def test_future_posebert_only_where_the_window_fits(motion):
    seqs, roots = motion
    model = SequenceModel(identity_predict, 20)        # 15 observed + 5 fits, + 10 does not
    res = tasks.future(seqs, TINY_SKELETON, model, roots=roots, observed=15, horizons=(5, 10),
                       noise_std=0.05)
    assert res["rows"][0]["posebert"] is not None and res["rows"][1]["posebert"] is None
    assert res["not_measurable"] == [10]
    # the identity model shows masked frames as zeros -> a degenerate pose, far off
    assert res["rows"][0]["posebert"] > res["rows"][0]["no_velocity"]


def _moves_then_stops(n, observed=15, seed=0):
    """Constant angular velocity up to frame `observed` - 1, then held still."""
    rot, root = constant_velocity_motion(n, seed=seed)
    rot[observed:] = rot[observed - 1]
    root[observed:] = root[observed - 1]
    return rot.astype(np.float32), root


@pytest.mark.parametrize("motion_kind, best", [("constant", 1.0), ("stops", 0.05)])
def test_damping_tuned_per_horizon_follows_the_motion(motion_kind, best):
    """Motion that keeps its velocity wants no damping (1.0); motion that stops right after the
    observed frames wants the most (the smallest candidate), at every horizon; the picked
    damping's tuning score is the future row's value when scored on the same clips."""
    from posebert_jax.evaluation import baseline_tuning as bt
    make = (lambda n, seed: (constant_velocity_motion(n, seed=seed)[0].astype(np.float32),
                             constant_velocity_motion(n, seed=seed)[1])) \
        if motion_kind == "constant" else (lambda n, seed: _moves_then_stops(n, seed=seed))
    seqs, roots = zip(*[make(60, k) for k in range(2)])
    tuned = tasks.tune_damping(list(seqs), TINY_SKELETON, roots=list(roots), observed=15,
                               horizons=(5, 30), noise_std=0.0, stride=60)
    assert set(tuned) == {"future_clean h=5", "future_clean h=30"}
    for entry in tuned.values():
        e = entry["damped_velocity"]
        assert e["params"] == {"damping": best}
        assert e["trials"] == min(bt.TRIAL_BUDGET, len(bt.DAMPINGS)) == len(e["scored"])
        assert e["scored"][0][0] == tasks.DAMPING          # searched from the old fixed value
        assert e["mpjpe"] == pytest.approx(min(s for _, s in e["scored"]), abs=1e-3)
    tuning = {"error_models": tuned}
    res = tasks.future(list(seqs), TINY_SKELETON, None, roots=list(roots), observed=15,
                       horizons=(5, 30), noise_std=0.0, stride=60, tuning=tuning)
    assert res["damping"] == {5: best, 30: best}
    for row in res["rows"]:
        e = tuned[f"future_clean h={row['horizon']}"]["damped_velocity"]
        assert row["damped_velocity"] == pytest.approx(e["mpjpe"], rel=1e-6, abs=1e-6)
    if motion_kind == "constant":                       # damping 1.0 is constant velocity
        assert all(r["damped_velocity"] == r["velocity"] for r in res["rows"])
    untuned = tasks.future(list(seqs), TINY_SKELETON, None, roots=list(roots), observed=15,
                           horizons=(5, 30), noise_std=0.0, stride=60)
    assert untuned["damping"] == {5: tasks.DAMPING, 30: tasks.DAMPING}


def test_tune_baselines_tunes_damping_only_with_the_future_task(tmp_path):
    from posebert_jax.data.store import MotionStore
    store = MotionStore.open(write_tiny_store(tmp_path / "s", lengths=(120, 90, 80)))
    with_future = tasks.tune_baselines(store, tasks=("denoise", "future"), rates=(0.0,),
                                       horizons=(5, 10, 200))
    damped = {k for k, v in with_future["error_models"].items() if "damped_velocity" in v}
    # 200 frames ahead does not fit the validation clip: not tuned (the default is used)
    assert damped == {"future h=5", "future h=10", "future_clean h=5", "future_clean h=10"}
    assert not any("damped_velocity" in v for v in
                   tasks.tune_baselines(store, tasks=("denoise",))["error_models"].values())
    with pytest.raises(ValueError, match="test split"):
        tasks.tune_baselines(store, tasks=("future",), split="test")


# ------------------------------------------------------------------------ in-betweening


def test_canonicalised_window_is_centred_and_faces_plus_x():
    rot, root = constant_velocity_motion(70, seed=3)
    r, t = rot[None], root[None]
    cr, ct = inbetween.canonicalise_windows(r, t, TINY_SKELETON, n_past=10)
    fwd = cr[0, 9, 0] @ np.array([0.0, 1.0, 0.0])
    horiz = fwd[[0, 2]] / np.linalg.norm(fwd[[0, 2]])
    np.testing.assert_allclose(horiz, [1.0, 0.0], atol=1e-6)
    p = ct[0] + TINY_SKELETON.offsets[0]
    np.testing.assert_allclose(p[:, [0, 2]].mean(0), 0.0, atol=1e-9)
    # only the root changes; the motion's shape (distances between frames' root points) is kept
    np.testing.assert_array_equal(cr[0, :, 1:], rot[:, 1:])
    d0 = np.linalg.norm(np.diff(root, axis=0), axis=-1)
    np.testing.assert_allclose(np.linalg.norm(np.diff(ct[0], axis=0), axis=-1), d0, atol=1e-12)


def test_inbetween_interpolation_exact_on_a_slerp_motion_and_schema():
    rot, root = constant_velocity_motion(150, seed=2)   # geodesic per joint + linear root
    train = [constant_velocity_motion(120, seed=s) for s in (5, 6)]
    res = inbetween.inbetween([rot], [root], [a for a, _ in train], [b for _, b in train],
                          TINY_SKELETON, None, lengths=(5, 15, 30))
    assert res["windows"] == 3                          # starts 0, 40, 80 (+65 < 150)
    assert [r["length"] for r in res["rows"]] == [5, 15, 30]
    for r in res["rows"]:
        assert set(r) == {"length", "posebert", "interp", "zero_vel"} and r["posebert"] is None
        assert set(r["interp"]) == {"l2q", "l2p", "npss", "mpjpe", "l2q_aligned", "npss_aligned"}
        assert r["interp"]["l2q"] < 1e-6 and r["interp"]["l2p"] < 1e-6
        assert r["interp"]["npss"] < 1e-6 and r["interp"]["mpjpe"] < 1e-6
        assert r["zero_vel"]["l2p"] > 0.01 and r["zero_vel"]["l2q"] > 0.01


def test_inbetween_baseline_scores_against_a_hand_computation():
    """Identity rotations facing +X, the root moving up and down only (nothing to canonicalise
    but the horizontal centring): every joint's error is the root's height error, so by hand
    L2P = sqrt(J) |dh| / std_y and MPJPE = 1000 |dh| per transition frame, with dh the held
    frame's (zero velocity) or the linear interpolation's height minus the truth; L2Q = 0."""
    n_frames, n_past = 150, 10
    t = np.arange(n_frames, dtype=np.float64)
    h = 0.3 * np.sin(t / 7.0)
    rot = np.broadcast_to(np.eye(3), (n_frames, J, 3, 3)).copy()
    root = np.stack([np.full(n_frames, 0.25), h, np.full(n_frames, -0.5)], 1)
    std = np.full((J, 3), 0.5)
    res = inbetween.inbetween([rot], [root], [], [], TINY_SKELETON, None, lengths=(5, 15),
                              forward_axis=(1.0, 0.0, 0.0), stats=(np.zeros((J, 3)), std))
    starts = (0, 40, 80)
    assert res["windows"] == len(starts)
    for row in res["rows"]:
        n = row["length"]
        last = n_past + n                                 # the target frame
        f = np.arange(n_past, n_past + n)
        dz = np.stack([h[s + n_past - 1] - h[s + f] for s in starts])
        di = np.stack([h[s + n_past - 1] + (f - n_past + 1) / (last - n_past + 1)
                       * (h[s + last] - h[s + n_past - 1]) - h[s + f] for s in starts])
        for name, d in (("zero_vel", dz), ("interp", di)):
            got = row[name]
            assert got["l2p"] == pytest.approx(np.mean(np.sqrt(J) * np.abs(d) / 0.5), rel=1e-9)
            assert got["mpjpe"] == pytest.approx(1000.0 * np.mean(np.abs(d)), rel=1e-9)
            assert got["l2q"] == pytest.approx(0.0, abs=1e-12)


def test_inbetween_posebert_rows_where_the_window_fits():
    rot, root = constant_velocity_motion(100, seed=2)
    train = constant_velocity_motion(120, seed=5)
    # the oracle sees the canonicalised windows: compute them the same way
    w, t = inbetween.lafan_windows([rot], [root], 65, 40)
    cw, _ = inbetween.canonicalise_windows(w, t, TINY_SKELETON)
    model = SequenceModel(oracle_model(cw), 30)         # 10 + 15 + 1 fits, 10 + 30 + 1 does not
    res = inbetween.inbetween([rot], [root], [train[0]], [train[1]], TINY_SKELETON, model,
                          lengths=(5, 15, 30))
    pb = [r["posebert"] for r in res["rows"]]
    assert pb[2] is None and res["not_measurable"] == [30]
    assert pb[0]["l2q"] < 1e-5 and pb[1]["mpjpe"] < 1e-3  # the oracle's rotations are exact


def test_lafan_position_stats_hand_case():
    """Identity rotations (the root already facing +X along forward_axis = +X, so no turn) and a
    root moving up and down only: every window's horizontal centring puts the root joint at
    x = z = 0 and each joint sits at the root's height plus its chain of rest offsets. The
    statistics are then those of h(t) over the frames of the windows (starts 0, 20, 40: each
    + 50 < 100), repeated frames counted each time; constant coordinates get std 1."""
    n = 100
    t = np.arange(n, dtype=np.float64)
    h = 0.3 * np.sin(t / 7.0) + 0.001 * t
    rot = np.broadcast_to(np.eye(3), (n, J, 3, 3)).copy()
    root = np.stack([np.full(n, 0.25), h, np.full(n, -0.5)], 1)
    mean, std = inbetween.lafan_position_stats([rot], [root], TINY_SKELETON,
                                               forward_axis=(1.0, 0.0, 0.0))
    frames = np.concatenate([h[s:s + 50] for s in (0, 20, 40)])
    off = TINY_SKELETON.offsets
    chain = np.array([off[0], off[0] + off[1], off[0] + off[2], off[0] + off[3]])
    ref_mean = np.stack([chain[:, 0] - off[0, 0], chain[:, 1] + frames.mean(),
                         chain[:, 2] - off[0, 2]], 1)
    ref_std = np.ones((J, 3))
    ref_std[:, 1] = frames.std()
    np.testing.assert_allclose(mean, ref_mean, atol=1e-9)
    np.testing.assert_allclose(std, ref_std, atol=1e-9)


# ------------------------------------------------------------------------ MPVPE


def test_mpvpe_on_a_synthetic_smpl_model(tmp_path):
    from posebert_jax.models.body_model import body_model_skeleton, load_body_model
    from posebert_jax.data.synthetic_models import write_synthetic_smpl
    path = write_synthetic_smpl(tmp_path / "smpl.pkl")
    sk = body_model_skeleton(load_body_model(path))
    rng = np.random.default_rng(0)
    seqs = [smooth_motion(rng, 40, 24)[0]]
    res = tasks.mpvpe(seqs, sk, SequenceModel(identity_predict, 16), path)
    assert res["vertices"] == 6890 and set(res) >= {"input", "savgol", "posebert"}
    assert res["posebert"] == pytest.approx(res["input"], rel=1e-3)
    assert res["input"] > 0
    with pytest.raises(ValueError, match="joints"):
        tasks.mpvpe([smooth_motion(rng, 20, J)[0]], TINY_SKELETON, None, path)


# ------------------------------------------------------------------------ report + CLI


def test_run_tasks_and_write_report(tmp_path):
    from posebert_jax.evaluation.reports import write_report
    from posebert_jax.data.store import MotionStore
    store = MotionStore.open(write_tiny_store(tmp_path / "s", lengths=(300, 120, 200, 60)))
    res = tasks.run_tasks(SequenceModel(identity_predict, 48), store, rates=(0.0, 0.5),
                          log=lambda s: None)
    assert {"denoise", "fill", "drop_curve", "future", "future_clean", "inbetween"} <= set(res)
    md = write_report(res, tmp_path / "rep")
    for f in ("report.json", "report.md", "drop_curve.png", "per_frame.png", "future.png",
              "skeleton_strip.png"):
        assert (tmp_path / "rep" / f).stat().st_size > 0
    data = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert [r["rate"] for r in data["drop_curve"]] == [0.0, 0.5]
    assert data["inbetween"][0]["posebert"]["l2p"] > 0
    assert "Frame-drop curve" in md.read_text() and "goals" in data
    with pytest.raises(FileExistsError):
        write_report(res, tmp_path / "rep")


def test_cli_evaluate_writes_a_report_and_refuses_to_overwrite(tmp_path, capsys):
    from posebert_jax.cli import main
    from posebert_jax.data.store import MotionStore
    store = write_tiny_store(tmp_path / "store")
    run = tmp_path / "run"
    assert main(["train", "--config", "tiny", "--workdir", str(run), "--no-progress", "--set",
                 f"data.store={store!r}", "train.steps=4", "train.eval_every=2"]) == 0
    args = ["evaluate", "--workdir", str(run), "--observed", "4", "--horizons", "2", "4", "20"]
    assert main(args + ["--splits", "test", "cross_clip", "--json", str(tmp_path / "r.json")]) == 0
    res = json.loads((tmp_path / "r.json").read_text())
    assert {"test_denoise", "test_fill", "cross_clip_denoise", "cross_clip_fill", "drop_curve",
            "future", "future_clean", "inbetween", "goals"} <= set(res)
    assert all(np.isfinite(res[k]["posebert"]["mpjpe"]) for k in ("test_denoise", "cross_clip_fill"))
    fut = {r["horizon"]: r["posebert"] for r in res["future"]}
    assert fut[2] is not None and fut[20] is None      # window 8: 4 + 20 does not fit
    assert all(r["posebert"] is None for r in res["inbetween"])
    assert (run / "report.md").exists() and (run / "drop_curve.png").exists()
    # the animation a person can watch: both tasks, the skeleton moving frame to frame
    from PIL import Image
    rep = json.loads((run / "report.json").read_text())
    im = Image.open(run / "animation.gif")
    n_test = len(MotionStore.open(store).split_sequences("test"))
    assert n_test >= 1 and im.n_frames == rep["animation"]["frames"] > 1
    assert tuple(rep["animation"]["size"]) == im.size and min(im.size) > 100
    frames = []
    for i in (0, im.n_frames - 1):
        im.seek(i)
        frames.append(np.asarray(im.convert("RGB"), np.int16))
    assert (np.abs(frames[0] - frames[1]).max(-1) > 100).sum() > 20
    assert "![animation](animation.gif)" in (run / "report.md").read_text()
    assert rep["baseline_tuning"]["split"] == "val"          # tuned on validation, scored on test
    capsys.readouterr()
    assert main(args) == 2                              # the report is there: not overwritten
    assert "--force" in capsys.readouterr().err
    assert main(["evaluate", "--workdir", str(run), "--task", "denoise", "--no-report"]) == 0
    assert main(["evaluate", "--workdir", str(tmp_path / "nothing")]) == 2


def test_quick_tasks_fit_the_window_for_the_demo(tmp_path):
    from posebert_jax.data.store import MotionStore
    store = MotionStore.open(write_tiny_store(tmp_path / "s", lengths=(300, 120, 200, 60)))
    res = tasks.quick_tasks(SequenceModel(identity_predict, 16), store)
    assert len(res["drop_curve"]) == 10 and "_plot" not in res
    assert res["future_info"]["observed"] == 8
    assert [r["horizon"] for r in res["future"]] == [1, 5, 8]
    assert all(r["posebert"] is not None for r in res["future"] + res["future_clean"])
    ib = {r["length"]: r["posebert"] for r in res["inbetween"]}
    assert ib[5] is not None and ib[15] is None and ib[30] is None  # 10 + 5 + 1 = 16 fits
    json.dumps(res)  # JSON-ready as it is


def test_mpjpe_only_summary_equals_the_full_one(motion):
    seqs, roots = motion
    task = TaskSpec("f", noise_std=0.05, drop_fraction=0.4)
    full = evaluate_sequences(seqs, TINY_SKELETON, task, methods=("input", "slerp"))
    fast = evaluate_sequences(seqs, TINY_SKELETON, task, methods=("input", "slerp"),
                              full_metrics=False)
    for m in ("input", "slerp"):
        assert set(fast[m]) == {"mpjpe", "frames", "mpjpe_missing", "frames_missing"}
        for k in ("mpjpe", "mpjpe_missing"):
            assert fast[m][k] == pytest.approx(full[m][k], rel=1e-9)


def test_a_compared_model_becomes_a_column_of_every_table_and_plot(tmp_path):
    """merge_compared: a second model's numbers sit beside PoseBERT's in every task, equal to
    what it scores alone (same draws); other draws or rows are an error; the report shows it."""
    from posebert_jax.evaluation.reports import markdown, write_report
    from posebert_jax.data.store import MotionStore
    store = MotionStore.open(write_tiny_store(tmp_path / "s", lengths=(300, 120, 200, 60)))

    def half_way(inputs, mask):  # a different 'model': the input pulled half-way to the identity
        out = identity_predict(inputs, mask)["sixd"]
        eye = jnp.tile(jnp.asarray([1.0, 0, 0, 0, 1, 0]), out.shape[-1] // 6)
        six = 0.5 * (out + eye)
        return {"rotmats": jnp.asarray(sixd_to_rotmat(np.asarray(six).reshape(*six.shape[:2], -1, 6))),
                "sixd": six}

    kw = dict(rates=(0.0, 0.5), log=lambda s: None, tasks=("denoise", "drop", "future", "inbetween"))
    main = tasks.run_tasks(SequenceModel(identity_predict, 48), store, **kw)
    other = tasks.run_tasks(SequenceModel(half_way, 48), store, **kw)
    alone = json.loads(json.dumps({k: v for k, v in other.items() if k != "_plot"}))
    tasks.merge_compared(main, other, "halfway", source="runs/h")
    for key, ref in (("drop_curve", "rate"), ("future", "horizon"), ("inbetween", "length")):
        for r, o in zip(main[key], alone[key]):
            assert r[ref] == o[ref]
            assert r["halfway"] == o["posebert"] and r["halfway"] != r["posebert"]
    assert main["denoise"]["halfway"] == alone["denoise"]["posebert"]
    assert main["drop_curve"][1]["gain"]["halfway"] == alone["drop_curve"][1]["gain"]["posebert"]
    assert "halfway" in main["_plot"]["per_frame"]["mpjpe"]
    md = markdown({k: v for k, v in main.items() if k != "_plot"})
    assert md.count("halfway") >= 5 and "halfway = runs/h" in md   # every table + the header
    write_report(main, tmp_path / "rep")
    data = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert data["compared"][0]["label"] == "halfway"
    # misuse: a reserved or repeated label, other draws (another split)
    with pytest.raises(ValueError, match="reserved|none of"):
        tasks.merge_compared(main, other, "slerp")
    with pytest.raises(ValueError, match="twice"):
        tasks.merge_compared(main, other, "halfway")
    import copy
    other_draws = copy.deepcopy(other)
    other_draws["inbetween"][1]["interp"]["l2p"] *= 1.01      # same rows, another baseline value
    with pytest.raises(ValueError, match="interp baseline at length 15"):
        tasks.merge_compared(main, other_draws, "drawn")
    assert "drawn" not in main["drop_curve"][0]                # refused: nothing merged
    elsewhere = tasks.run_tasks(SequenceModel(half_way, 48), store, split="cross_clip",
                                **{**kw, "tasks": ("denoise", "drop")})
    with pytest.raises(ValueError, match="same store and split"):
        tasks.merge_compared(main, elsewhere, "cross")


def test_cli_evaluate_compares_a_bigru_run(tmp_path):
    from posebert_jax.cli import main
    store = write_tiny_store(tmp_path / "store")
    runs = {}
    for name, extra in (("pb", []), ("gru", ["model.arch='bigru'"])):
        runs[name] = tmp_path / name
        assert main(["train", "--config", "tiny", "--workdir", str(runs[name]), "--no-progress",
                     "--set", f"data.store={store!r}", "train.steps=2", "train.eval_every=2",
                     *extra]) == 0
    out = tmp_path / "r.json"
    assert main(["evaluate", "--workdir", str(runs["pb"]), "--compare", str(runs["gru"]),
                 "--task", "denoise", "drop", "--splits", "test", "cross_clip",
                 "--json", str(out), "--no-report"]) == 0
    res = json.loads(out.read_text())
    assert res["compared"][0]["label"] == "bigru"
    assert all("bigru" in r for r in res["drop_curve"])
    assert np.isfinite(res["cross_clip_denoise"]["bigru"]["mpjpe"])
    assert res["cross_clip_denoise"]["bigru"] != res["cross_clip_denoise"]["posebert"]
    assert main(["evaluate", "--workdir", str(runs["pb"]), "--compare", str(tmp_path / "none"),
                 "--no-report"]) == 2
