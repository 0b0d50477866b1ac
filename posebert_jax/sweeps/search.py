"""Optuna search over a study's `SEARCH` space, each trial a point like a grid's (its own work dir
and worker process), pruned on its validation losses as they are logged.

    SEARCH = {"optim.lr": ("log", 3e-4, 3e-3), "model.depth": ("int", 2, 6),
              "model.dim": ("cat", [64, 128, 192]), "mask.noise_prob": ("float", 0.2, 1.0)}
    OBJECTIVE = "best_val_loss"   # a sweep_result.json key, or "<split>_<task>:<metric>" of its scores

(as in `experiments/search_lafan.py`). Workers on several processes or hosts share one Optuna
study through the storage (a journal file on a shared file system, or a database URL). Needs the
optional extra: pip install 'posebert-jax[sweep]'.
"""
from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

from posebert_jax.sweeps.results import LOG_FILE, RESULT_FILE, metric_rows, read_result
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
    return JournalStorage(JournalFileBackend(str(storage)))


def _objective_value(study: Study, result: dict) -> float:
    key = study.objective
    if key in result and result[key] is not None:
        return float(result[key])
    task, _, metric = key.partition(":")  # e.g. "test_fill:mpjpe"
    return float(result["scores"][task]["posebert"][metric])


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
            return _objective_value(study, read_result(wd))
        wd.mkdir(parents=True, exist_ok=True)
        cmd = point_command(study.base, wd, point, point_overrides(study, point, list(extra)))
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
                new = metric_rows(wd, seen)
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
