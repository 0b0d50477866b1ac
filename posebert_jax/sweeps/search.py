"""Optuna search over a study's `SEARCH` space, each trial a point like a grid's (its own work dir
and worker process), pruned on its validation losses as they are logged.

    SEARCH = {"optim.lr": ("log", 3e-4, 3e-3), "model.depth": ("int", 2, 6),
              "model.dim": ("cat", [64, 128, 192]), "mask.noise_prob": ("float", 0.2, 1.0)}
    OBJECTIVE = "best_val_loss"   # a sweep_result.json key, or "<split>_<task>:<metric>" of its scores

(as in `experiments/search_lafan.py`). Workers on several processes or hosts share one Optuna
study through the storage (a journal file on a shared file system, or a database URL). Needs the
optional extra: pip install 'posebert-jax[sweep]'.

A search killed mid-trial leaves that trial RUNNING in the storage: the next search on the same
host completes it from its point's sweep result, or fails it and asks for its parameters again
(the point then resumes from its checkpoints). A journal whose last line was torn by a kill is
cut back to its last whole line (the whole file is kept next to it as `.torn`) before Optuna
appends to it.
"""
from __future__ import annotations

import os
import shutil
import socket
import sys
import time
from pathlib import Path

from posebert_jax.sweeps.processes import start_child, stop_child, wait_child, wait_until_free
from posebert_jax.sweeps.results import (LOG_FILE, is_finished, metric_rows, read_result,
                                         result_problem, set_aside_damaged)
from posebert_jax.sweeps.runner import point_command
from posebert_jax.sweeps.studies import Study, StudyError, point_name, point_overrides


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
    if "://" in storage:
        return storage
    from optuna.storages import JournalStorage
    try:
        from optuna.storages.journal import JournalFileBackend
    except ImportError:  # optuna < 4
        from optuna.storages import JournalFileStorage as JournalFileBackend
    Path(storage).parent.mkdir(parents=True, exist_ok=True)
    repair_journal(Path(storage))
    return JournalStorage(JournalFileBackend(str(storage)))


def repair_journal(path: Path) -> Path | None:
    """Cuts a journal file whose last line has no newline (a writer killed mid-line) back to its
    last whole line, under the journal's own lock, after copying the whole file to PATH.torn;
    returns that copy (None when the file was whole). Optuna would otherwise append its next
    record to the torn line and lose both."""
    from optuna.storages.journal import JournalFileSymlinkLock
    if not path.is_file() or path.stat().st_size == 0:
        return None
    lock = JournalFileSymlinkLock(str(path))
    lock.acquire()
    try:
        data = path.read_bytes()
        if data.endswith(b"\n"):
            return None
        keep = data.rfind(b"\n") + 1
        copy = path.with_name(path.name + ".torn")
        shutil.copyfile(path, copy)
        with open(path, "r+b") as f:
            f.truncate(keep)
            f.flush()
            os.fsync(f.fileno())
        print(f"{path}: its last line was torn ({len(data) - keep} bytes, a writer killed "
              f"mid-record): cut back to the last whole record; the whole file is kept as "
              f"{copy}", file=sys.stderr, flush=True)
        return copy
    finally:
        lock.release()


def _objective_value(study: Study, result: dict) -> float:
    key = study.objective
    if key in result and result[key] is not None:
        return float(result[key])
    task, _, metric = key.partition(":")  # e.g. "test_fill:mpjpe"
    return float(result["scores"][task]["posebert"][metric])


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _orphaned(trial) -> bool:
    """A RUNNING trial whose search process (recorded in "worker") was on this host and is gone;
    one run from another host cannot be told from a live one, and is left alone."""
    w = trial.user_attrs.get("worker")
    return (isinstance(w, dict) and w.get("host") == socket.gethostname()
            and isinstance(w.get("pid"), int) and w["pid"] != os.getpid() and not _alive(w["pid"]))


def adopt_orphans(ostudy, study: Study) -> list[str]:
    """Settles the RUNNING trials left by a killed search on this host: completed from their
    point's sweep result, else failed and their parameters asked again. Returns one line each."""
    from optuna.trial import TrialState
    storage, said = ostudy._storage, []
    for t in ostudy.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if not _orphaned(t):
            continue
        wd = Path(t.user_attrs.get("workdir", ""))
        wait_until_free(wd, _say)  # its point may still be saving after the search died
        if is_finished(wd):
            value = _objective_value(study, read_result(wd))
            storage.set_trial_state_values(t._trial_id, TrialState.COMPLETE, [value])
            said.append(f"trial {t.number}: its search was killed; completed from {wd}")
        else:
            storage.set_trial_state_values(t._trial_id, TrialState.FAIL)
            ostudy.enqueue_trial(t.params, user_attrs={"retry_of": t.number})
            said.append(f"trial {t.number}: its search was killed before {wd} finished; "
                        f"failed, its parameters asked again")
    for line in said:
        _say(line)
    return said


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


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
    adopt_orphans(ostudy, study)

    def objective(trial):
        point = _suggest(trial, study.search)
        wd = out / point_name(point)
        trial.set_user_attr("workdir", str(wd))
        trial.set_user_attr("worker", {"host": socket.gethostname(), "pid": os.getpid()})
        problem = result_problem(wd)
        if problem:
            _say(f"{problem}; moved to {set_aside_damaged(wd)}, running the trial's point again")
        wait_until_free(wd, _say)
        if is_finished(wd):
            return _objective_value(study, read_result(wd))
        wd.mkdir(parents=True, exist_ok=True)
        cmd = point_command(study.base, wd, point, point_overrides(study, point, list(extra)),
                            split=study.split)
        with (wd / LOG_FILE).open("a") as log:
            proc = start_child(cmd, log, env)
            try:
                seen, reported = 0, set()
                running = True
                while running:
                    running = proc.poll() is None
                    if running:
                        time.sleep(poll_s)
                    # after the exit too: the rows logged since the last poll are reported too
                    new = metric_rows(wd, seen)
                    seen += len(new)
                    for r in new:
                        if r.get("kind") == "val" and r["step"] not in reported:
                            reported.add(r["step"])
                            trial.report(r["loss"], r["step"])
                            if running and trial.should_prune():
                                stop_child(proc)
                                wait_child(proc)
                                trial.set_user_attr("pruned_at", r["step"])
                                raise optuna.TrialPruned(f"pruned at step {r['step']}")
            finally:
                if proc.poll() is None:  # Ctrl-C or an error here: the point stops too
                    stop_child(proc)
                wait_child(proc)
        if proc.returncode != 0 or not is_finished(wd):
            raise RuntimeError(f"trial {trial.number} failed (exit {proc.returncode}); see {wd / LOG_FILE}")
        return _objective_value(study, read_result(wd))

    ostudy.optimize(objective, n_trials=trials, catch=(RuntimeError,), show_progress_bar=progress)
    return ostudy


def search_summary(ostudy) -> str:
    """One line per trial (number, state, value or the step it was pruned at, work dir), then the
    counts by state: what `sweep --search` prints at the end."""
    lines, counts = [], {}
    for t in ostudy.trials:
        state = t.state.name
        counts[state] = counts.get(state, 0) + 1
        # Optuna records a pruned trial's last reported loss as its value: the state decides
        what = (f"pruned at step {t.user_attrs['pruned_at']}" if "pruned_at" in t.user_attrs else
                f"value {t.value:.5g}" if t.value is not None else "")
        lines.append(f"trial {t.number}: {state} {what} {t.params} "
                     f"({t.user_attrs.get('workdir', '-')})".replace("  ", " "))
    lines.append(f"{len(ostudy.trials)} trials: " + ", ".join(f"{n} {s.lower()}"
                                                          for s, n in sorted(counts.items())))
    return "\n".join(lines)
