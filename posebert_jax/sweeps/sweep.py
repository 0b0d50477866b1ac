"""Sweeps: run a study's points, resume them, aggregate them into the paper's kind of table.

    posebert-jax sweep experiments/ablation_depth.py                 # every point, one at a time
    posebert-jax sweep experiments/ablation_depth.py --jobs 2        # two processes at a time
    posebert-jax sweep experiments/ablation_depth.py --print-commands   # one train command a line
    posebert-jax sweep experiments/ablation_depth.py --aggregate     # score + table only
    posebert-jax sweep experiments/search_lr.py --search 20 --storage runs/lr.journal

A study is a Python file (see `experiments/`) with
    BASE = "lafan"                       # a preset, a config .py or a saved config.json
    FIXED = {"train.steps": 1200}        # overrides of every point (not in the dir names)
    def get_sweep(): return [{"model.depth": 1}, ...]   # the points: override dicts
 or AXES = {"model.depth": [1, 2, 4, 8]}               # ... their product
and optionally `PAPER` ({row label: {column: number}}, the paper's numbers shown next to ours),
`label(point) -> str` (row labels), `AXIS` (the key to plot), `SEARCH` (an Optuna search space)
and `OBJECTIVE` (a result key to minimise).

Every point runs in its own work dir, `OUT/<point_name(overrides)>`, in a fresh process (so a
crash, a NaN or an out-of-memory kills that point only): `train_and_evaluate` (which resumes an
interrupted run exactly from its latest checkpoint) and then the test-split scores, written to
`sweep_result.json`; a dir holding that file is finished and skipped (reported "stale" and left
alone when the study now resolves to another config, e.g. after a preset changed). The tables go to
`OUT/results.md` and `OUT/results.csv`, the plot to `OUT/results.png`.
"""
from __future__ import annotations

import argparse
import ast
import csv
import dataclasses
import functools
import hashlib
import importlib.util
import itertools
import json
import math
import os
import re
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Callable

from posebert_jax.common.files import atomic_write

RESULT_FILE = "sweep_result.json"
LOG_FILE = "sweep.log"
_SAFE = re.compile(r"^[A-Za-z0-9._+\-]*$")
_MAX_NAME = 80


class StudyError(ValueError):
    """A study file that cannot be used."""


# ------------------------------------------------------------------------------- naming
def _parse_value(text: str) -> Any:
    from posebert_jax.config.loading import _parse_value as parse
    return parse(text)


def _value_text(v: Any) -> str:
    return str(v) if not isinstance(v, float) else repr(v)


def _canonical(overrides: dict) -> str:
    # repr, not JSON: (1, 2) and [1, 2], or 1 and True, are different points
    return repr(sorted(overrides.items()))


def point_name(overrides: dict) -> str:
    """A work-dir name for a point: readable, stable, unique and filesystem-safe.

    `{"model.depth": 2, "mask.noise": False}` -> "mask.noise=False,model.depth=2" (keys sorted,
    so the order of the dict does not matter); {} -> "base". The readable form is used only when
    it parses back to exactly these overrides (each value is what `--set key=TEXT` reads) and
    is at most 80 characters of [A-Za-z0-9._+-=,]; otherwise it is cut and followed by "@" and
    a hash of the overrides, so two different points never share a name.
    """
    if not overrides:
        return "base"
    parts, exact = [], True
    for k, v in sorted(overrides.items()):
        text = _value_text(v)
        ok_key = bool(_SAFE.match(k)) and k != ""
        ok_val = bool(_SAFE.match(text)) and text != ""
        if not (ok_key and ok_val):
            exact = False
        else:
            parsed = _parse_value(text)
            if type(parsed) is not type(v) or parsed != v:
                exact = False
        parts.append(f"{re.sub(r'[^A-Za-z0-9._+-]', '_', k)}={re.sub(r'[^A-Za-z0-9._+-]', '_', text)}")
    name = ",".join(parts)
    if exact and len(name) <= _MAX_NAME:
        return name
    digest = hashlib.sha1(_canonical(overrides).encode()).hexdigest()[:10]
    return f"{name[:_MAX_NAME - 11]}@{digest}"


def override_strings(overrides: dict) -> list[str]:
    """["key=VALUE", ...] for `--set` / `apply_overrides` (strings quoted, so they parse back)."""
    return [f"{k}={_set_text(v)}" for k, v in overrides.items()]


def _set_text(v: Any) -> str:
    """The shortest text that `--set` parses back to exactly `v` (bare words stay bare)."""
    text = _value_text(v)
    parsed = _parse_value(text)
    return text if type(parsed) is type(v) and parsed == v and " " not in text else repr(v)


def default_label(point: dict) -> str:
    if not point:
        return "base"
    return ", ".join(f"{k.rsplit('.', 1)[-1]}={_value_text(v)}" for k, v in point.items())


# -------------------------------------------------------------------------------- studies
@dataclasses.dataclass
class Study:
    """One study file, loaded: the base config, the fixed overrides and the points."""
    name: str
    path: Path
    base: str
    fixed: dict
    points: list[dict]
    doc: str = ""
    paper: dict = dataclasses.field(default_factory=dict)
    axis: str | None = None
    label_fn: Callable[[dict], str] = default_label
    search: dict | None = None
    objective: str = "best_val_loss"

    def label(self, point: dict) -> str:
        return self.label_fn(point)

    def swept_axis(self) -> str | None:
        """The plotted key: `AXIS`, else the one key whose value varies across points."""
        if self.axis:
            return self.axis
        keys = {k for p in self.points for k in p}
        varying = [k for k in sorted(keys) if len({repr(p.get(k)) for p in self.points}) > 1]
        return varying[0] if len(varying) == 1 else None


def load_study(path: str | Path) -> Study:
    """Imports a study file (see the module docstring); a malformed one is a StudyError."""
    path = Path(path)
    if not path.is_file() or path.suffix != ".py":
        raise StudyError(f"{path}: a study is an existing .py file (see experiments/)")
    spec = importlib.util.spec_from_file_location(f"_posebert_study_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(mod)
    except Exception as e:  # a broken study file: say which one
        raise StudyError(f"{path}: cannot import the study ({type(e).__name__}: {e})") from e
    if hasattr(mod, "get_sweep"):
        points = mod.get_sweep()
    elif hasattr(mod, "AXES"):
        axes = dict(mod.AXES)
        points = [dict(zip(axes, vals)) for vals in itertools.product(*axes.values())]
    elif hasattr(mod, "SEARCH"):
        points = []
    else:
        raise StudyError(f"{path}: defines neither get_sweep(), AXES nor SEARCH")
    if not isinstance(points, (list, tuple)) or not all(isinstance(p, dict) for p in points):
        raise StudyError(f"{path}: get_sweep() must return a list of override dicts")
    names = [point_name(p) for p in points]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise StudyError(f"{path}: points repeated: {dup}")
    fixed = dict(getattr(mod, "FIXED", {}))
    return Study(name=getattr(mod, "NAME", path.stem), path=path, base=getattr(mod, "BASE", "lafan"),
                 fixed=fixed, points=[dict(p) for p in points], doc=(mod.__doc__ or "").strip(),
                 paper=dict(getattr(mod, "PAPER", {})), axis=getattr(mod, "AXIS", None),
                 label_fn=getattr(mod, "label", default_label),
                 search=getattr(mod, "SEARCH", None),
                 objective=getattr(mod, "OBJECTIVE", "best_val_loss"))


def point_overrides(study: Study, point: dict, extra: list[str] = ()) -> list[str]:
    """The `--set` strings of one point: FIXED, then the command line's, then the point's."""
    return [*override_strings(study.fixed), *extra, *override_strings(point)]


def check_points(study: Study, extra: list[str] = ()) -> None:
    """Resolves every point's config now, so a typo fails before hours of training."""
    from posebert_jax.config.loading import apply_overrides, load_config
    base = load_config(study.base)
    for p in study.points:
        apply_overrides(base, point_overrides(study, p, extra))


def train_command(study: Study, point: dict, workdir: Path, extra: list[str] = ()) -> str:
    """One `posebert-jax train ...` command line for a point (for any cluster scheduler)."""
    args = ["posebert-jax", "train", "--config", study.base, "--workdir", str(workdir),
            "--no-progress"]
    sets = point_overrides(study, point, extra)
    if sets:
        args += ["--set", *sets]
    return shlex.join(args)


# ---------------------------------------------------------------------------- scoring
def _dilated_predict(predict, step: int):
    """A full-rate windowed predictor (B, T*k, ...) from a model trained on every k-th frame:
    each window is split into its k interleaved phases (B*k, T, ...), predicted, re-interleaved."""
    import jax.numpy as jnp

    def fn(inputs, mask):
        B, W = inputs.shape[:2]
        T = W // step
        x = inputs.reshape(B, T, step, -1).transpose(0, 2, 1, 3).reshape(B * step, T, -1)
        m = mask.reshape(B, T, step).transpose(0, 2, 1).reshape(B * step, T)
        out = predict(x, m)
        res = {}
        for k, v in out.items():
            if v.ndim >= 2 and v.shape[1] == T:
                v = v.reshape((B, step, T) + v.shape[2:])
                res[k] = jnp.swapaxes(v, 1, 2).reshape((B, W) + v.shape[3:])
        return res
    return fn


def score_workdir(workdir: str | Path, *, splits=("test",)) -> dict:
    """Test-split denoise / fill metrics of a trained work dir (best checkpoint), for tables.

    Uses evaluate.evaluate_sequences on whole sequences; a model trained on every k-th frame
    (data.frame_step = k) is run on the k interleaved phases of each window of T*k frames, so its
    scores are at the store's frame rate like every other point's.
    """
    from posebert_jax.evaluation.evaluate import DENOISE, FILL, evaluate_sequences, split_rotmats
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.train import load_trained
    trainer, params, cfg = load_trained(workdir)
    store = MotionStore.open(cfg.data.store)
    predict = functools.partial(trainer.predict, params)
    step = int(getattr(cfg.data, "frame_step", 1) or 1)
    window = cfg.data.window * step
    if step > 1:
        predict = _dilated_predict(predict, step)
    out = {}
    for split in splits:
        if split not in store.splits:
            continue
        seqs = split_rotmats(store, split)
        for task in (DENOISE, FILL):
            out[f"{split}_{task.name}"] = evaluate_sequences(seqs, store.skeleton, task,
                                                             predict_fn=predict, window=window)
    return out


def _atomic_write(path: Path, text: str) -> None:
    atomic_write(path, text.encode())


def run_point(config: str, overrides: list[str], workdir: str | Path, *, name: str = "",
              point: dict | None = None) -> dict:
    """Trains (or resumes) one point in `workdir`, scores it, writes sweep_result.json."""
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.training.train import train_and_evaluate
    workdir = Path(workdir)
    t0 = time.perf_counter()
    cfg = apply_overrides(load_config(config), overrides)
    res = train_and_evaluate(cfg, workdir, progress=False)
    train_s = time.perf_counter() - t0
    scores = score_workdir(workdir)
    hist = res["history"]
    vals = [h for h in hist if h.get("kind") == "val"]
    result = {"name": name or workdir.name, "point": point or {}, "overrides": list(overrides),
              "config": config, "steps": res["steps"], "best_step": res["best_step"],
              "best_val_loss": res["best_val_loss"],
              "last_val_loss": vals[-1]["loss"] if vals else None,
              "ms_per_step": res["ms_per_step"], "train_seconds": train_s,
              "wall_seconds": time.perf_counter() - t0, "stopped": res["stopped"],
              "scores": scores, "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S")}
    _atomic_write(workdir / RESULT_FILE, json.dumps(result, indent=2, default=str) + "\n")
    return result


def trained_to_the_end(workdir: Path) -> bool:
    """Whether a work dir without a sweep result (e.g. trained by a printed command) finished:
    its newest checkpoint is at train.steps, or its loop state records a stop (early stop, time
    limit). Reads the folders only (checkpoints/<step>/run.json), never writes."""
    cfg_path, ck = workdir / "config.json", workdir / "checkpoints"
    if not cfg_path.exists() or not ck.is_dir():
        return False
    steps = [int(p.name) for p in ck.iterdir() if p.is_dir() and p.name.isdigit()]
    if not steps:
        return False
    if max(steps) >= json.loads(cfg_path.read_text())["train"]["steps"]:
        return True
    run = ck / str(max(steps)) / "run.json"
    try:
        return bool(json.loads(run.read_text()).get("loop", {}).get("stopped"))
    except (OSError, ValueError, AttributeError):
        return False


def stale_reason(study: Study, point: dict, workdir: Path, extra: list[str] = ()) -> str:
    """'' when a finished point's saved config.json is what the study resolves to now (on the
    keys a resume may not change), else those differences: its result was made by another recipe
    (e.g. the preset changed since), so skipping it would mix recipes in one table."""
    saved = workdir / "config.json"
    if not saved.exists():
        return ""
    from posebert_jax.training.checkpoint import config_differences
    from posebert_jax.config.loading import apply_overrides, load_config, to_dict
    from posebert_jax.data.store import MotionStore
    from posebert_jax.data.derived import resolve_model_config
    cfg = apply_overrides(load_config(study.base), point_overrides(study, point, extra))
    try:  # the saved config holds the model sizes resolved from the store, as training does
        store = MotionStore.open(cfg.data.store)
    except Exception:  # noqa: BLE001 -- no store here (e.g. aggregating elsewhere): cannot tell
        return ""
    cfg = dataclasses.replace(cfg, model=resolve_model_config(cfg, store))
    diffs = config_differences(json.loads(saved.read_text()), to_dict(cfg))
    return "; ".join(diffs)


def _finished_status(study: Study, point: dict, workdir: Path, extra: list[str]) -> "PointStatus":
    why = stale_reason(study, point, workdir, extra)
    return PointStatus(workdir.name, point, workdir, "stale" if why else "skipped",
                       error=f"finished under another config ({why}); move {workdir} away to "
                             f"retrain it" if why else "")


# ---------------------------------------------------------------------------- the runner
@dataclasses.dataclass
class PointStatus:
    name: str
    point: dict
    workdir: Path
    status: str             # "done" | "skipped" | "stale" | "failed" | "pending"
    seconds: float = 0.0
    error: str = ""


def _tail(path: Path, n: int = 6) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return " | ".join(line.strip() for line in lines[-n:] if line.strip())


def _launch_point(study: Study, point: dict, workdir: Path, extra: list[str],
                  env: dict | None = None) -> PointStatus:
    name = workdir.name
    workdir.mkdir(parents=True, exist_ok=True)
    log_path = workdir / LOG_FILE
    cmd = [sys.executable, "-m", "posebert_jax.sweeps.sweep", "_point", "--config", study.base,
           "--workdir", str(workdir), "--name", name, "--point", json.dumps(point, default=repr),
           "--set", *point_overrides(study, point, extra)]
    t0 = time.perf_counter()
    with log_path.open("a") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {shlex.join(cmd)}\n")
        log.flush()
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT,
                             env={**os.environ, **(env or {})})
    dt = time.perf_counter() - t0
    if rc == 0 and (workdir / RESULT_FILE).exists():
        return PointStatus(name, point, workdir, "done", dt)
    return PointStatus(name, point, workdir, "failed", dt,
                       f"exit {rc}; {log_path}: {_tail(log_path, 3)}")


def run_study(study: Study, out: str | Path, *, jobs: int = 1, extra: list[str] = (),
              only: list[str] | None = None, progress: bool = True,
              env: dict | None = None) -> list[PointStatus]:
    """Runs every unfinished point of `study` under `out`, `jobs` processes at a time.

    Finished points (sweep_result.json present) are skipped, or reported "stale" and left alone
    when their saved config differs from what the study resolves to now (`stale_reason`); interrupted ones resume from their
    checkpoints; a failing point is reported in the returned list and the others go on.
    """
    from tqdm.auto import tqdm
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    todo, statuses = [], {}
    for p in study.points:
        name = point_name(p)
        if only and name not in only and study.label(p) not in only:
            continue
        wd = out / name
        if (wd / RESULT_FILE).exists():
            statuses[name] = _finished_status(study, p, wd, list(extra))
        else:
            todo.append((p, wd))
    bar = tqdm(total=len(todo), disable=not progress, desc=f"sweep {study.name}", unit="point")
    with ThreadPoolExecutor(max_workers=max(1, int(jobs))) as pool:
        futures = [pool.submit(_launch_point, study, p, wd, list(extra), env) for p, wd in todo]
        for f in futures:
            s = f.result()
            statuses[s.name] = s
            bar.update(1)
            bar.write(f"{s.name}: {s.status} in {s.seconds:.0f}s" + (f" ({s.error})" if s.error else ""))
    bar.close()
    return [statuses[point_name(p)] for p in study.points if point_name(p) in statuses]


def vmap_groups(study: Study, points: list[dict], k: int, extra: list[str] = ()) -> list[list[dict]]:
    """Points grouped (in study order, at most k a group) by everything but the values a
    vmapped program lets differ (multirun.VMAPPABLE_*); a point alone in its group runs alone."""
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.training.multirun import group_key
    base = load_config(study.base)
    groups: dict[str, list[dict]] = {}
    for p in points:
        groups.setdefault(group_key(apply_overrides(base, point_overrides(study, p, extra))), []).append(p)
    return [g[i:i + k] for g in groups.values() for i in range(0, len(g), k)]


def _launch_group(study: Study, group: list[dict], out: Path, extra: list[str],
                  env: dict | None = None) -> list[PointStatus]:
    if len(group) == 1:
        return [_launch_point(study, group[0], out / point_name(group[0]), extra, env)]
    wds = [out / point_name(p) for p in group]
    for wd in wds:
        wd.mkdir(parents=True, exist_ok=True)
    spec = [{"workdir": str(wd), "name": wd.name, "point": p,
             "overrides": point_overrides(study, p, extra)} for p, wd in zip(group, wds)]
    cmd = [sys.executable, "-m", "posebert_jax.sweeps.sweep", "_group", "--config", study.base,
           "--spec", json.dumps(spec, default=repr)]
    log_path = wds[0] / LOG_FILE
    t0 = time.perf_counter()
    with log_path.open("a") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} vmapped group of {len(group)}: "
                  f"{[wd.name for wd in wds]}\n")
        log.flush()
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT,
                             env={**os.environ, **(env or {})})
    dt = time.perf_counter() - t0
    for wd in wds[1:]:
        (wd / LOG_FILE).write_text(f"trained in a vmapped group; log: {log_path}\n")
    return [PointStatus(wd.name, p, wd, "done", dt) if rc == 0 and (wd / RESULT_FILE).exists()
            else PointStatus(wd.name, p, wd, "failed", dt, f"exit {rc}; {log_path}: {_tail(log_path, 3)}")
            for p, wd in zip(group, wds)]


def run_study_vmapped(study: Study, out: str | Path, *, k: int, extra: list[str] = (),
                      only: list[str] | None = None, progress: bool = True,
                      env: dict | None = None) -> list[PointStatus]:
    """Like run_study, with unfinished points that differ only in vmappable values trained k at
    a time in one program (posebert_jax.training.multirun), one group per process, groups one by one."""
    from tqdm.auto import tqdm
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    statuses, todo = {}, []
    for p in study.points:
        name = point_name(p)
        if only and name not in only and study.label(p) not in only:
            continue
        if (out / name / RESULT_FILE).exists():
            statuses[name] = _finished_status(study, p, out / name, list(extra))
        else:
            todo.append(p)
    groups = vmap_groups(study, todo, k, list(extra))
    bar = tqdm(total=len(todo), disable=not progress, desc=f"sweep {study.name} (vmap {k})", unit="point")
    for g in groups:
        for s in _launch_group(study, g, out, list(extra), env):
            statuses[s.name] = s
            bar.update(1)
            bar.write(f"{s.name}: {s.status} in {s.seconds:.0f}s" + (f" ({s.error})" if s.error else ""))
    bar.close()
    return [statuses[point_name(p)] for p in study.points if point_name(p) in statuses]


def _group_main(argv: list[str]) -> int:
    """Trains one vmapped group (the --spec JSON list) and scores every member."""
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.training.multirun import train_vmapped
    p = argparse.ArgumentParser(prog="python -m posebert_jax.sweeps.sweep _group")
    p.add_argument("--config", required=True)
    p.add_argument("--spec", required=True)
    a = p.parse_args(argv)
    import logging
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)
    spec = json.loads(a.spec)
    base = load_config(a.config)
    t0 = time.perf_counter()
    res = train_vmapped([apply_overrides(base, m["overrides"]) for m in spec],
                        [m["workdir"] for m in spec], progress=False)
    train_s = time.perf_counter() - t0
    for m, r in zip(spec, res):
        wd = Path(m["workdir"])
        vals = [h for h in r["history"] if h.get("kind") == "val"]
        result = {"name": m["name"], "point": m["point"], "overrides": m["overrides"],
                  "config": a.config, "steps": r["steps"], "best_step": r["best_step"],
                  "best_val_loss": r["best_val_loss"],
                  "last_val_loss": vals[-1]["loss"] if vals else None,
                  "ms_per_step": r["ms_per_step"], "train_seconds": train_s,
                  "wall_seconds": time.perf_counter() - t0, "stopped": r["stopped"],
                  "vmapped_members": len(spec), "scores": score_workdir(wd),
                  "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S")}
        _atomic_write(wd / RESULT_FILE, json.dumps(result, indent=2, default=str) + "\n")
        print(json.dumps({k: v for k, v in result.items() if k != "scores"}, default=str))
    return 0


# ------------------------------------------------------------------------- aggregation
COLUMNS = ("label", "name", "status", "steps", "best_step", "best_val_loss", "denoise_mpjpe",
           "denoise_pa_mpjpe", "denoise_accel", "fill_mpjpe", "fill_missing_mpjpe", "fill_accel",
           "ms_per_step", "wall_seconds")


def _result_row(study: Study, point: dict, workdir: Path) -> dict:
    row = {c: None for c in COLUMNS}
    row.update(label=study.label(point), name=workdir.name, status="missing")
    path = workdir / RESULT_FILE
    if not path.exists():
        if (workdir / LOG_FILE).exists():
            row["status"] = "failed or running"
        vals = [r for r in _val_curve(workdir, 0) if r.get("kind") == "val"]
        if vals:  # unfinished: how far it got (validation only; no test scores yet)
            best = min(vals, key=lambda r: r["loss"])
            row.update(status=f"unfinished (step {vals[-1]['step']})", steps=vals[-1]["step"],
                       best_step=best["step"], best_val_loss=best["loss"])
        return row
    r = json.loads(path.read_text())
    s = r.get("scores", {})
    den = s.get("test_denoise", {}).get("posebert", {})
    fil = s.get("test_fill", {}).get("posebert", {})
    row.update(status="done", steps=r.get("steps"), best_step=r.get("best_step"),
               best_val_loss=r.get("best_val_loss"), denoise_mpjpe=den.get("mpjpe"),
               denoise_pa_mpjpe=den.get("pa_mpjpe"), denoise_accel=den.get("accel"),
               fill_mpjpe=fil.get("mpjpe"), fill_missing_mpjpe=fil.get("mpjpe_missing"),
               fill_accel=fil.get("accel"), ms_per_step=r.get("ms_per_step"),
               wall_seconds=r.get("wall_seconds"))
    for split_task, key in (("test_denoise", "input_denoise_mpjpe"), ("test_fill", "input_fill_mpjpe")):
        row[key] = s.get(split_task, {}).get("input", {}).get("mpjpe")
    for split_task, key in (("test_denoise", "savgol_denoise_mpjpe"), ("test_fill", "savgol_fill_mpjpe")):
        row[key] = s.get(split_task, {}).get("savgol", {}).get("mpjpe")
    for col, v in study.paper.get(row["label"], {}).items():
        row[f"paper {col}"] = v
    return row


def collect_results(study: Study, out: str | Path, *, score_missing: bool = False) -> list[dict]:
    """One row per point (in the study's order) from the work dirs under `out`.

    score_missing: a dir trained to the end without a sweep result (a printed command run on a
    cluster) is scored now and gets its sweep_result.json.
    """
    out = Path(out)
    rows = []
    for p in study.points:
        wd = out / point_name(p)
        if score_missing and not (wd / RESULT_FILE).exists() and trained_to_the_end(wd):
            _score_only(wd, p)
        rows.append(_result_row(study, p, wd))
    return rows


def _score_only(workdir: Path, point: dict) -> None:
    from posebert_jax.training.train import read_metrics
    cfg = json.loads((workdir / "config.json").read_text())
    hist = read_metrics(workdir)
    vals = [h for h in hist if h.get("kind") == "val"]
    best = min(vals, key=lambda h: h["loss"]) if vals else None
    result = {"name": workdir.name, "point": point, "steps": hist[-1]["step"] if hist else None,
              "best_step": best["step"] if best else None,
              "best_val_loss": best["loss"] if best else None,
              "last_val_loss": vals[-1]["loss"] if vals else None, "ms_per_step": None,
              "wall_seconds": None, "scores": score_workdir(workdir),
              "config_name": cfg.get("name")}
    _atomic_write(workdir / RESULT_FILE, json.dumps(result, indent=2, default=str) + "\n")


def _fmt(v, digits=1) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.{digits}f}" if abs(v) >= 0.01 or v == 0 else f"{v:.3g}"
    return str(v)


def format_markdown(study: Study, rows: list[dict]) -> str:
    """The paper-style table: one row per point, our metrics then the paper's numbers."""
    paper_cols = sorted({k for r in rows for k in r if k.startswith("paper ")},
                        key=lambda k: [k for r in rows for k in r].index(k))
    head = ["point", "steps", "best val loss", "denoise MPJPE", "denoise accel", "fill MPJPE",
            "fill MPJPE (missing)", "ms/step", "wall s", *paper_cols]
    lines = [f"Study `{study.name}` ({study.path}); test split, MPJPE in mm (root at the origin), "
             "best checkpoint by validation loss.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if r["status"] != "done":
            cells = ([r["label"], r["status"], _fmt(r["best_val_loss"], 4)]
                     + ["-"] * (len(head) - 3))
        else:
            cells = [r["label"], _fmt(r["steps"]), _fmt(r["best_val_loss"], 4),
                     _fmt(r["denoise_mpjpe"]), _fmt(r["denoise_accel"], 2), _fmt(r["fill_mpjpe"]),
                     _fmt(r["fill_missing_mpjpe"]), _fmt(r["ms_per_step"], 0),
                     _fmt(r["wall_seconds"], 0), *[_fmt(r.get(c)) for c in paper_cols]]
        lines.append("| " + " | ".join(cells) + " |")
    done = [r for r in rows if r["status"] == "done" and r.get("input_denoise_mpjpe") is not None]
    if done:
        r = done[0]
        lines += ["", f"Reference on the same test split: input denoise {_fmt(r['input_denoise_mpjpe'])}"
                      f" / fill {_fmt(r['input_fill_mpjpe'])} mm, Savitzky-Golay "
                      f"{_fmt(r['savgol_denoise_mpjpe'])} / {_fmt(r['savgol_fill_mpjpe'])} mm."]
    return "\n".join(lines) + "\n"


def write_tables(study: Study, rows: list[dict], out: str | Path) -> dict[str, Path]:
    """results.md, results.csv and (when an axis is swept and matplotlib exists) results.png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md = out / "results.md"
    _atomic_write(md, format_markdown(study, rows))
    keys = list(dict.fromkeys(k for r in rows for k in r))
    csv_path = out / "results.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    paths = {"markdown": md, "csv": csv_path}
    png = plot_axis(study, rows, out / "results.png")
    if png:
        paths["plot"] = png
    return paths


def plot_axis(study: Study, rows: list[dict], path: Path) -> Path | None:
    """Denoise / fill MPJPE against the swept axis (categorical when its values are not numbers)."""
    axis = study.swept_axis()
    done = [(p, r) for p, r in zip(study.points, rows) if r["status"] == "done"]
    if not done:
        return None
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    xs = [p.get(axis) if axis else r["label"] for p, r in done]
    numeric = (axis is not None and len(set(xs)) == len(xs)  # repeated values: one tick a point
               and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs))
    if not numeric:
        xs = [r["label"] for _, r in done]
    pos = xs if numeric else list(range(len(xs)))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key, lab in (("denoise_mpjpe", "denoise"), ("fill_mpjpe", "fill"),
                     ("fill_missing_mpjpe", "fill (missing frames)")):
        ys = [r[key] for _, r in done]
        if any(y is not None for y in ys):
            ax.plot(pos, [float("nan") if y is None else y for y in ys], "o-", label=lab)
    if not numeric:
        ax.set_xticks(pos, [str(x) for x in xs], rotation=30, ha="right", fontsize=7)
    elif len(set(xs)) > 2 and min(xs) > 0 and max(xs) / min(xs) >= 8:
        ax.set_xscale("log", base=2)
    ax.set_xlabel(axis if numeric else "point")
    ax.set_ylabel("test MPJPE (mm)")
    ax.set_title(study.name)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------ Optuna search
def _suggest(trial, search: dict) -> dict:
    """Overrides of one trial from a search space {key: ("float"|"log"|"int"|"cat", ...)}."""
    point = {}
    for key, spec in search.items():
        kind, *args = spec
        if kind == "float":
            point[key] = trial.suggest_float(key, *args)
        elif kind == "log":
            point[key] = trial.suggest_float(key, *args, log=True)
        elif kind == "int":
            point[key] = trial.suggest_int(key, *args)
        elif kind == "cat":
            point[key] = trial.suggest_categorical(key, list(args[0]))
        else:
            raise StudyError(f"SEARCH[{key!r}]: unknown kind {kind!r} (float, log, int, cat)")
    return point


def make_storage(storage: str):
    """A journal file path (many processes on a shared file system) or a database URL."""
    import optuna
    if "://" in storage:
        return storage
    from optuna.storages import JournalStorage
    try:
        from optuna.storages.journal import JournalFileBackend
    except ImportError:  # optuna < 4
        from optuna.storages import JournalFileStorage as JournalFileBackend
    Path(storage).parent.mkdir(parents=True, exist_ok=True)
    del optuna
    return JournalStorage(JournalFileBackend(str(storage)))


def _val_curve(workdir: Path, seen: int) -> list[tuple[int, float]]:
    path = workdir / "metrics.jsonl"
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines()[seen:]:
        try:
            r = json.loads(line)
        except json.JSONDecodeError:  # a line being written
            break
        rows.append(r)
    return rows


def search(study: Study, out: str | Path, *, trials: int, storage: str, extra: list[str] = (),
           poll_s: float = 2.0, env: dict | None = None, progress: bool = True, pruner=None):
    """Runs `trials` Optuna trials of `study.SEARCH` in this process (start it on as many
    processes / hosts as wanted with the same storage). Each trial is a point like a grid's
    (its own work dir and process); its validation losses are reported as they are logged, and a
    trial the pruner stops is killed (user attribute "pruned_at" = the step). pruner: this
    worker's Optuna pruner (default MedianPruner(3 startup trials, 1 warm-up step)). Returns the
    optuna Study; `search_summary` says what became of each trial."""
    import optuna
    if not study.search:
        raise StudyError(f"{study.path}: --search needs a SEARCH dict in the study")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ostudy = optuna.create_study(study_name=study.name, storage=make_storage(storage),
                                 load_if_exists=True, direction="minimize",
                                 pruner=pruner or optuna.pruners.MedianPruner(
                                     n_startup_trials=3, n_warmup_steps=1))

    def objective(trial):
        point = _suggest(trial, study.search)
        wd = out / point_name(point)
        trial.set_user_attr("workdir", str(wd))
        if (wd / RESULT_FILE).exists():
            return _objective_value(study, json.loads((wd / RESULT_FILE).read_text()))
        wd.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "posebert_jax.sweeps.sweep", "_point", "--config", study.base,
               "--workdir", str(wd), "--name", wd.name, "--point", json.dumps(point),
               "--set", *point_overrides(study, point, list(extra))]
        with (wd / LOG_FILE).open("a") as log:
            proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                    env={**os.environ, **(env or {})})
            seen, reported = 0, set()
            running = True
            while running:
                running = proc.poll() is None
                if running:
                    time.sleep(poll_s)
                # after the exit too: the rows logged since the last poll are reported as well
                new = _val_curve(wd, seen)
                seen += len(new)
                for r in new:
                    if r.get("kind") == "val" and r["step"] not in reported:
                        reported.add(r["step"])
                        trial.report(r["loss"], r["step"])
                        if running and trial.should_prune():
                            proc.terminate()
                            proc.wait()
                            trial.set_user_attr("pruned_at", r["step"])
                            raise optuna.TrialPruned(f"pruned at step {r['step']}")
        if proc.returncode != 0 or not (wd / RESULT_FILE).exists():
            raise RuntimeError(f"trial {trial.number} failed (exit {proc.returncode}); see {wd / LOG_FILE}")
        return _objective_value(study, json.loads((wd / RESULT_FILE).read_text()))

    ostudy.optimize(objective, n_trials=trials, catch=(RuntimeError,), show_progress_bar=progress)
    return ostudy


def search_summary(ostudy) -> str:
    """One line per trial (number, state, value or the step it was pruned at, work dir), then the
    counts by state: what `sweep --search` prints at the end."""
    lines, counts = [], {}
    for t in ostudy.trials:
        state = t.state.name
        counts[state] = counts.get(state, 0) + 1
        # (Optuna records a pruned trial's last reported loss as its value: the state decides)
        what = (f"pruned at step {t.user_attrs['pruned_at']}" if "pruned_at" in t.user_attrs else
                f"value {t.value:.5g}" if t.value is not None else "")
        lines.append(f"trial {t.number}: {state} {what} {t.params} "
                     f"({t.user_attrs.get('workdir', '-')})".replace("  ", " "))
    lines.append(f"{len(ostudy.trials)} trials: " + ", ".join(f"{n} {s.lower()}"
                                                          for s, n in sorted(counts.items())))
    return "\n".join(lines)


def _objective_value(study: Study, result: dict) -> float:
    key = study.objective
    if key in result and result[key] is not None:
        return float(result[key])
    task, _, metric = key.partition(":")  # e.g. "test_fill:mpjpe"
    return float(result["scores"][task]["posebert"][metric])


# ------------------------------------------------------------------------------ the CLI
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


def main(args) -> int:
    study = load_study(args.study)
    out = Path(args.out or Path("runs") / "sweeps" / study.name)
    extra = list(args.overrides) + ([f"train.steps={args.steps}"] if args.steps else [])
    if args.search:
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
    check_points(study, extra)
    if args.print_commands and study.search and not study.points:
        # adaptive trials have no fixed list: print the command of one search worker (start it on
        # as many processes / hosts as wanted; they share the study through the storage)
        worker = ["posebert-jax", "sweep", str(study.path), "--out", str(out), "--search",
                  str(max(args.search, 1)), "--storage", args.storage or str(out / "optuna.journal"),
                  "--no-progress"] + (["--set", *args.overrides] if args.overrides else []) + (
                  ["--steps", str(args.steps)] if args.steps else [])
        print(shlex.join(worker))
        return 0
    if args.print_commands:
        try:
            for p in study.points:
                print(train_command(study, p, out / point_name(p), extra), flush=True)
        except BrokenPipeError:  # piped into head
            sys.stderr.close()
        return 0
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


def _point_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m posebert_jax.sweeps.sweep _point")
    p.add_argument("--config", required=True)
    p.add_argument("--workdir", required=True)
    p.add_argument("--name", default="")
    p.add_argument("--point", default="{}")
    p.add_argument("--set", dest="overrides", nargs="*", default=[])
    a = p.parse_args(argv)
    import logging
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("absl").setLevel(logging.WARNING)
    res = run_point(a.config, a.overrides, a.workdir, name=a.name, point=json.loads(a.point))
    print(json.dumps({k: v for k, v in res.items() if k != "scores"}, default=str))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "_point":
        sys.exit(_point_main(sys.argv[2:]))
    if len(sys.argv) > 1 and sys.argv[1] == "_group":
        sys.exit(_group_main(sys.argv[2:]))
    sys.exit("usage: posebert-jax sweep STUDY.py (this module's entry point is internal)")
