"""Checkpoints of a training run, checksummed when written and verified before every restore.

Layout under a work dir::

    workdir/checkpoints/<step>/   the last `keep` checkpoints
    workdir/best/<step>/          the best by validation loss (the one the newest checkpoint names;
                                  the loop writes a new best just before the checkpoint that names it)

and inside each step folder::

    state/          Orbax pytree: {"params", "opt_state", "step"}
    run.json        the loop's state (step, best so far, early-stop count, ...), data iterator
    config.json     the resolved config
    MANIFEST.json   size + sha256 of every other file; written last

A step folder is built as a hidden `.<step>.partial` and renamed into place once its manifest is
on disk, so a folder named `<step>` is complete. `restore` re-hashes every file first: a flipped
bit, a zeroed block or a truncated file is a `CheckpointError` naming the folder and file, and
nothing is read from it. The training loop then falls back to the newest intact checkpoint
(`restore_newest`), moving the damaged folder aside to `<step>.damaged` (kept, never deleted).
A folder without a manifest (written before checkpoints carried checksums) cannot be verified and
is refused, with that reason.

With `background=True` (`ckpt.background`, one process) `save` copies the state to host memory
and returns; one writer thread then writes the folder exactly as above, and the prunes queued
after it, in order, while the steps go on. `wait` (called before the loop returns, on a signal,
and by every restore) blocks until they are on disk and raises the first error of any of them;
after an error the writer runs nothing more, as a process that died there would.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from posebert_jax.common.files import flatten, fsync_dir, read_json, write_json
from posebert_jax.config.loading import to_dict
from posebert_jax.config.sections import Config
from posebert_jax.training import parallel

log = logging.getLogger(__name__)

MANIFEST = "MANIFEST.json"
FORMAT = "posebert-jax checkpoint"
VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint folder that cannot be written, verified or restored into the current run."""


class Restored(NamedTuple):
    step: int
    state: Any          # pytree shaped like the `state_like` given to restore
    run: dict           # run.json: {"loop": ..., "iterator": ...}
    config: dict        # the config the checkpoint was saved with
    folder: Path


def _ocp():
    """orbax.checkpoint, imported at the first save or restore (~0.5 s a fresh run does not
    spend before its first step; a background save imports it on the writer thread)."""
    import orbax.checkpoint as ocp
    return ocp


def host_copy(tree):
    """A NumPy copy of every jax.Array leaf (the next step donates those buffers); NumPy leaves,
    which nothing donates, are kept as they are."""
    return jax.tree.map(lambda x: np.array(x) if isinstance(x, jax.Array) else x, tree)


def _abstract(tree):
    return jax.tree.map(_ocp().utils.to_shape_dtype_struct, tree)


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST)


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        digest = hashlib.file_digest(f, "sha256").hexdigest()
        os.fsync(f.fileno())  # the bytes hashed are the bytes on disk
    return digest


# Write points of a save, module functions so tests can inject a crash or a full disk at each.
def _write_state(path: Path, tree) -> None:
    ocp = _ocp()
    ocp.Checkpointer(ocp.StandardCheckpointHandler()).save(path, args=ocp.args.StandardSave(tree))


def _write_manifest(folder: Path, step: int) -> None:
    files = {str(p.relative_to(folder)): {"size": p.stat().st_size, "sha256": _sha256(p)}
             for p in _files(folder)}
    for d in sorted({p.parent for p in _files(folder)}, key=lambda d: -len(d.parts)):
        fsync_dir(d)
    write_json(folder / MANIFEST, {"format": FORMAT, "version": VERSION, "step": step, "files": files})


def _commit(partial: Path, final: Path) -> None:
    os.rename(partial, final)
    fsync_dir(final.parent)


def _remove(folder: Path) -> None:
    """Deletes a step folder this module wrote: renamed first, so a kill mid-way leaves no
    half-deleted folder under a step name."""
    gone = folder.with_name(f".{folder.name}.deleting")
    os.rename(folder, gone)
    shutil.rmtree(gone)


def verify(folder: str | Path) -> None:
    """Raises CheckpointError unless every file the manifest lists has its size and sha256."""
    folder = Path(folder)
    if not (folder / MANIFEST).exists():
        raise CheckpointError(
            f"{folder}: no {MANIFEST} (written by a posebert-jax without checkpoint checksums, "
            f"or not a posebert-jax checkpoint): it cannot be verified, so it is not restored; "
            f"train again in a new work dir")
    try:
        manifest = read_json(folder / MANIFEST)
        if manifest.get("format") != FORMAT:
            raise ValueError(f"format {manifest.get('format')!r}, expected {FORMAT!r}")
        files = manifest["files"]
    except (ValueError, KeyError, AttributeError, TypeError) as e:
        raise CheckpointError(f"{folder / MANIFEST}: damaged manifest ({e})") from e
    for rel, want in sorted(files.items()):
        p = folder / rel
        if not p.is_file():
            raise CheckpointError(f"{folder}: damaged: {rel} is missing")
        if p.stat().st_size != want["size"]:
            raise CheckpointError(f"{folder}: damaged: {rel} has {p.stat().st_size} bytes, "
                                  f"{want['size']} were written")
        if _sha256(p) != want["sha256"]:
            raise CheckpointError(f"{folder}: damaged: {rel} does not match its checksum")


class RunCheckpointer:
    """Writes and reads the step folders of one work dir (see the module docstring).

    `state` is a pytree of arrays (params, optimizer state, step); `run` and `config` are
    JSON-serialisable dicts. A `read_only` one (evaluate on a running work dir) never writes,
    moves or deletes anything.
    """

    def __init__(self, workdir: str | Path, *, keep: int = 3, keep_best: bool = True,
                 read_only: bool = False, background: bool = False):
        self.workdir = Path(workdir).absolute()
        self.keep, self.keep_best, self.read_only = keep, keep_best, read_only
        # The writer thread needs no barrier between processes: one process only.
        self.background = background and not read_only and jax.process_count() == 1
        self._writer: ThreadPoolExecutor | None = None
        self._queued: list[Future] = []
        self._failed: BaseException | None = None  # the writer's first error, raised by wait()
        self._queued_step: int | None = None
        if not read_only and parallel.is_primary():  # leftovers of a killed save or prune
            for kind in ("checkpoints", "best"):
                d = self.workdir / kind
                for p in (d.glob(".*.partial") if d.is_dir() else ()):
                    log.info("removing %s, an unfinished save of an interrupted run", p)
                    shutil.rmtree(p)
                for p in (d.glob(".*.deleting") if d.is_dir() else ()):
                    shutil.rmtree(p)

    def _dir(self, best: bool) -> Path:
        return self.workdir / ("best" if best else "checkpoints")

    def steps(self, *, best: bool = False) -> list[int]:
        """Steps of the complete (renamed into place) folders, ascending; not yet verified."""
        d = self._dir(best)
        return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit()) \
            if d.is_dir() else []

    def folder(self, step: int, *, best: bool = False) -> Path:
        return self._dir(best) / str(step)

    # ------------------------------------------------------------------ saving
    def _queue(self, fn, *args) -> None:
        """Runs fn(*args) on the writer thread after everything queued before it."""
        if self._writer is None:
            self._writer = ThreadPoolExecutor(1, thread_name_prefix="checkpoint-writer")

        def guarded():
            if self._failed is None:  # after an error nothing more is written
                try:
                    fn(*args)
                except BaseException as e:  # noqa: B902 - re-raised by wait() in the caller
                    self._failed = e
        self._queued.append(self._writer.submit(guarded))

    def wait(self) -> None:
        """Blocks until every queued save and prune is on disk; raises the first error of any."""
        queued, self._queued = self._queued, []
        for f in queued:
            f.result()
        if self._failed is not None:
            e, self._failed = self._failed, None
            raise e

    def pending(self) -> int:
        """Queued saves and prunes not finished yet."""
        return sum(not f.done() for f in self._queued)

    def save(self, step: int, state, *, run: dict, config: dict, best: bool = False) -> Path:
        """Writes checkpoints/<step> (or best/<step>), replacing a folder of that step; with
        `background`, queues the write of a host copy of `state` and returns at once."""
        assert not self.read_only
        if self._failed is not None:
            self.wait()  # a queued save failed: raise it here, before anything else is written
        if self.background:
            if step != self._queued_step:  # one step's writes in flight at most (bounded memory)
                self.wait()
            self._queued_step = step
            # the caller's buffers are donated to the next step while this is written
            self._queue(self._write, step, host_copy(state), run, config, best)
            return self.folder(step, best=best)
        return self._write(step, state, run, config, best)

    def _write(self, step: int, state, run: dict, config: dict, best: bool) -> Path:
        final = self.folder(step, best=best)
        partial = final.with_name(f".{step}.partial")
        if parallel.is_primary():  # several processes: one writes the files, all the state
            final.parent.mkdir(parents=True, exist_ok=True)
            if partial.exists():
                shutil.rmtree(partial)
            partial.mkdir()
        parallel.sync(f"save {partial}")
        if jax.process_count() == 1:  # NumPy leaves: Orbax writes them at half the CPU time
            state = jax.tree.map(np.asarray, state)
        try:
            _write_state(partial / "state", parallel.global_tree(state))
        except OSError:
            raise
        except Exception as e:  # Orbax / tensorstore wrap I/O errors in their own types
            raise CheckpointError(f"{partial}: could not write the checkpoint "
                                  f"({type(e).__name__}: {str(e)[:300]})") from e
        if parallel.is_primary():
            write_json(partial / "run.json", run)
            write_json(partial / "config.json", config)
            _write_manifest(partial, step)
            if final.exists():  # e.g. a best/ an interrupted run wrote for the same step
                _remove(final)
            _commit(partial, final)
        parallel.sync(f"commit {final}")
        return final

    def prune(self, *, best_step: int | None) -> None:
        """Keeps the newest `keep` checkpoints and, in best/, only `best_step` (the best the
        newest checkpoint names). Call after a checkpoint has been committed (with `background`,
        queued after the saves before it)."""
        if not parallel.is_primary():
            return
        if self.background:
            self._queue(self._prune, best_step)
            return
        self._prune(best_step)

    def _prune(self, best_step: int | None) -> None:
        for s in self.steps()[:-self.keep]:
            _remove(self.folder(s))
        for s in self.steps(best=True) if self.keep_best else ():
            if s != best_step:
                _remove(self.folder(s, best=True))

    def set_aside(self, folder: Path) -> Path:
        """Renames a damaged step folder to <step>.damaged[.n] (kept for inspection)."""
        assert not self.read_only
        if not parallel.is_primary():
            return folder
        n, dest = 0, folder.with_name(f"{folder.name}.damaged")
        while dest.exists():
            n += 1
            dest = folder.with_name(f"{folder.name}.damaged.{n}")
        os.rename(folder, dest)
        return dest

    # --------------------------------------------------------------- restoring
    def restore(self, state_like, *, step: int | None = None, best: bool = False,
                config: dict | None = None) -> Restored:
        """Verifies, then restores one step folder (default: the newest) shaped like `state_like`.

        `config`, when given, is compared with the saved one on every key except those in
        `RESUMABLE_CHANGES` (run length and time limit, logging / eval / save intervals, early-stop
        patience, reader threads and workers, checkpoint retention); under a cosine schedule
        without `optim.decay_steps`, train.steps must not change either. A mismatch is a
        CheckpointError listing the differences.
        """
        self.wait()  # a queued save of this work dir lands first
        steps = self.steps(best=best)
        if step is None:
            if not steps:
                raise CheckpointError(f"{self._dir(best)}: no checkpoint to restore")
            step = steps[-1]
        folder = self.folder(step, best=best)
        verify(folder)
        try:
            saved_config = read_json(folder / "config.json")
            run = read_json(folder / "run.json")
        except ValueError as e:
            raise CheckpointError(str(e)) from e
        if config is not None:
            _check_compatible(folder, saved_config, config)
        try:
            ocp = _ocp()
            state = ocp.Checkpointer(ocp.StandardCheckpointHandler()).restore(
                folder / "state",
                args=ocp.args.StandardRestore(_abstract(parallel.global_tree(state_like))))
        except Exception as e:
            raise CheckpointError(f"{folder}: checkpoint does not match this model "
                                  f"({type(e).__name__}: {str(e)[:500]})") from e
        bad = [jax.tree_util.keystr(p) for p, x in jax.tree_util.tree_leaves_with_path(state)
               if np.issubdtype(np.asarray(x).dtype, np.floating) and not np.all(np.isfinite(x))]
        if bad:
            raise CheckpointError(f"{folder}: checkpoint holds non-finite values in {bad[:5]}")
        return Restored(int(step), state, run, saved_config, folder)

    def restore_newest(self, state_like, *, config: dict | None = None,
                       best: bool = False) -> tuple[Restored, list[tuple[Path, str]]]:
        """The newest checkpoint that verifies, and the (folder, reason) of the damaged newer
        ones, each logged as a warning. No intact one: a CheckpointError naming them all.
        An incompatible config is an error, not a reason to fall back."""
        self.wait()
        damaged: list[tuple[Path, str]] = []
        for step in reversed(self.steps(best=best)):
            folder = self.folder(step, best=best)
            try:
                verify(folder)
            except CheckpointError as e:
                log.warning("%s", e)
                damaged.append((folder, str(e)))
                continue
            restored = self.restore(state_like, step=step, best=best, config=config)
            if damaged:
                log.warning("falling back to the newest intact checkpoint, %s", folder)
            return restored, damaged
        if not damaged:
            raise CheckpointError(f"{self._dir(best)}: no checkpoint to restore")
        raise CheckpointError("no intact checkpoint to restore: " + "; ".join(r for _, r in damaged)
                              + " (move the damaged folders away to start over)")


# Keys that may change between a run and its resumption: they do not change what the saved
# state means (how long to train, how often to log/evaluate/save, how many readers).
RESUMABLE_CHANGES = ("name", "train.steps", "train.time_limit_s", "train.log_every",
                     "train.eval_every", "train.early_stop_patience", "train.num_workers",
                     "train.devices",
                     "data.read_threads", "data.prefetch_batches", "ckpt.every", "ckpt.keep",
                     "ckpt.keep_best", "ckpt.resume", "ckpt.background")


def _config_defaults() -> dict:
    """Flattened defaults of every config field: the value a key had before it existed."""
    return flatten(to_dict(Config()))


def _check_compatible(folder: Path, saved: dict, current: dict) -> None:
    diffs = config_differences(saved, current)
    if diffs:
        raise CheckpointError(f"{folder}: checkpoint was made by an incompatible config: " + "; ".join(diffs))


def _difference(key: str, saved, now) -> str:
    """One line for a key that differs; a long list (the mean pose: 6 floats per joint) is
    summarised, never printed whole."""
    if isinstance(saved, list) and isinstance(now, list) and max(len(saved), len(now)) > 8:
        if len(saved) != len(now):
            return f"{key}: {len(saved)} values in the checkpoint vs {len(now)} now"
        try:
            gap = max(abs(float(x) - float(y)) for x, y in zip(saved, now))
            what = "the mean pose differs" if key.endswith("mean_pose") else "differs"
            return (f"{key}: {what} ({sum(x != y for x, y in zip(saved, now))} of {len(now)} "
                    f"values, by up to {gap:.3g})")
        except (TypeError, ValueError):
            return f"{key}: differs"
    return f"{key}: checkpoint {saved!r} vs now {now!r}"


def config_differences(saved: dict, current: dict) -> list[str]:
    """What differs between a saved and a current config dict on the keys a resume may not
    change (`RESUMABLE_CHANGES` excepted), one "key: checkpoint X vs now Y" line each."""
    a, b = flatten(saved), flatten(current)
    # A field added to the config after the checkpoint was written is absent from it; new
    # fields default to the old behaviour, so the checkpoint had the default.
    defaults = _config_defaults()
    a.update({k: defaults[k] for k in b if k not in a and k in defaults})
    diffs = [_difference(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b))
             if k not in RESUMABLE_CHANGES and json.dumps(a.get(k)) != json.dumps(b.get(k))]
    # A cosine schedule whose horizon is train.steps would bend differently after a resume.
    if (b.get("optim.schedule") == "cosine" and not b.get("optim.decay_steps")
            and a.get("train.steps") != b.get("train.steps")):
        diffs.append(f"train.steps: checkpoint {a.get('train.steps')!r} vs now "
                     f"{b.get('train.steps')!r} changes the cosine schedule (set optim.decay_steps "
                     f"to train longer with the same schedule)")
    return diffs
