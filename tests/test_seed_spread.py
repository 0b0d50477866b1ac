"""benchmarks/seed_spread.py and refine_robustness.py: the compared model trained on the same
recipe, per-seed results aggregated with the win rule, tuned baselines in the tables."""
import importlib.util
import json
from pathlib import Path

import pytest
from motion_fixtures import write_tiny_store

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


seed_spread = _load("seed_spread")


@pytest.mark.parametrize("config", ["tiny", "lafan_long"])
def test_the_compared_model_gets_the_same_recipe(config):
    cfgs = seed_spread.recipe_configs(config, ["optim.lr=5e-4"], 2, steps=None, compare="bigru")
    pb, gru = cfgs["posebert"], cfgs["bigru"]
    assert seed_spread.recipe_difference(pb, gru) == {"model.arch": ("posebert", "bigru")}
    assert gru.train.seed == pb.train.seed == 2 and gru.optim.lr == 5e-4
    if config == "lafan_long":   # the README's column: 9,000 steps with the extrapolation, both
        assert gru.train.steps == pb.train.steps == 9000
        assert gru.model.extrapolate == pb.model.extrapolate == 0.8
    assert seed_spread.recipe_difference(pb, pb) == {}


def test_rows_of_every_task_gathered_over_seeds_and_judged(tmp_path):
    def result(pb, gru):
        return {"denoise": {"input": {"mpjpe": 48.6}, "savgol": {"mpjpe": 24.0}, "posebert": {"mpjpe": pb},
                            "bigru": {"mpjpe": gru}},
                "future": [{"horizon": 5, "no_velocity": 100.0, "velocity": 90.0, "posebert": pb + 60,
                            "bigru": gru + 60}],
                "inbetween": [{"length": 15, "interp": {"l2p": 2.37}, "posebert": {"l2p": 2.2},
                               "bigru": {"l2p": 2.3}}]}
    rows = seed_spread.task_rows([result(21.0, 21.5), result(22.0, 21.2), result(21.5, 23.0)],
                                 compare="bigru")
    assert rows["denoise"]["posebert"] == [21.0, 22.0, 21.5]
    assert rows["future noisy h=5"]["bigru"] == [81.5, 81.2, 83.0]
    assert rows["in-betweening L2P 15"]["interp"] == [2.37] * 3
    md = seed_spread.write_spread(tmp_path, "t", rows, ["header line"], models=("posebert", "bigru"))
    den = next(line for line in md.splitlines() if line.startswith("| denoise |"))
    assert "21.5 (21.0-22.0)" in den and "within spread" in den      # PoseBERT vs bi-GRU: 0.4 < 1.8
    fut = next(line for line in md.splitlines() if line.startswith("| future noisy h=5 |"))
    cells = [c.strip() for c in fut.strip("|").split("|")]
    assert cells[-2].startswith("within spread")       # best of all: PoseBERT vs bi-GRU, 0.4 < 1.8
    assert cells[-1].startswith("PoseBERT by 8.50")    # against the best baseline (const. velocity 90)
    assert "|  |" not in fut                           # a table per set of methods: no empty cells
    data = json.loads((tmp_path / "spread.json").read_text())
    assert data["rows"]["denoise"]["verdict"]["win"] is False
    assert data["rows"]["denoise"]["methods"]["posebert"]["spread"] == pytest.approx(1.0)


def test_sweep_rows_take_done_points_only():
    seed0 = [{"label": "depth 2", "status": "done", "denoise_mpjpe": 20.0, "fill_mpjpe": 10.0,
              "fill_missing_mpjpe": 30.0},
             {"label": "depth 4", "status": "failed or running"}]
    seed1 = [{"label": "depth 2", "status": "done", "denoise_mpjpe": 21.0, "fill_mpjpe": 11.0,
              "fill_missing_mpjpe": 31.0},
             {"label": "depth 4", "status": "done", "denoise_mpjpe": 19.0, "fill_mpjpe": 9.0,
              "fill_missing_mpjpe": 29.0}]
    rows = seed_spread.sweep_rows([seed0, seed1])
    assert rows["denoise"] == {"depth 2": [20.0, 21.0], "depth 4": [None, 19.0]}


def test_seeds_flag_defaults_to_three():
    p = seed_spread.build_parser()
    for argv in (["demo", "--out", "x"], ["tasks", "--out", "x"], ["sweep", "s.py"]):
        assert p.parse_args(argv).seeds == 3
    assert p.parse_args(["tasks", "--out", "x"]).split == "val"
    rr = _load("refine_robustness").build_parser()
    a = rr.parse_args([])
    assert (a.seeds, a.split, a.tune_split, a.model) == (3, "val", "val", None)


def test_tasks_trains_both_models_on_one_recipe_per_seed_and_writes_the_spread(tmp_path):
    """Two seeds of a tiny recipe and its bi-GRU: the saved configs differ in the arch only,
    every seed is scored on validation with tuned baselines, the table has every task."""
    store = write_tiny_store(tmp_path / "store", lengths=(300, 150, 200, 60))
    out = tmp_path / "out"
    assert seed_spread.main(["tasks", "--out", str(out), "--seeds", "2", "--config", "tiny",
                             "--steps", "2", "--set", f"data.store={store!r}",
                             "train.eval_every=2"]) == 0
    for k in (0, 1):
        pb = json.loads((out / f"seed{k}" / "posebert" / "config.json").read_text())
        gru = json.loads((out / f"seed{k}" / "bigru" / "config.json").read_text())
        assert pb["train"] == gru["train"] and pb["mask"] == gru["mask"] and pb["data"] == gru["data"]
        assert pb["train"]["seed"] == k and pb["train"]["steps"] == 2
        assert {k2 for k2 in pb["model"] if pb["model"][k2] != gru["model"][k2]} == {"arch"}
        res = json.loads((out / f"seed{k}" / "tasks_val.json").read_text())
        assert res["split"] == "val" and res["baseline_tuning"]["split"] == "val"
        assert res["compared"][0]["label"] == "bigru"
    md = (out / "spread.md").read_text()
    assert "only in ['model.arch']" in md
    for row in ("| denoise |", "| fill |", "| drop 50% |", "| future noisy h=5 |"):
        assert any(line.startswith(row) for line in md.splitlines()), row


def test_refine_robustness_tunes_sg_on_validation_and_spreads_over_models(tmp_path, capsys):
    from posebert_jax.cli import main
    store = write_tiny_store(tmp_path / "store", lengths=(300, 150, 200, 60))
    runs = []
    for k in (0, 1):
        runs.append(str(tmp_path / f"run{k}"))
        assert main(["train", "--config", "tiny", "--workdir", runs[-1], "--no-progress", "--set",
                     f"data.store={store!r}", "train.steps=2", "train.eval_every=2",
                     f"train.seed={k}"]) == 0
    rr = _load("refine_robustness")
    capsys.readouterr()
    rr.main(["--model", *runs, "--only", "gauss 0.05", "--draws", "1",
             "--json", str(tmp_path / "r.json")])
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["split"] == "val" and res["tuning"]["split"] == "val"
    tuned = res["tuning"]["error_models"]["gauss 0.05"]
    assert tuned["savgol"]["trials"] == tuned["slerp_savgol"]["trials"] == 20
    assert len(res["per_model"]) == 2
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("| gauss 0.05 |"))
    sg = tuple(tuned["savgol"]["params"].values())
    assert f"| {sg} |" in line
    vals = [m["gauss 0.05"]["model/all"] for m in res["per_model"]]
    assert f"({min(vals):.1f}-{max(vals):.1f})" in line       # the model column spreads over seeds
    with pytest.raises(ValueError, match="not the test split"):
        rr.main(["--model", runs[0], "--only", "gauss 0.05", "--tune-split", "test"])


def test_demo_rows_read_each_seeds_report():
    def rep(pb):
        return {k: {m: {"mpjpe": v, "mpjpe_missing": 2 * v} for m, v in
                    (("input", 48.6), ("slerp", 48.6), ("savgol", 20.0), ("median", 22.0), ("posebert", pb))}
                for k in ("denoise", "fill", "cross_clip_denoise", "cross_clip_fill")}
    rows = seed_spread.demo_rows([rep(19.0), rep(21.0)])
    assert rows["denoise"]["posebert"] == [19.0, 21.0]
    assert rows["fill (missing frames)"]["savgol"] == [40.0, 40.0]


def test_sweep_runs_each_seed_with_its_train_seed(tmp_path, monkeypatch):
    """The sweep of every seed gets its own folder and train.seed (the CLI and the results
    reader replaced: the sweep machinery has its own tests)."""
    import posebert_jax.cli
    import posebert_jax.sweeps.aggregate as aggregate
    study = tmp_path / "tiny_study.py"
    study.write_text('BASE = "tiny"\nSPLIT = "val"\n'
                     'def get_sweep():\n    return [{"model.depth": 1}, {"model.depth": 2}]\n')
    calls = []
    monkeypatch.setattr(posebert_jax.cli, "main", lambda argv: calls.append(argv) or 0)

    def results(st, d):
        k = int(Path(d).name[len("seed"):])
        return [{"label": st.label(p), "status": "done", "denoise_mpjpe": 20.0 + p["model.depth"] + k,
                 "fill_mpjpe": 10.0, "fill_missing_mpjpe": 30.0} for p in st.points]
    monkeypatch.setattr(aggregate, "collect_results", results)
    out = tmp_path / "seeds"
    assert seed_spread.main(["sweep", str(study), "--out", str(out), "--seeds", "2", "--jobs", "2",
                             "--set", "optim.lr=1e-3"]) == 0
    assert len(calls) == 2
    for k, argv in enumerate(calls):
        assert argv[:2] == ["sweep", str(study)]
        assert argv[argv.index("--out") + 1] == str(out / f"seed{k}")
        sets = argv[argv.index("--set") + 1:]
        assert sets == ["optim.lr=1e-3", f"train.seed={k}"] and "--jobs" in argv
    data = json.loads((out / "spread.json").read_text())
    assert data["rows"]["denoise"]["methods"]["depth=1"]["values"] == [21.0, 22.0]
    assert data["rows"]["denoise"]["verdict"]["win"] is False        # 1.0 <= spread 1.0
    study.write_text('BASE = "tiny"\nAXES = {"train.seed": [0, 1]}\n')
    with pytest.raises(SystemExit, match="train.seed"):
        seed_spread.main(["sweep", str(study), "--out", str(out / "x")])


def test_sweep_only_runs_and_tabulates_the_named_points(tmp_path, monkeypatch):
    import posebert_jax.cli
    import posebert_jax.sweeps.aggregate as aggregate
    study = tmp_path / "tiny_study.py"
    study.write_text('BASE = "tiny"\nSPLIT = "val"\n'
                     'def get_sweep():\n    return [{"model.depth": 1}, {"model.depth": 2}, '
                     '{"model.depth": 3}]\n')
    calls = []
    monkeypatch.setattr(posebert_jax.cli, "main", lambda argv: calls.append(argv) or 0)
    monkeypatch.setattr(aggregate, "collect_results", lambda st, d: [
        {"label": st.label(p), "status": "done" if p["model.depth"] < 3 else "missing",
         "denoise_mpjpe": 20.0, "fill_mpjpe": 10.0, "fill_missing_mpjpe": 30.0} for p in st.points])
    out = tmp_path / "seeds"
    assert seed_spread.main(["sweep", str(study), "--out", str(out), "--seeds", "1",
                             "--only", "depth=1", "depth=2"]) == 0
    argv = calls[0]
    assert argv[argv.index("--only") + 1:argv.index("--set")] == ["depth=1", "depth=2"]
    data = json.loads((out / "spread.json").read_text())
    assert set(data["rows"]["denoise"]["methods"]) == {"depth=1", "depth=2"}
    assert "Points not run (--only): depth=3." in (out / "spread.md").read_text()


def test_demo_seeds_pass_each_seed_and_reuse_finished_ones(tmp_path, monkeypatch):
    import posebert_jax.demo as demo
    calls = []

    def fake(out, overrides=(), **kw):
        calls.append((Path(out).name, list(overrides), kw))
        Path(out).mkdir(parents=True)
        k = int(Path(out).name[len("seed"):])
        rep = {key: {m: {"mpjpe": 20.0 + k, "mpjpe_missing": 30.0} for m in seed_spread.TASK_METHODS}
               for key in ("denoise", "fill", "cross_clip_denoise", "cross_clip_fill")}
        rep["training"] = {"main": {"steps": 100 + k}}
        (Path(out) / "report.json").write_text(json.dumps(rep))
    monkeypatch.setattr(demo, "run_demo", fake)
    out = tmp_path / "d"
    seed_spread.main(["demo", "--out", str(out), "--seeds", "2", "--steps", "50"])
    assert [c[0] for c in calls] == ["seed0", "seed1"]
    assert calls[1][1] == ["train.seed=1", "train.steps=50"] and calls[1][2] == {"minutes": None}
    seed_spread.main(["demo", "--out", str(out), "--seeds", "3"])    # seeds 0, 1 reused
    assert [c[0] for c in calls] == ["seed0", "seed1", "seed2"] and calls[2][2] == {}
    md = (out / "spread.md").read_text()
    assert "steps per seed: [100, 101, 102]" in md and "21.0 (20.0-22.0)" in md


def test_damping_lines_give_each_seeds_tuned_damping():
    lines = seed_spread.damping_lines([
        {"future_info": {"damping": {"5": 0.9, "10": 0.85}}, "future_clean_info": {"damping": {"5": 1.0}}},
        {"future_info": {"damping": {"5": 0.95, "10": 0.8}}}])
    assert lines[0].endswith("per seed: h=5: 0.9, h=10: 0.85; h=5: 0.95, h=10: 0.8")
    assert "(clean;" in lines[1] and lines[1].endswith("h=5: 1.0; not recorded")
    assert seed_spread.damping_lines([{}]) == []


def test_points_scores_trained_points_side_by_side_over_seeds(tmp_path):
    """Two points of a study trained per seed (as `sweep` lays them out): each seed's main point
    with the other beside it on the study's split, baselines tuned on validation, one table."""
    from posebert_jax.cli import main
    from posebert_jax.sweeps.studies import point_name
    store = write_tiny_store(tmp_path / "store", lengths=(300, 150, 200, 60))
    study = tmp_path / "tiny_study.py"
    study.write_text('BASE = "tiny"\nSPLIT = "val"\n'
                     'def get_sweep():\n    return [{}, {"model.depth": 1}]\n')
    out = tmp_path / "seeds"
    for k in (0, 1):
        for point in ({}, {"model.depth": 1}):
            assert main(["train", "--config", "tiny", "--workdir",
                         str(out / f"seed{k}" / point_name(point)), "--no-progress", "--set",
                         f"data.store={store!r}", "train.steps=2", "train.eval_every=2",
                         "data.window=24", f"train.seed={k}",   # 15 observed + h = 5 fit
                         *[f"{a}={b}" for a, b in point.items()]]) == 0
    argv = ["points", str(study), "--out", str(out), "--seeds", "2", "--main", "base",
            "--compare", "shallow=model.depth=1", "--task", "future"]
    assert seed_spread.main(argv) == 0
    per_seed = []
    for k in (0, 1):
        res = json.loads((out / f"seed{k}" / "tasks_shallow.json").read_text())
        assert res["split"] == "val" and res["baseline_tuning"]["split"] == "val"
        assert res["compared"][0]["label"] == "shallow"
        assert "denoise" not in res and res["future"]
        per_seed.append(res["future"][0])
    data = json.loads((out / "points_shallow.json").read_text())
    h = per_seed[0]["horizon"]
    row = data["rows"][f"future noisy h={h}"]["methods"]
    assert row["posebert"]["values"] == pytest.approx([r["posebert"] for r in per_seed])
    assert row["shallow"]["values"] == pytest.approx([r["shallow"] for r in per_seed])
    assert "denoise" not in data["rows"]                   # tasks not run leave no empty rows
    assert "'base'" in (out / "points_shallow.md").read_text()
    with pytest.raises(SystemExit, match="no point named 'deep'"):
        seed_spread.main(argv[:-4] + ["--compare", "x=deep"])
    with pytest.raises(SystemExit, match="not trained"):
        seed_spread.main(argv[:2] + ["--out", str(tmp_path / "empty")] + argv[4:])
