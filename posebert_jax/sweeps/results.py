"""What a point's work dir tells the sweep: its test-split scores, its `sweep_result.json`, the
metric rows logged so far, and whether its training reached the end."""
from __future__ import annotations

import functools
import json
import os
from pathlib import Path

from posebert_jax.common.files import atomic_write

RESULT_FILE = "sweep_result.json"   # present = the point is finished (scored)
LOG_FILE = "sweep.log"              # the point's process output


def write_result(workdir: Path, result: dict) -> None:
    # default=str: a value JSON has no type for (a numpy scalar, a Path) is written as its text
    # rather than failing a point that trained for hours
    atomic_write(workdir / RESULT_FILE, json.dumps(result, indent=2, default=str) + "\n")


def read_result(workdir: Path) -> dict:
    return json.loads((workdir / RESULT_FILE).read_text())


def result_problem(workdir: Path) -> str:
    """'' when workdir/sweep_result.json is missing or a readable result; else one line naming
    the file and what is wrong with it (a damaged file means the point is not finished)."""
    path = Path(workdir) / RESULT_FILE
    if not path.exists():
        return ""
    try:
        r = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as e:
        return f"{path}: unreadable sweep result ({type(e).__name__}: {e})"
    if not isinstance(r, dict):
        return f"{path}: a sweep result is a JSON object, got {type(r).__name__}"
    return ""


def is_finished(workdir: Path) -> bool:
    """Whether the point in `workdir` has a readable sweep result."""
    return (Path(workdir) / RESULT_FILE).exists() and not result_problem(workdir)


def set_aside_damaged(workdir: Path) -> Path:
    """Moves a damaged sweep_result.json to sweep_result.json.damaged (kept, for a look) so the
    point runs again; returns the new path."""
    path = Path(workdir) / RESULT_FILE
    aside = path.with_name(RESULT_FILE + ".damaged")
    os.replace(path, aside)
    return aside


def metric_rows(workdir: Path, skip: int = 0) -> list[dict]:
    """The rows of workdir/metrics.jsonl after the first `skip` lines, while the run may still be
    writing it: a torn last line ends the list (read again later)."""
    path = workdir / "metrics.jsonl"
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines()[skip:]:
        try:
            r = json.loads(line)
        except json.JSONDecodeError:  # a line being written
            break
        rows.append(r)
    return rows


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


def score_workdir(workdir: str | Path, *, splits=("val",)) -> dict:
    """Denoise / fill metrics on `splits` (validation by default: a sweep chooses on them) of a
    trained work dir (best checkpoint), for tables; Savitzky-Golay and the median tuned on the
    store's validation split (`tasks.tune_baselines`, once per store and process), so every
    point's baseline columns are the tuned ones the reports print.

    Uses evaluate.evaluate_sequences on whole sequences; a model trained on every k-th frame
    (data.frame_step = k) is run on the k interleaved phases of each window of T*k frames, so its
    scores are at the store's frame rate like every other point's.
    """
    from posebert_jax.data.store import MotionStore
    from posebert_jax.evaluation.evaluate import DENOISE, FILL, SequenceModel, split_rotmats
    from posebert_jax.evaluation.tasks import score_task
    from posebert_jax.training.train import load_trained
    trainer, params, cfg = load_trained(workdir)
    store = MotionStore.open(cfg.data.store)
    predict = functools.partial(trainer.predict, params)
    step = int(cfg.data.frame_step)
    window = cfg.data.window * step
    if step > 1:
        predict = _dilated_predict(predict, step)
    model = SequenceModel(predict, window)
    tuning = _store_tuning(str(store.path))
    out = {}
    for split in splits:
        if split not in store.splits:
            continue
        seqs = split_rotmats(store, split)
        for task in (DENOISE, FILL):
            out[f"{split}_{task.name}"] = score_task(seqs, store.skeleton, task, model=model,
                                                     tuning=tuning)
    return out


@functools.lru_cache(maxsize=4)
def _store_tuning(store_path: str) -> dict:
    """`tune_baselines` of a store (rotation models: no placement), once per process."""
    from posebert_jax.data.store import MotionStore
    from posebert_jax.evaluation.tasks import tune_baselines
    return tune_baselines(MotionStore.open(store_path), tasks=("denoise", "fill"))
