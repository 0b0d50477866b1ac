"""Orbax checkpoints of a training run: model parameters, optimizer state, step, data-iterator
state and the resolved config, every N steps, keeping the last k plus the best by validation loss.

Layout under a work dir::

    workdir/checkpoints/<step>/{state,data,config,metrics}   last `keep` checkpoints
    workdir/best/<step>/{state,data,config,metrics}          the one with the lowest val loss

A checkpoint that fails to restore (truncated, corrupted, or made by an incompatible config)
raises `CheckpointError` naming the folder; nothing is written before a restore has succeeded,
so a bad checkpoint is never overwritten by the run that tried to read it.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

log = logging.getLogger(__name__)


class CheckpointError(RuntimeError):
    """A checkpoint folder that cannot be restored into the current run."""


def _abstract(tree):
    return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)


class RunCheckpointer:
    """Saves and restores (state pytree, data-iterator state, config dict) for one work dir.

    `state` is any pytree of arrays (params, optimizer state, step); `data_state` and `config`
    are JSON-serialisable dicts.
    """

    def __init__(self, workdir: str | Path, *, keep: int = 3, keep_best: bool = True,
                 read_only: bool = False):
        self.workdir = Path(workdir).absolute()
        # A reader (evaluate on a running work dir) must not clean up a save in flight.
        opts = (dict(create=False, read_only=True, enable_async_checkpointing=False,
                     cleanup_tmp_directories=False) if read_only else
                dict(create=True, enable_async_checkpointing=False, cleanup_tmp_directories=True))
        self._last = ocp.CheckpointManager(
            self.workdir / "checkpoints", options=ocp.CheckpointManagerOptions(max_to_keep=keep, **opts))
        self._best = None
        if keep_best:
            self._best = ocp.CheckpointManager(
                self.workdir / "best",
                options=ocp.CheckpointManagerOptions(
                    max_to_keep=1, best_fn=lambda m: float(m["val_loss"]), best_mode="min", **opts))
        self.best_val_loss = self._read_best_val_loss()

    # ------------------------------------------------------------------ saving
    @staticmethod
    def _args(state, data_state, config, metrics):
        return ocp.args.Composite(
            state=ocp.args.StandardSave(state),
            data=ocp.args.JsonSave(data_state if data_state is not None else {}),
            config=ocp.args.JsonSave(config),
            metrics=ocp.args.JsonSave(metrics or {}),
        )

    def save(self, step: int, state, *, data_state: dict | None, config: dict,
             metrics: dict | None = None, force: bool = False) -> None:
        if step in self._last.all_steps():
            return
        if not self._last.save(step, args=self._args(state, data_state, config, metrics), force=force):
            raise CheckpointError(f"{self._last.directory}: Orbax refused to save step {step} "
                                  f"(latest saved: {self._last.latest_step()})")
        self._last.wait_until_finished()

    def save_if_best(self, step: int, state, *, val_loss: float, data_state, config) -> bool:
        """Saves into best/ when `val_loss` beats every earlier one. Returns whether it did."""
        if self._best is None or not np.isfinite(val_loss):
            return False
        if self.best_val_loss is not None and val_loss >= self.best_val_loss:
            return False
        metrics = {"val_loss": float(val_loss), "step": int(step)}
        self._best.save(step, args=self._args(state, data_state, config, metrics),
                        metrics=metrics, force=True)
        self._best.wait_until_finished()
        self.best_val_loss = float(val_loss)
        return True

    # --------------------------------------------------------------- restoring
    def latest_step(self) -> int | None:
        return self._last.latest_step()

    def best_step(self) -> int | None:
        return None if self._best is None else self._best.latest_step()

    def _read_best_val_loss(self):
        step = self.best_step()
        if step is None:
            return None
        try:
            m = self._best.restore(step, args=ocp.args.Composite(metrics=ocp.args.JsonRestore()))
            return float(m["metrics"]["val_loss"])
        except Exception as e:  # never let a new best silently replace (delete) a damaged one
            raise CheckpointError(f"{self.workdir / 'best' / str(step)}: cannot read the best "
                                  f"checkpoint's metrics ({type(e).__name__}: {e}); move it away "
                                  f"to continue") from e

    def restore(self, state_like, *, step: int | None = None, best: bool = False,
                config: dict | None = None) -> tuple[int, Any, dict, dict]:
        """Restores (step, state, data_state, saved_config) shaped like `state_like`.

        `config`, when given, is compared with the saved one on every key except those in
        `RESUMABLE_CHANGES` (run length and time limit, logging / eval / save intervals, early-stop
        patience, reader threads and workers, checkpoint retention); under a cosine schedule
        without `optim.decay_steps`, train.steps must not change either. A mismatch is a
        CheckpointError listing the differences.
        """
        mngr = self._best if best else self._last
        if mngr is None:
            raise CheckpointError(f"{self.workdir}: no best/ checkpoints are kept by this run")
        step = mngr.latest_step() if step is None else step
        folder = Path(mngr.directory) / str(step)
        if step is None:
            raise CheckpointError(f"{mngr.directory}: no checkpoint to restore")
        try:
            meta = mngr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore()))
            saved_config = meta["config"]
        except Exception as e:
            raise CheckpointError(f"{folder}: cannot read the saved config ({type(e).__name__}: {e})") from e
        if config is not None:
            _check_compatible(folder, saved_config, config)
        try:
            out = mngr.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(_abstract(state_like)),
                data=ocp.args.JsonRestore()))
        except Exception as e:
            raise CheckpointError(
                f"{folder}: checkpoint is corrupted or does not match this model "
                f"({type(e).__name__}: {str(e)[:500]})") from e
        restored = out["state"]
        bad = [jax.tree_util.keystr(p) for p, x in jax.tree_util.tree_leaves_with_path(restored)
               if np.issubdtype(np.asarray(x).dtype, np.floating) and not np.all(np.isfinite(x))]
        if bad:
            raise CheckpointError(f"{folder}: checkpoint holds non-finite values in {bad[:5]}")
        return int(step), restored, dict(out["data"] or {}), saved_config

    def close(self):
        self._last.close()
        if self._best is not None:
            self._best.close()


# Keys that may change between a run and its resumption: they do not change what the saved
# state means (how long to train, how often to log/evaluate/save, how many readers).
RESUMABLE_CHANGES = ("name", "train.steps", "train.time_limit_s", "train.log_every",
                     "train.eval_every", "train.early_stop_patience", "train.num_workers",
                     "data.read_threads", "data.prefetch_batches", "ckpt.every", "ckpt.keep",
                     "ckpt.keep_best", "ckpt.resume")


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.update(_flatten(v, key + ".") if isinstance(v, dict) else {key: v})
    return out


def _check_compatible(folder: Path, saved: dict, current: dict) -> None:
    a, b = _flatten(saved), _flatten(current)
    diffs = [f"{k}: checkpoint {a.get(k)!r} vs now {b.get(k)!r}" for k in sorted(set(a) | set(b))
             if k not in RESUMABLE_CHANGES and json.dumps(a.get(k)) != json.dumps(b.get(k))]
    # A cosine schedule whose horizon is train.steps would bend differently after a resume.
    if (b.get("optim.schedule") == "cosine" and not b.get("optim.decay_steps")
            and a.get("train.steps") != b.get("train.steps")):
        diffs.append(f"train.steps: checkpoint {a.get('train.steps')!r} vs now "
                     f"{b.get('train.steps')!r} changes the cosine schedule (set optim.decay_steps "
                     f"to train longer with the same schedule)")
    if diffs:
        raise CheckpointError(f"{folder}: checkpoint was made by an incompatible config: " + "; ".join(diffs))
