"""`posebert-jax sweep`: run a study's points, resume them, aggregate them into the paper's kind
of table.

    posebert-jax sweep experiments/ablation_depth.py                 # every point, one at a time
    posebert-jax sweep experiments/ablation_depth.py --jobs 2        # two processes at a time
    posebert-jax sweep experiments/ablation_depth.py --print-commands   # one train command a line
    posebert-jax sweep experiments/ablation_depth.py --aggregate     # score + table only
    posebert-jax sweep experiments/seeds_lr.py --vmap 8              # 8 points in one program
    posebert-jax sweep experiments/search_lafan.py --search 20 --storage runs/search.journal

What a study file holds: `posebert_jax.sweeps.studies`; how points run: `.runner`; the search:
`.search`; the tables: `.aggregate`.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from posebert_jax.sweeps.aggregate import collect_results, write_tables
from posebert_jax.sweeps.runner import run_study, run_study_vmapped
from posebert_jax.sweeps.search import search, search_summary
from posebert_jax.sweeps.studies import StudyError, check_points, load_study, point_name, train_command


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", help="a study file, e.g. experiments/ablation_depth.py")
    p.add_argument("--out", default=None, help="sweep folder (default: runs/sweeps/<study name>)")
    p.add_argument("--jobs", type=int, default=1, help="points trained at the same time, each its "
                                                       "own process (default: %(default)s)")
    p.add_argument("--steps", type=int, default=None, help="train.steps of every point")
    p.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[],
                   metavar="KEY=VALUE", help="overrides of every point (before the point's own)")
    p.add_argument("--only", nargs="+", default=None, help="point names or labels to run")
    p.add_argument("--print-commands", action="store_true",
                   help="print one `posebert-jax train` command per point and exit")
    p.add_argument("--aggregate", action="store_true",
                   help="train nothing: score finished dirs without results, write the tables")
    p.add_argument("--vmap", type=int, default=0, metavar="K",
                   help="train points that differ only in vmappable values (seed, lr, ...) K at a "
                        "time in one program (posebert_jax.training.multirun)")
    p.add_argument("--search", type=int, default=0, metavar="TRIALS",
                   help="Optuna search over the study's SEARCH space: run this many trials")
    p.add_argument("--storage", default=None,
                   help="Optuna storage: a journal file path or a database URL (default: "
                        "<out>/optuna.journal)")
    p.add_argument("--no-progress", action="store_true")


def _run_search(study, out: Path, args, extra: list[str]) -> int:
    try:
        import optuna  # noqa: F401
    except ImportError as e:
        raise StudyError("--search needs Optuna: pip install 'posebert-jax[sweep]'") from e
    ost = search(study, out, trials=args.search, storage=args.storage or str(out / "optuna.journal"),
                 extra=extra, progress=not args.no_progress)
    print(search_summary(ost))
    done = [t for t in ost.trials if t.state.name == "COMPLETE"]  # pruned ones have values too
    if done:
        print(f"best trial {ost.best_trial.number}: {study.objective} {ost.best_value:.5g} "
              f"with {ost.best_params} ({ost.best_trial.user_attrs.get('workdir')})")
    return 0


def _print_commands(study, out: Path, args, extra: list[str]) -> int:
    if study.search and not study.points:
        # adaptive trials have no fixed list: print the command of one search worker (start it on
        # as many processes / hosts as wanted; they share the study through the storage)
        worker = ["posebert-jax", "sweep", str(study.path), "--out", str(out), "--search",
                  str(max(args.search, 1)), "--storage", args.storage or str(out / "optuna.journal"),
                  "--no-progress"] + (["--set", *args.overrides] if args.overrides else []) + (
                  ["--steps", str(args.steps)] if args.steps else [])
        print(shlex.join(worker))
        return 0
    try:
        for p in study.points:
            print(train_command(study, p, out / point_name(p), extra), flush=True)
    except BrokenPipeError:  # piped into head
        sys.stderr.close()
    return 0


def main(args) -> int:
    """`posebert-jax sweep` (args from a parser given `add_arguments`): 0, or 1 when a point
    failed or is stale."""
    study = load_study(args.study)
    out = Path(args.out or Path("runs") / "sweeps" / study.name)
    extra = list(args.overrides) + ([f"train.steps={args.steps}"] if args.steps else [])
    if args.search:
        return _run_search(study, out, args, extra)
    check_points(study, extra)
    if args.print_commands:
        return _print_commands(study, out, args, extra)
    failed = []
    if not args.aggregate:
        if args.vmap and args.vmap > 1:
            statuses = run_study_vmapped(study, out, k=args.vmap, extra=extra, only=args.only,
                                         progress=not args.no_progress)
        else:
            statuses = run_study(study, out, jobs=args.jobs, extra=extra, only=args.only,
                                 progress=not args.no_progress)
        failed = [s for s in statuses if s.status in ("failed", "stale")]
    rows = collect_results(study, out, score_missing=True)
    paths = write_tables(study, rows, out)
    print(paths["markdown"].read_text())
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    for s in failed:
        print(f"{s.status.upper()} {s.name}: {s.error}", file=sys.stderr)
    return 1 if failed else 0
