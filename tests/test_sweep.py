"""posebert_jax.sweeps: point names, study loading, commands, run / skip / resume / failure
isolation, vmapped groups, the Optuna search, aggregation tables, the k-phase evaluation of
frame-step models, and the keys the ablations add (data.frame_step, model.pos_encoding='none')."""
import csv
import json
import re
import shlex
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from motion_fixtures import write_tiny_store

from posebert_jax import sweeps
from posebert_jax.sweeps import results, studies
from posebert_jax.config.loading import apply_overrides, load_config, to_dict

EXPERIMENTS = sorted((Path(__file__).parent.parent / "experiments").glob("*.py"))


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    return write_tiny_store(tmp_path_factory.mktemp("store") / "tiny")


def _write_study(path: Path, store: str, points: list[dict], fixed: dict | None = None) -> Path:
    fixed = {"data.store": store, "train.steps": 6, "train.eval_every": 3, "train.log_every": 3,
             "ckpt.every": 3, **(fixed or {})}
    path.write_text(textwrap.dedent(f"""
        '''A test study.'''
        BASE = "tiny"
        FIXED = {fixed!r}
        def get_sweep():
            return {points!r}
        PAPER = {{"depth=1": {{"3DPW": 54.5}}}}
    """))
    return path


# ------------------------------------------------------------------------------- naming
def test_point_names_are_stable_readable_and_order_independent():
    assert sweeps.point_name({}) == "base"
    assert sweeps.point_name({"model.depth": 2}) == "model.depth=2"
    a = sweeps.point_name({"model.depth": 2, "mask.noise": False, "optim.lr": 0.0003})
    b = sweeps.point_name({"optim.lr": 0.0003, "mask.noise": False, "model.depth": 2})
    assert a == b == "mask.noise=False,model.depth=2,optim.lr=0.0003"


def test_point_names_are_unique_and_filesystem_safe():
    values = [0, 1, 1.0, "1", True, False, None, "none", "None", 0.1, 0.10000000000000002, "sine",
              "a b", "x/y", "x_y", (1, 2), [1, 2], "", 1e-4, -3, "-3", "a" * 100, "a" * 101]
    points = [{}] + [{"k.v": v} for v in values] + [{"k.v": v, "k.w": 1} for v in values]
    names = [sweeps.point_name(p) for p in points]
    assert len(set(names)) == len(points)
    for n in names:
        assert re.fullmatch(r"[A-Za-z0-9._+\-=,@]+", n) and len(n) <= 80, n
    # a name without a hash reads back to its overrides exactly (through --set's parser)
    for p, n in zip(points, names):
        if "@" not in n and p:
            back = {}
            for item in n.split(","):
                k, _, text = item.partition("=")
                back[k] = studies._parse_value(text)
            assert back == p and all(type(back[k]) is type(p[k]) for k in p)


def test_override_strings_parse_back_to_the_values():
    point = {"model.pos_encoding": "none", "model.init_fill": "linear", "optim.lr": 3e-4,
             "mask.noise": False, "data.window": 8, "data.clips": ("a.bvh", "b c.bvh")}
    for item, (k, v) in zip(sweeps.override_strings(point), point.items()):
        key, _, text = item.partition("=")
        assert key == k and studies._parse_value(text) == v
    assert "model.init_fill=linear" in sweeps.override_strings(point)  # bare words stay bare


# ------------------------------------------------------------------------------- studies
@pytest.mark.parametrize("path", EXPERIMENTS, ids=lambda p: p.stem)
def test_every_study_expands_to_valid_train_commands(path, tmp_path):
    study = sweeps.load_study(path)
    assert study.doc and (study.points or study.search)
    if study.search:  # a search space: every corner of it must be a valid config
        for pick in (0, -1):
            point = {k: (v[1][pick] if v[0] == "cat" else v[1 + (pick != 0)]) for k, v in study.search.items()}
            apply_overrides(load_config(study.base), sweeps.point_overrides(study, point))
    cmds = [sweeps.train_command(study, p, tmp_path / sweeps.point_name(p)) for p in study.points]
    assert len(set(cmds)) == len(cmds)
    base = load_config(study.base)
    resolved = {}
    for p, cmd in zip(study.points, cmds):
        argv = shlex.split(cmd)
        assert argv[:2] == ["posebert-jax", "train"] and argv[argv.index("--config") + 1] == study.base
        sets = argv[argv.index("--set") + 1:] if "--set" in argv else []
        cfg = to_dict(apply_overrides(base, sets))  # every point resolves to a valid config
        for k, v in p.items():
            section, key = k.split(".")
            want = list(v) if isinstance(v, tuple) else v
            assert cfg[section][key] == want, (k, cfg[section][key], v)
        resolved.setdefault(json.dumps(cfg, sort_keys=True, default=str), []).append(study.label(p))
    # two points that train the same config measure nothing (e.g. a lever the base config
    # already has on, so "adding" it changes nothing)
    assert not [same for same in resolved.values() if len(same) > 1], \
        [same for same in resolved.values() if len(same) > 1]
    labels = [study.label(p) for p in study.points]
    assert len(set(labels)) == len(labels)
    assert set(study.paper) <= set(labels)  # the paper's rows name real points


def test_cli_print_commands_one_line_per_point(store_path, tmp_path, capsys):
    from posebert_jax.cli import main
    pts = [{"model.depth": 1}, {"model.depth": 2}, {"optim.lr": 0.01}]
    study = _write_study(tmp_path / "s.py", store_path, pts)
    assert main(["sweep", str(study), "--print-commands", "--out", str(tmp_path / "o"),
                 "--steps", "9"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3
    for p, line in zip(pts, lines):
        argv = shlex.split(line)
        assert argv[argv.index("--workdir") + 1] == str(tmp_path / "o" / sweeps.point_name(p))
        assert "train.steps=9" in argv and sweeps.override_strings(p)[0] in argv


def test_bad_study_is_a_clear_error(tmp_path):
    from posebert_jax.cli import main
    bad = tmp_path / "bad.py"
    bad.write_text("def get_sweep():\n    return [{'model.depth': 1}, {'model.depth': 1}]\n")
    with pytest.raises(sweeps.StudyError, match="repeated"):
        sweeps.load_study(bad)
    typo = _write_study(tmp_path / "typo.py", "x", [{"model.dpth": 1}])
    assert main(["sweep", str(typo), "--print-commands"]) == 2  # unknown key, before any work


# ---------------------------------------------------------------------- running points
FAST_ENV = {"JAX_PLATFORMS": "cpu", "JAX_DISABLE_MOST_OPTIMIZATIONS": "1"}


def test_run_skip_resume_and_a_failing_point(store_path, tmp_path):
    from posebert_jax.training.train import train_and_evaluate
    good, other, failing = {"model.depth": 1}, {"optim.lr": 0.002}, {"data.train_split": "nosuch"}
    study = sweeps.load_study(_write_study(tmp_path / "s.py", store_path, [good, other, failing]))
    out = tmp_path / "out"
    # `other` was interrupted at step 3 of 6 (as if killed): the sweep must resume it
    cfg = apply_overrides(load_config("tiny"), sweeps.point_overrides(study, other) + ["train.steps=3"])
    train_and_evaluate(cfg, out / sweeps.point_name(other), progress=False)

    st = {s.name: s for s in sweeps.run_study(study, out, jobs=2, progress=False, env=FAST_ENV)}
    assert st[sweeps.point_name(good)].status == "done"
    assert st[sweeps.point_name(other)].status == "done"
    bad = st[sweeps.point_name(failing)]
    assert bad.status == "failed" and "nosuch" in Path(bad.workdir / sweeps.LOG_FILE).read_text()
    log = (out / sweeps.point_name(other) / sweeps.LOG_FILE).read_text()
    assert "at step 3" in log  # resumed, not restarted
    res = json.loads((out / sweeps.point_name(other) / sweeps.RESULT_FILE).read_text())
    assert res["steps"] == 6 and res["scores"]["val_fill"]["posebert"]["mpjpe"] > 0

    mtime = (out / sweeps.point_name(good) / sweeps.RESULT_FILE).stat().st_mtime
    again = {s.name: s.status for s in sweeps.run_study(study, out, jobs=1, progress=False,
                                                       env=FAST_ENV, only=[sweeps.point_name(good)])}
    assert again == {sweeps.point_name(good): "skipped"}
    assert (out / sweeps.point_name(good) / sweeps.RESULT_FILE).stat().st_mtime == mtime

    rows = sweeps.collect_results(study, out)
    assert [r["status"] for r in rows] == ["done", "done", "failed or running"]
    assert rows[0]["steps"] == 6 and rows[0]["denoise_mpjpe"] > 0


# --------------------------------------------------------------------------- aggregation
def _fake_result(wd: Path, point: dict, den: float, fill: float, val: float):
    wd.mkdir(parents=True)
    scores = {"val_denoise": {"input": {"mpjpe": 48.6}, "savgol": {"mpjpe": 24.9},
                               "posebert": {"mpjpe": den, "pa_mpjpe": den / 2, "accel": 1.5}},
              "val_fill": {"input": {"mpjpe": 11.7}, "savgol": {"mpjpe": 12.4},
                            "posebert": {"mpjpe": fill, "mpjpe_missing": 2 * fill, "accel": 0.5}}}
    (wd / sweeps.RESULT_FILE).write_text(json.dumps(
        {"point": point, "steps": 1000, "best_step": 800, "best_val_loss": val,
         "ms_per_step": 70.0, "wall_seconds": 95.0, "scores": scores}))


def test_aggregation_table_csv_and_plot_from_finished_dirs(tmp_path):
    pts = [{"model.depth": d} for d in (1, 2, 4, 8)]
    study = sweeps.load_study(_write_study(tmp_path / "s.py", "x", pts))
    study.label_fn = lambda p: f"depth={p['model.depth']}"
    out = tmp_path / "out"
    for p, (den, fill) in zip(pts[:3], [(31.0, 14.0), (29.5, 13.25), (28.0, 12.5)]):
        _fake_result(out / sweeps.point_name(p), p, den, fill, val=den / 10)
    rows = sweeps.collect_results(study, out)
    paths = sweeps.write_tables(study, rows, out)
    md = paths["markdown"].read_text().splitlines()
    table = [line for line in md if line.startswith("| depth=")]
    assert table[0].split(" | ")[:7] == ["| depth=1", "1000", "3.1000", "31.0", "1.50", "14.0", "28.0"]
    assert table[0].rstrip(" |").endswith("54.5")  # the paper's column next to ours
    assert table[3].split(" | ")[1] == "missing"
    assert any("input denoise 48.6 / fill 11.7" in line for line in md)
    with paths["csv"].open() as f:
        got = list(csv.DictReader(f))
    assert [float(r["fill_mpjpe"]) for r in got[:3]] == [14.0, 13.25, 12.5]
    assert got[3]["status"] == "missing" and got[3]["fill_mpjpe"] == ""
    assert study.swept_axis() == "model.depth"
    if "plot" in paths:
        assert paths["plot"].stat().st_size > 1000


def test_trained_to_the_end_reads_steps_and_stops(tmp_path):
    wd = tmp_path / "run"
    (wd / "checkpoints" / "40").mkdir(parents=True)
    (wd / "config.json").write_text(json.dumps({"train": {"steps": 50}}))
    assert not sweeps.trained_to_the_end(wd)
    (wd / "checkpoints" / "40" / "run.json").write_text(json.dumps({"loop": {"stopped": "time limit 5s"}}))
    assert sweeps.trained_to_the_end(wd)
    (wd / "checkpoints" / "40" / "run.json").unlink()
    (wd / "checkpoints" / "50").mkdir()
    assert sweeps.trained_to_the_end(wd)
    assert not sweeps.trained_to_the_end(tmp_path / "nothing")


# --------------------------------------------------------------- frame step, no PE
def test_dilated_predict_runs_each_phase_as_its_own_sequence():
    rng = np.random.default_rng(0)
    B, T, k, D = 2, 4, 3, 5
    x = rng.normal(size=(B, T * k, D)).astype(np.float32)
    m = (rng.random((B, T * k)) > 0.3).astype(np.float32)

    def predict(inp, mask):  # order-dependent along time, so a wrong interleave shows
        c = jnp.cumsum(inp * mask[..., None], axis=1)
        return {"sixd": c, "rotmats": c[..., None], "scalar": jnp.sum(c, axis=(1, 2))}

    out = results._dilated_predict(predict, k)(jnp.asarray(x), jnp.asarray(m))
    want = np.zeros_like(x)
    for b in range(B):
        for phase in range(k):
            want[b, phase::k] = np.cumsum(x[b, phase::k] * m[b, phase::k, None], axis=0)
    np.testing.assert_allclose(np.asarray(out["sixd"]), want, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out["rotmats"])[..., 0], want, rtol=1e-6)
    assert "scalar" not in out


def test_frame_step_feeds_every_kth_frame(store_path):
    from posebert_jax.data import pipeline as data_lib
    from posebert_jax.maths.np_rotations import sixd_to_rotmat
    from posebert_jax.data.store import MotionStore
    store = MotionStore.open(store_path)
    cfg = apply_overrides(load_config("tiny"), ["data.frame_step=3", "mask.mask=False",
                                                "mask.noise=False", "mask.random_pose=False"])
    ds = data_lib.make_train_dataset(cfg, store, "train", batch_size=4, seed=0, augment=False)
    batch = next(iter(ds))
    seq = store.sequence_rotmats(store.split_sequences("train")[0])
    got = np.asarray(batch["target_rotmats"])
    for w in got:  # each window is 8 frames, 3 apart, of the (single) training sequence
        d = np.abs(seq[:, None] - w[0][None]).sum(axis=(-3, -2, -1))[:, 0]
        s = int(np.argmin(d))
        np.testing.assert_allclose(w, seq[s:s + 3 * 8:3], atol=1e-5)
    del sixd_to_rotmat


def test_no_positional_encoding_makes_the_model_order_blind():
    from posebert_jax.models.posebert import PoseBERT
    base = load_config("tiny").model
    cfg = base.__class__(**{**base.__dict__, "pos_encoding": "none", "dropout": 0.0})
    model = PoseBERT(cfg, rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(1), (2, 8, cfg.input_dim))
    mask = jnp.ones((2, 8)).at[:, 3].set(0.0)
    perm = jnp.array([5, 2, 7, 0, 1, 6, 3, 4])
    a = model(x, mask)["rotmats"]
    b = model(x[:, perm], mask[:, perm])["rotmats"]
    np.testing.assert_allclose(np.asarray(a)[:, perm], np.asarray(b), atol=1e-5)
    learned = PoseBERT(base.__class__(**{**base.__dict__, "dropout": 0.0}), rngs=nnx.Rngs(0))
    a, b = learned(x, mask)["rotmats"], learned(x[:, perm], mask[:, perm])["rotmats"]
    assert not np.allclose(np.asarray(a)[:, perm], np.asarray(b), atol=1e-4)


def test_vmap_groups_split_on_shapes_not_on_seed_or_lr():
    study = sweeps.Study("s", Path("s.py"), "tiny", {"data.store": "x"}, [])
    pts = [{"train.seed": s, "optim.lr": lr} for s in range(3) for lr in (1e-3, 2e-3)]
    pts += [{"model.depth": 1, "train.seed": 0}, {"model.depth": 1, "train.seed": 1},
            {"mask.noise_std": 0.1}]
    groups = sweeps.vmap_groups(study, pts, k=4)
    assert [len(g) for g in groups] == [4, 3, 2]
    assert groups[0] == pts[:4] and groups[1] == pts[4:6] + [pts[8]]
    assert groups[2] == pts[6:8]


def test_vmapped_sweep_writes_lone_run_dirs(store_path, tmp_path):
    pts = [{"train.seed": 0}, {"train.seed": 1, "optim.lr": 0.002}]
    study = sweeps.load_study(_write_study(tmp_path / "s.py", store_path, pts))
    st = sweeps.run_study_vmapped(study, tmp_path / "out", k=2, progress=False, env=FAST_ENV)
    assert [s.status for s in st] == ["done", "done"], [s.error for s in st]
    rows = sweeps.collect_results(study, tmp_path / "out")
    assert all(r["steps"] == 6 and r["fill_mpjpe"] > 0 for r in rows)
    res = json.loads((tmp_path / "out" / sweeps.point_name(pts[1]) / sweeps.RESULT_FILE).read_text())
    assert res["vmapped_members"] == 2
    assert rows[0]["best_val_loss"] != rows[1]["best_val_loss"]


def test_optuna_search_shares_one_study_through_a_journal(store_path, tmp_path):
    optuna = pytest.importorskip("optuna", reason="the search mode needs the optional extra [sweep]")
    path = _write_study(tmp_path / "s.py", store_path, [])
    path.write_text(path.read_text().replace("def get_sweep():", "def _unused():")
                    + "\nSEARCH = {'optim.lr': ('log', 1e-4, 1e-2), 'model.depth': ('int', 1, 2)}\n")
    study = sweeps.load_study(path)
    journal = tmp_path / "j.journal"
    sweeps.search(study, tmp_path / "out", trials=1, storage=str(journal), env=FAST_ENV,
                 progress=False, poll_s=0.2)
    again = sweeps.search(study, tmp_path / "out", trials=1, storage=str(journal), env=FAST_ENV,
                         progress=False, poll_s=0.2)  # a second worker joins the same study
    assert len(again.trials) == 2 and journal.stat().st_size > 0
    done = [t for t in again.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert done and all(t.intermediate_values for t in done)  # the val curve was reported
    for t in done:
        res = json.loads((Path(t.user_attrs["workdir"]) / sweeps.RESULT_FILE).read_text())
        assert t.value == pytest.approx(res["best_val_loss"])


def test_optuna_pruner_kills_a_bad_trial_and_the_runner_reports_it(store_path, tmp_path):
    optuna = pytest.importorskip("optuna", reason="the search mode needs the optional extra [sweep]")
    # a run far too long to finish during the test (time limit as a safety net): only a prune
    # at its first validation (step 3) can end it quickly
    fixed = {"train.steps": 100000, "train.eval_every": 3, "ckpt.every": 1000,
             "train.time_limit_s": 600.0}
    path = _write_study(tmp_path / "s.py", store_path, [], fixed)
    path.write_text(path.read_text().replace("def get_sweep():", "def _unused():")
                    + "\nSEARCH = {'optim.lr': ('log', 1e-4, 1e-2)}\n")
    study = sweeps.load_study(path)
    # every validation loss is > 0: this pruner must prune at the first report
    must_prune = optuna.pruners.ThresholdPruner(upper=0.0)
    ost = sweeps.search(study, tmp_path / "out", trials=1, storage=str(tmp_path / "j.journal"),
                       env=FAST_ENV, progress=False, poll_s=0.2, pruner=must_prune)
    (trial,) = ost.trials
    assert trial.state == optuna.trial.TrialState.PRUNED
    assert trial.user_attrs["pruned_at"] == min(trial.intermediate_values) == 3
    wd = Path(trial.user_attrs["workdir"])
    assert not (wd / sweeps.RESULT_FILE).exists()  # killed, never scored
    steps = [json.loads(l)["step"] for l in (wd / "metrics.jsonl").read_text().splitlines()]
    assert max(steps) < 100000
    summary = sweeps.search_summary(ost)
    assert "trial 0: PRUNED pruned at step 3" in summary and summary.endswith("1 trials: 1 pruned")


def test_a_point_finished_under_another_recipe_is_reported_stale_not_skipped(store_path, tmp_path):
    """A finished point whose saved config differs from what the study now resolves to (here the
    study's noise changed after it ran, as when a preset changes) is reported "stale" with the
    differing key and left untouched; with the same config it is "skipped"."""
    import dataclasses

    from posebert_jax.config.loading import save_config
    from posebert_jax.data.store import MotionStore
    from posebert_jax.data.derived import resolve_model_config
    point = {"model.depth": 1}
    study = sweeps.load_study(_write_study(tmp_path / "s.py", store_path, [point]))
    out = tmp_path / "out"
    wd = out / sweeps.point_name(point)
    cfg = apply_overrides(load_config("tiny"), sweeps.point_overrides(study, point))
    cfg = dataclasses.replace(cfg, model=resolve_model_config(cfg, MotionStore.open(store_path)))
    _fake_result(wd, point, 30.0, 10.0, 4.0)
    save_config(cfg, wd / "config.json")
    before = {p.name: p.read_bytes() for p in wd.iterdir()}
    st = sweeps.run_study(study, out, progress=False)
    assert [(s.status, s.error) for s in st] == [("skipped", "")]
    changed = sweeps.load_study(_write_study(tmp_path / "s2.py", store_path, [point],
                                            fixed={"mask.noise_std": 0.1}))
    st = sweeps.run_study(changed, out, progress=False)
    assert st[0].status == "stale" and "mask.noise_std" in st[0].error and "0.1" in st[0].error
    assert {p.name: p.read_bytes() for p in wd.iterdir()} == before   # nothing rewritten
