"""Running a study's points: each unfinished point in its own process (`posebert_jax.sweeps.worker`),
`jobs` at a time or vmapped groups of points that differ only in values one program may vary.

Every point runs in its own work dir, `OUT/<point_name(overrides)>`, where the worker trains it
(resuming an interrupted run exactly from its latest checkpoint) and writes its test-split scores
to `sweep_result.json`. A dir holding that file is finished and skipped, or reported "stale" and
left alone when the study now resolves to another config (e.g. after a preset changed); a damaged
one is set aside (`sweep_result.json.damaged`) and the point runs again. A work dir that a live
process holds (a point left running by a killed sweep, or another sweep of the same study) is
waited for, then skipped when that process finished it.
"""
from __future__ import annotations

import dataclasses
import json
import shlex
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from posebert_jax.sweeps.processes import (BUSY_EXIT, end_children, start_child, wait_child,
                                           wait_until_free)
from posebert_jax.sweeps.results import LOG_FILE, is_finished, result_problem, set_aside_damaged
from posebert_jax.sweeps.studies import Study, point_name, point_overrides

WORKER_MODULE = "posebert_jax.sweeps.worker"


def point_command(config: str, workdir: Path, point: dict, overrides: list[str], *,
                  split: str = "val") -> list[str]:
    """The argv of the worker process that trains one point in `workdir` (named after the dir)
    and scores it on `split`."""
    return [sys.executable, "-m", WORKER_MODULE, "point", "--config", config,
            "--workdir", str(workdir), "--name", workdir.name, "--split", split,
            "--point", json.dumps(point, default=repr), "--set", *overrides]


def group_command(config: str, spec: list[dict], *, split: str = "val") -> list[str]:
    """The argv of the worker process that trains one vmapped group: spec = [{"workdir", "name",
    "point", "overrides"}, ...], one entry a member."""
    return [sys.executable, "-m", WORKER_MODULE, "group", "--config", config, "--split", split,
            "--spec", json.dumps(spec, default=repr)]


@dataclasses.dataclass
class PointStatus:
    """What became of one point in this run."""
    name: str
    point: dict
    workdir: Path
    status: str             # "done" | "skipped" | "stale" | "failed"
    seconds: float = 0.0
    error: str = ""         # why it failed or is stale; for a skipped point, a note


def _tail(path: Path, n: int = 6) -> str:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    return " | ".join(line.strip() for line in lines[-n:] if line.strip())


def stale_reason(study: Study, point: dict, workdir: Path, extra: list[str] = ()) -> str:
    """'' when a finished point's saved config.json is what the study resolves to now (on the
    keys a resume may not change), else those differences: its result was made by another recipe
    (e.g. the preset changed since), so skipping it would mix recipes in one table."""
    saved = workdir / "config.json"
    if not saved.exists():
        return ""
    from posebert_jax.config.loading import apply_overrides, load_config, to_dict
    from posebert_jax.data.derived import resolve_model_config
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.checkpoint import config_differences
    cfg = apply_overrides(load_config(study.base), point_overrides(study, point, extra))
    try:  # the saved config holds the model sizes resolved from the store, as training does
        store = MotionStore.open(cfg.data.store)
    except Exception:  # noqa: BLE001 -- no store here (e.g. aggregating elsewhere): cannot tell
        return ""
    cfg = dataclasses.replace(cfg, model=resolve_model_config(cfg, store))
    diffs = config_differences(json.loads(saved.read_text()), to_dict(cfg))
    return "; ".join(diffs)


def _finished_status(study: Study, point: dict, workdir: Path, extra: list[str]) -> PointStatus:
    why = stale_reason(study, point, workdir, extra)
    return PointStatus(workdir.name, point, workdir, "stale" if why else "skipped",
                       error=f"finished under another config ({why}); move {workdir} away to "
                             f"retrain it" if why else "")


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _sort_out(study: Study, out: Path, only: list[str] | None,
              extra: list[str]) -> tuple[dict[str, PointStatus], list[dict]]:
    """(statuses of the finished points, the unfinished points to run), both limited to `only`
    (point names or labels)."""
    statuses, todo = {}, []
    for p in study.points:
        name = point_name(p)
        if only and name not in only and study.label(p) not in only:
            continue
        problem = result_problem(out / name)
        if problem:
            aside = set_aside_damaged(out / name)
            _say(f"{problem}; moved to {aside}, running the point again")
        if is_finished(out / name):
            statuses[name] = _finished_status(study, p, out / name, extra)
        else:
            todo.append(p)
    return statuses, todo


def _in_study_order(study: Study, statuses: dict[str, PointStatus]) -> list[PointStatus]:
    return [statuses[point_name(p)] for p in study.points if point_name(p) in statuses]


def _report(bar, s: PointStatus) -> None:
    bar.update(1)
    bar.write(f"{s.name}: {s.status} in {s.seconds:.0f}s" + (f" ({s.error})" if s.error else ""))


def _call_logged(cmd: list[str], log_path: Path, header: str, env: dict | None) -> tuple[int, float]:
    """Runs `cmd` with its output appended to `log_path` after a header line: (exit code, s)."""
    t0 = time.perf_counter()
    with log_path.open("a") as log:
        log.write(f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} {header}\n")
        log.flush()
        rc = wait_child(start_child(cmd, log, env))
    return rc, time.perf_counter() - t0


# tries of a point whose work dir another process took between our look and the child's start
_BUSY_TRIES = 3


def _launch_point(study: Study, point: dict, workdir: Path, extra: list[str],
                  env: dict | None = None) -> PointStatus:
    name = workdir.name
    workdir.mkdir(parents=True, exist_ok=True)
    log_path = workdir / LOG_FILE
    cmd = point_command(study.base, workdir, point, point_overrides(study, point, extra),
                        split=study.split)
    rc, dt = BUSY_EXIT, 0.0
    for _ in range(_BUSY_TRIES):
        holder = wait_until_free(workdir, _say)
        if holder and is_finished(workdir):
            return PointStatus(name, point, workdir, "skipped", dt,
                               f"finished by {holder} while this sweep waited")
        rc, dt = _call_logged(cmd, log_path, shlex.join(cmd), env)
        if rc != BUSY_EXIT:
            break
    if rc == 0 and is_finished(workdir):
        return PointStatus(name, point, workdir, "done", dt)
    return PointStatus(name, point, workdir, "failed", dt,
                       f"exit {rc}; {log_path}: {_tail(log_path, 3)}")


def run_study(study: Study, out: str | Path, *, jobs: int = 1, extra: list[str] = (),
              only: list[str] | None = None, progress: bool = True,
              env: dict | None = None) -> list[PointStatus]:
    """Runs every unfinished point of `study` under `out`, `jobs` processes at a time.

    Finished points (sweep_result.json present) are skipped, or reported "stale" and left alone
    when their saved config differs from what the study resolves to now (`stale_reason`);
    interrupted ones resume from their checkpoints; a failing point is reported in the returned
    list and the others go on. env: variables added to each point's process environment.
    """
    from tqdm.auto import tqdm
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    statuses, todo = _sort_out(study, out, only, list(extra))
    bar = tqdm(total=len(todo), disable=not progress, desc=f"sweep {study.name}", unit="point")
    pool, futures = ThreadPoolExecutor(max_workers=max(1, int(jobs))), []
    try:
        futures += [pool.submit(_launch_point, study, p, out / point_name(p), list(extra), env)
                   for p in todo]
        for f in futures:
            s = f.result()
            statuses[s.name] = s
            _report(bar, s)
    except BaseException:  # Ctrl-C, an error here: the children (own groups) must stop too
        for f in futures:
            f.cancel()
        end_children()
        raise
    finally:
        pool.shutdown(wait=True)
        bar.close()
    return _in_study_order(study, statuses)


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
    for p in group:
        wait_until_free(out / point_name(p), _say)
    left = [p for p in group if not is_finished(out / point_name(p))]
    if len(left) < len(group):  # finished by another process meanwhile
        return [PointStatus(point_name(p), p, out / point_name(p), "skipped", 0.0,
                            "finished by another process while this sweep waited")
                for p in group if p not in left] + (
                    _launch_group(study, left, out, extra, env) if left else [])
    wds = [out / point_name(p) for p in group]
    for wd in wds:
        wd.mkdir(parents=True, exist_ok=True)
    spec = [{"workdir": str(wd), "name": wd.name, "point": p,
             "overrides": point_overrides(study, p, extra)} for p, wd in zip(group, wds)]
    log_path = wds[0] / LOG_FILE  # the group's one process writes one log, in its first dir
    rc, dt = _call_logged(group_command(study.base, spec, split=study.split), log_path,
                          f"vmapped group of {len(group)}: {[wd.name for wd in wds]}", env)
    for wd in wds[1:]:
        (wd / LOG_FILE).write_text(f"trained in a vmapped group; log: {log_path}\n")
    return [PointStatus(wd.name, p, wd, "done", dt) if rc == 0 and is_finished(wd)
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
    statuses, todo = _sort_out(study, out, only, list(extra))
    groups = vmap_groups(study, todo, k, list(extra))
    bar = tqdm(total=len(todo), disable=not progress, desc=f"sweep {study.name} (vmap {k})", unit="point")
    try:
        for g in groups:
            for s in _launch_group(study, g, out, list(extra), env):
                statuses[s.name] = s
                _report(bar, s)
    except BaseException:
        end_children()
        raise
    finally:
        bar.close()
    return _in_study_order(study, statuses)
