"""The process a sweep starts for each point (or each vmapped group): train, score, write
`sweep_result.json`.

    python -m posebert_jax.sweeps.worker point --config BASE --workdir DIR --name NAME \
        --point '{"model.depth": 2}' --set KEY=VALUE ...
    python -m posebert_jax.sweeps.worker group --config BASE --spec '[{"workdir": ..., "name": ...,
        "point": {...}, "overrides": [...]}, ...]'

A user runs `posebert-jax sweep`; the runner and the Optuna search start these commands
(`posebert_jax.sweeps.runner.point_command` / `group_command`). Each point gets a process of its
own so that a crash, a NaN or an out-of-memory kills that point only, every point starts from a
fresh JAX runtime (no compiled programs or device memory left by the previous one), and the
search can stop a pruned trial by ending its process. No other module imports this one (nor
`posebert_jax.sweeps`'s __init__), so `python -m` runs it without a second copy.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Callable

from posebert_jax.sweeps.processes import BUSY_EXIT, die_with_parent
from posebert_jax.sweeps.results import score_workdir, write_result


def _result(name: str, point: dict, overrides: list[str], config: str, res: dict, *,
            train_s: float, wall_s: float, scores: dict, **extra) -> dict:
    vals = [h for h in res["history"] if h.get("kind") == "val"]
    return {"name": name, "point": point, "overrides": list(overrides), "config": config,
            "steps": res["steps"], "best_step": res["best_step"],
            "best_val_loss": res["best_val_loss"],
            "last_val_loss": vals[-1]["loss"] if vals else None,
            "ms_per_step": res["ms_per_step"], "train_seconds": train_s, "wall_seconds": wall_s,
            "stopped": res["stopped"], **extra, "scores": scores,
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S")}


def run_point(config: str, overrides: list[str], workdir: str | Path, *, name: str = "",
              point: dict | None = None, split: str = "val") -> dict:
    """Trains (or resumes) one point in `workdir`, scores it on `split`, writes sweep_result.json."""
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.training.train import train_and_evaluate
    workdir = Path(workdir)
    t0 = time.perf_counter()
    cfg = apply_overrides(load_config(config), overrides)
    res = train_and_evaluate(cfg, workdir, progress=False)
    train_s = time.perf_counter() - t0
    scores = score_workdir(workdir, splits=(split,))
    result = _result(name or workdir.name, point or {}, overrides, config, res, train_s=train_s,
                     wall_s=time.perf_counter() - t0, scores=scores)
    write_result(workdir, result)
    return result


def run_group(config: str, spec: list[dict], *, split: str = "val",
              on_result: Callable[[dict], None] | None = None) -> list[dict]:
    """Trains one vmapped group (spec: see `runner.group_command`) in one program, then scores every member
    and writes its sweep_result.json (`on_result` is called with each as soon as it is written)."""
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.training.multirun import train_vmapped
    base = load_config(config)
    t0 = time.perf_counter()
    res = train_vmapped([apply_overrides(base, m["overrides"]) for m in spec],
                        [m["workdir"] for m in spec], progress=False)
    train_s = time.perf_counter() - t0
    results = []
    for m, r in zip(spec, res):
        wd = Path(m["workdir"])
        wall_s = time.perf_counter() - t0  # measured before this member's scoring
        result = _result(m["name"], m["point"], m["overrides"], config, r, train_s=train_s,
                         wall_s=wall_s, scores=score_workdir(wd, splits=(split,)), vmapped_members=len(spec))
        write_result(wd, result)
        if on_result:
            on_result(result)
        results.append(result)
    return results


def _summary(result: dict) -> str:
    return json.dumps({k: v for k, v in result.items() if k != "scores"}, default=str)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m posebert_jax.sweeps.worker",
                                description="A sweep's child process (started by `posebert-jax "
                                            "sweep`): trains and scores one point or group.")
    sub = p.add_subparsers(dest="what", required=True)
    one = sub.add_parser("point", help="train and score one point")
    one.add_argument("--config", required=True)
    one.add_argument("--workdir", required=True)
    one.add_argument("--name", default="")
    one.add_argument("--point", default="{}")
    one.add_argument("--set", dest="overrides", nargs="*", default=[])
    one.add_argument("--split", default="val", help="the split to score on")
    group = sub.add_parser("group", help="train one vmapped group, score every member")
    group.add_argument("--config", required=True)
    group.add_argument("--spec", required=True)
    group.add_argument("--split", default="val", help="the split to score on")
    a = p.parse_args(argv)
    die_with_parent()
    from posebert_jax.training.compile_cache import enable_compile_cache
    enable_compile_cache()  # a worker started by hand too (the runner passes it in the environment)
    import logging
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)
    from posebert_jax.training.workdir import LinkedRunFile, WorkdirBusy
    try:
        if a.what == "point":
            print(_summary(run_point(a.config, a.overrides, a.workdir, name=a.name,
                                     point=json.loads(a.point), split=a.split)))
        else:
            run_group(a.config, json.loads(a.spec), split=a.split,
                      on_result=lambda r: print(_summary(r)))
    except LinkedRunFile:
        raise
    except WorkdirBusy as e:  # another live process trains this point: the sweep waits for it
        print(f"busy: {e}", flush=True)
        return BUSY_EXIT
    return 0


if __name__ == "__main__":
    sys.exit(main())
