"""The README's headline tables over several training seeds: mean, spread (min-max) and the win
rule (`posebert_jax.evaluation.spread`: a win only when the margin exceeds the larger spread).

    python benchmarks/seed_spread.py demo  --out runs/seeds/demo [--seeds 3] [--minutes M | --steps S]
    python benchmarks/seed_spread.py tasks --out runs/seeds/lafan_long [--seeds 3] [--config lafan_long] \
        [--compare bigru] [--split val]
    python benchmarks/seed_spread.py sweep experiments/ablation_depth.py [--seeds 3] [--jobs 2] [--steps N]
    python benchmarks/seed_spread.py points experiments/lafan_long_tasks.py --main base \
        --compare off=model.extrapolate=0.0 [--task future inbetween] [--seeds 3]
    python benchmarks/refine_robustness.py --seeds 3 --train-out runs/seeds/refine   # refine's table

demo:  `posebert-jax demo` once per seed (train.seed = 0..N-1) into OUT/seed<k>/; the table of
       its denoise / fill / cross-clip rows (split: the demo's test split, its final report).
tasks: trains `--config` (and, with --compare, the same recipe with `model.arch=<arch>`: the
       same steps, data, masking, extrapolation and checkpoint pick, only the architecture
       differs) once per seed into OUT/seed<k>/{posebert,<arch>}/, evaluates every task on
       `--split` (validation unless told) with the baselines tuned once on validation, and
       tabulates every row of the README's lafan_long table.
sweep: `posebert-jax sweep STUDY --set train.seed=k --out OUT/seed<k>` per seed (each point on
       the study's SPLIT), then one table of every point's mean and spread.
points: every task (`--task`) for points of a study already trained by `sweep`: per seed, the
       `--main` point's model with each `--compare` point beside it on the study's SPLIT (the
       same windows and draws; baselines tuned once on validation), into
       OUT/seed<k>/tasks_<labels>.json and OUT/points_<labels>.md / .json.
Finished seeds are reused (a run resumes; a seed whose result file exists is not redone). Writes
OUT/spread.md and OUT/spread.json.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

TASK_METHODS = ("input", "slerp", "savgol", "median", "posebert")
NAMES = {"input": "input", "slerp": "slerp", "savgol": "SG (tuned)", "median": "median (tuned)",
         "posebert": "PoseBERT", "no_velocity": "no velocity", "velocity": "const. velocity",
         "damped_velocity": "damped velocity", "interp": "Interpolation", "zero_vel": "Zero-Velocity",
         "slerp+sg": "slerp + SG (tuned)", "model": "model alone", "refine": "refine"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    for name in ("demo", "tasks", "sweep", "points"):
        s = sub.add_parser(name)
        if name in ("sweep", "points"):
            s.add_argument("study", help="a study file, e.g. experiments/ablation_depth.py")
            s.add_argument("--out", default=None, help="default: runs/sweeps/<study>/seeds")
        if name == "sweep":
            s.add_argument("--jobs", type=int, default=1)
            s.add_argument("--only", nargs="+", default=None, metavar="POINT",
                           help="point names or labels to run and tabulate (default: all)")
        if name == "points":
            s.add_argument("--main", required=True, metavar="POINT",
                           help="the point (name, label, or 'base' for {}) in the PoseBERT column")
            s.add_argument("--compare", nargs="+", required=True, metavar="LABEL=POINT",
                           help="points beside it, each as its column LABEL")
            s.add_argument("--task", nargs="+", default=["future", "inbetween"],
                           help="tasks to run (default: %(default)s)")
        if name in ("demo", "tasks"):
            s.add_argument("--out", required=True)
        s.add_argument("--seeds", type=int, default=3, help="training seeds (default: %(default)s)")
        s.add_argument("--steps", type=int, default=None, help="train.steps of every run")
        s.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
        if name == "demo":
            s.add_argument("--minutes", type=float, default=None,
                           help="the demo's training budget (default: the demo's own; ignored with --steps)")
        if name == "tasks":
            s.add_argument("--config", default="lafan_long")
            s.add_argument("--compare", default="bigru", help="an architecture trained on the same "
                           "recipe beside PoseBERT ('' for none; default: %(default)s)")
            s.add_argument("--split", default="val", help="the split every seed is scored on "
                           "(default: %(default)s; test only for the final report)")
    return p


# ------------------------------------------------------------------------------------ recipes


def recipe_configs(config: str, sets, seed: int, *, store: str | None = None, steps=None,
                   compare: str = ""):
    """{"posebert": cfg, <compare>: cfg}: one recipe, the compared model differing in
    `model.arch` only (the same steps, data, masking, extrapolation and checkpoint pick)."""
    from posebert_jax.config.loading import apply_overrides, load_config
    cfg = load_config(config)
    extra = ([f"data.store={store!r}"] if store else []) + list(sets) + [f"train.seed={seed}"] \
        + ([f"train.steps={steps}"] if steps else [])
    cfg = apply_overrides(cfg, extra)
    out = {"posebert": cfg}
    if compare:
        out[compare] = apply_overrides(cfg, [f"model.arch={compare!r}"])
    return out


def recipe_difference(a, b) -> dict:
    """{dotted key: (a's value, b's value)} of two configs' every differing field."""
    from posebert_jax.common.files import flatten
    from posebert_jax.config.loading import to_dict
    fa, fb = flatten(to_dict(a)), flatten(to_dict(b))
    return {k: (fa.get(k), fb.get(k)) for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)}


def recipe_line(cfg) -> str:
    t, m = cfg.train, cfg.model
    return (f"{cfg.name}: {t.steps} steps, batch {t.batch_size}, window {cfg.data.window}, "
            f"model.extrapolate={m.extrapolate}, masking {cfg.mask.mask_lower}-{cfg.mask.mask_upper}, "
            f"checkpoint: best by validation loss every {t.eval_every} steps")


# ------------------------------------------------------------------------------------ rows


def damping_lines(results: list[dict]) -> list[str]:
    """The damped velocity's damping per horizon, tuned on validation for each seed."""
    out = []
    for key, what in (("future", "noisy"), ("future_clean", "clean")):
        per_seed = [(r.get(f"{key}_info") or {}).get("damping") for r in results]
        if any(per_seed):
            out.append(f"damped velocity's damping per horizon ({what}; tuned on validation), per "
                       f"seed: " + "; ".join(", ".join(f"h={h}: {d}" for h, d in (ds or {}).items())
                                              or "not recorded" for ds in per_seed))
    return out


def task_rows(results: list[dict], compare=()) -> dict:
    """The README's lafan_long rows (paths into each seed's `run_tasks` result); `compare`: the
    label (or labels) of the models beside PoseBERT."""
    from posebert_jax.evaluation.spread import gather
    models = ("posebert", *filter(None, [compare] if isinstance(compare, str) else compare))
    paths = {}
    for key in ("denoise", "fill"):
        paths[key] = {m: (key, m, "mpjpe") for m in TASK_METHODS + models[1:]}
    first = results[0]
    for i, r in enumerate(first.get("drop_curve", [])):
        paths[f"drop {r['rate']:.0%}"] = {m: ("drop_curve", i, m) for m in
                                          ("nearest", "slerp", "savgol", "median") + models}
    for key, what in (("future", "noisy"), ("future_clean", "clean")):
        for i, r in enumerate(first.get(key, [])):
            paths[f"future {what} h={r['horizon']}"] = {
                m: (key, i, m) for m in ("no_velocity", "velocity", "damped_velocity") + models}
    for i, r in enumerate(first.get("inbetween", [])):
        paths[f"in-betweening L2P {r['length']}"] = {m: ("inbetween", i, m, "l2p")
                                                     for m in ("zero_vel", "interp") + models}
    return gather(results, paths)


def demo_rows(reports: list[dict]) -> dict:
    from posebert_jax.evaluation.spread import gather
    paths = {key: {m: (key, m, "mpjpe") for m in TASK_METHODS}
             for key in ("denoise", "fill", "cross_clip_denoise", "cross_clip_fill")}
    paths["fill (missing frames)"] = {m: ("fill", m, "mpjpe_missing") for m in TASK_METHODS}
    return gather(reports, paths)


def sweep_rows(per_seed: list[list[dict]]) -> dict:
    """{metric: {point label: [value per seed]}} from `collect_results` of every seed."""
    labels = [r["label"] for r in per_seed[0]]
    out = {}
    for key, what in (("denoise_mpjpe", "denoise"), ("fill_mpjpe", "fill"),
                      ("fill_missing_mpjpe", "fill (missing frames)")):
        out[what] = {lab: [rows[i].get(key) if rows[i].get("status") == "done" else None
                           for rows in per_seed] for i, lab in enumerate(labels)}
    return out


def write_spread(out: Path, title: str, rows: dict, header: list[str], *, first="row",
                 focus: str | None = "posebert", models=("posebert",), stem: str = "spread") -> str:
    """OUT/<stem>.md (a table per run of rows with the same methods; with `focus`, a column of
    it against the best baseline: every method but the trained `models`) and OUT/<stem>.json."""
    from posebert_jax.common.files import atomic_write, write_json
    from posebert_jax.evaluation.spread import spread_table, summarise, verdict
    groups: list[tuple[list, dict]] = []
    for label, row in rows.items():
        methods = list(row)
        if not groups or groups[-1][0] != methods:
            groups.append((methods, {}))
        groups[-1][1][label] = row
    tables = [spread_table(g, methods, names=NAMES, first=first,
                           focus=focus if focus in methods else None,
                           against=[m for m in methods if m not in models]) for methods, g in groups]
    md = "\n".join([f"# {title}", "", *header, "",
                    "Cells: mean (min-max) over the seeds; a win is called only when the best "
                    "mean beats the runner-up by more than the larger of their spreads.", "",
                    "\n\n".join(tables), ""])
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / f"{stem}.md", md)
    write_json(out / f"{stem}.json", {
        "title": title, "header": header,
        "rows": {k: {"methods": {m: summarise(v) for m, v in r.items()}, "verdict": verdict(r)}
                 for k, r in rows.items()}})
    return md


# ------------------------------------------------------------------------------------ commands


def score_side_by_side(saved: Path, main_dir: Path, others: dict, *, split: str, tasks=None) -> dict:
    """Every task (`tasks`, default all) of the run in `main_dir` with each run of `others`
    ({label: dir}) beside it on `split`: the same windows and draws, baselines tuned once on
    validation; the JSON-ready result is written to `saved` and returned."""
    from posebert_jax.common.files import write_json
    from posebert_jax.evaluation.evaluate import load_sequence_model
    from posebert_jax.evaluation.reports import _json_default
    from posebert_jax.evaluation.tasks import TASKS, merge_compared, run_tasks, tune_baselines
    tasks = TASKS if tasks is None else tasks
    model, _, opened = load_sequence_model(main_dir)
    tuning = tune_baselines(opened, model, tasks=tasks)
    res = run_tasks(model, opened, tasks=tasks, split=split, tuning=tuning, animation=False)
    for label, d in others.items():
        other, _, _ = load_sequence_model(d, store=opened.path)
        merge_compared(res, run_tasks(other, opened, tasks=tasks, split=split, tuning=tuning,
                                      animation=False, log=lambda s: None),
                       label, source=str(d))
    res.pop("_plot", None)
    res = json.loads(json.dumps(res, default=_json_default))
    write_json(saved, res)
    return res


def run_demo_seeds(a) -> str:
    from posebert_jax.demo import run_demo
    out = Path(a.out)
    reports, steps = [], []
    for k in range(a.seeds):
        d = out / f"seed{k}"
        if not (d / "report.json").exists():
            sets = list(a.set) + [f"train.seed={k}"] + ([f"train.steps={a.steps}"] if a.steps else [])
            kw = {"minutes": None} if a.steps else ({} if a.minutes is None else {"minutes": a.minutes})
            run_demo(d, overrides=sets, **kw)
        rep = json.loads((d / "report.json").read_text())
        reports.append(rep)
        steps.append(rep["training"]["main"]["steps"])
    header = [f"`posebert-jax demo`, seeds 0-{a.seeds - 1}, MPJPE mm on the demo's test split "
              f"(cross-clip rows: all of test2.bvh); main model steps per seed: {steps}; "
              "baselines tuned on validation per seed."]
    return write_spread(out, "Demo over training seeds", demo_rows(reports), header, first="task")


def run_task_seeds(a) -> str:
    from posebert_jax.data.sources.lafan import ensure_lafan
    from posebert_jax.training.train import train_and_evaluate
    out = Path(a.out)
    store = ensure_lafan(None) if a.config.startswith("lafan") else None
    results, lines = [], []
    for k in range(a.seeds):
        d = out / f"seed{k}"
        saved = d / f"tasks_{a.split}.json"
        cfgs = recipe_configs(a.config, a.set, k, store=None if store is None else str(store.path),
                              steps=a.steps, compare=a.compare)
        if not saved.exists():
            for name, cfg in cfgs.items():
                train_and_evaluate(cfg, d / name, store=store, progress=True)
            score_side_by_side(saved, d / "posebert",
                               {a.compare: d / a.compare} if a.compare else {}, split=a.split)
        results.append(json.loads(saved.read_text()))
        lines = [recipe_line(cfgs["posebert"])] + (
            [f"{a.compare}: the same recipe, differing only in {sorted(recipe_difference(cfgs['posebert'], cfgs[a.compare]))}"]
            if a.compare else [])
    header = [f"`{a.config}` over seeds 0-{a.seeds - 1}, scored on the {a.split!r} split "
              "(MPJPE mm; in-betweening: L2P).", *lines, *damping_lines(results)]
    return write_spread(out, f"{a.config}: every task over training seeds",
                        task_rows(results, a.compare), header,
                        models=("posebert",) + ((a.compare,) if a.compare else ()))


def run_sweep_seeds(a) -> str:
    from posebert_jax.cli import main as cli
    from posebert_jax.sweeps.aggregate import collect_results
    from posebert_jax.sweeps.studies import load_study, point_name
    study = load_study(a.study)
    if any("train.seed" in p for p in study.points) or "train.seed" in study.fixed:
        raise SystemExit(f"{a.study}: its points set train.seed themselves; run it as it is")
    out = Path(a.out or Path("runs") / "sweeps" / study.name / "seeds")
    per_seed = []
    for k in range(a.seeds):
        d = out / f"seed{k}"
        args = ["sweep", a.study, "--out", str(d), "--jobs", str(a.jobs), "--no-progress"] \
            + (["--only", *a.only] if a.only else []) \
            + ["--set", *a.set, f"train.seed={k}"] + (["--steps", str(a.steps)] if a.steps else [])
        cli(args)   # finished points are skipped; a failed point shows as missing below
        per_seed.append([r for r in collect_results(study, d)
                         if not a.only or r["label"] in a.only or r.get("name") in a.only])
    left_out = ([study.label(p) for p in study.points
                 if study.label(p) not in a.only and point_name(p) not in a.only]
                if a.only else [])
    header = [f"Study `{study.name}` ({a.study}) over seeds 0-{a.seeds - 1}, every point scored "
              f"on the {study.split!r} split, MPJPE mm, best checkpoint by validation loss."
              + (f" Points not run (--only): {', '.join(left_out)}." if left_out else "")]
    return write_spread(out, f"{study.name} over training seeds", sweep_rows(per_seed), header,
                        first="metric", focus=None)


def _study_point(study, key: str) -> dict:
    """A study's point by its work-dir name, its label, or "base" ({})."""
    from posebert_jax.sweeps.studies import point_name
    found = [p for p in study.points if key in (point_name(p), study.label(p))]
    if not found:
        raise SystemExit(f"{study.name}: no point named {key!r}; its points: "
                         + "; ".join(f"{point_name(p)} ({study.label(p)})" for p in study.points))
    return found[0]


def run_point_tasks(a) -> str:
    from posebert_jax.evaluation.tasks import check_label
    from posebert_jax.sweeps.studies import load_study, point_name
    study = load_study(a.study)
    out = Path(a.out or Path("runs") / "sweeps" / study.name / "seeds")
    main_point = _study_point(study, a.main)
    compared = {}
    for item in a.compare:
        label, sep, key = item.partition("=")
        if not sep:
            raise SystemExit(f"--compare {item!r}: give LABEL=POINT")
        compared[check_label(label)] = _study_point(study, key)
    stem = "_".join(compared)
    results = []
    for k in range(a.seeds):
        d = out / f"seed{k}"
        saved = d / f"tasks_{stem}.json"
        if not saved.exists():
            main_dir = d / point_name(main_point)
            others = {lab: d / point_name(p) for lab, p in compared.items()}
            missing = [str(p) for p in (main_dir, *others.values()) if not (p / "best").exists()]
            if missing:
                raise SystemExit(f"not trained (run `seed_spread.py sweep {a.study} --only ...` first): "
                                 + ", ".join(missing))
            score_side_by_side(saved, main_dir, others, split=study.split, tasks=a.task)
        results.append(json.loads(saved.read_text()))
    rows = {r: v for r, v in task_rows(results, tuple(compared)).items()
            if any(x is not None for vals in v.values() for x in vals)}
    header = [f"Study `{study.name}` ({a.study}) over seeds 0-{a.seeds - 1}: tasks {a.task} scored on "
              f"the {study.split!r} split (MPJPE mm; in-betweening: L2P), baselines tuned on validation.",
              f"PoseBERT column: the point {study.label(main_point)!r}; "
              + "; ".join(f"{lab}: {study.label(p)!r}" for lab, p in compared.items()) + ".",
              *damping_lines(results)]
    return write_spread(out, f"{study.name}: points over training seeds", rows, header,
                        models=("posebert", *compared), stem=f"points_{stem}")


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    if a.seeds < 1:
        raise SystemExit("--seeds must be >= 1")
    md = {"demo": run_demo_seeds, "tasks": run_task_seeds, "sweep": run_sweep_seeds,
          "points": run_point_tasks}[a.what](a)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
