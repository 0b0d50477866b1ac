"""The training loop, written once for a lone run and for K runs trained as one vmapped program.

    books = [RunBook(cfg, workdir, trainer, data_iter, val_batches)]   # one per run
    state = books[0].open()            # resume from the newest intact checkpoint (or start)
    params, opt_state, seconds, start = run_loop(books, state.params, state.opt_state, step_fn,
                                                 next_batch, member=None, ...)

`run_loop` steps the (lone or stacked) train state and, after every step, hands each run's
`RunBook` its part: the book logs the averaged train metrics, validates, tracks the best
validation and early stopping, saves and prunes that run's checkpoints. Everything a decision
depends on is in the book's `LoopState`, saved whole in every checkpoint, so a resumed run
(`resume`) takes every decision the uninterrupted one would, whichever runner trains it.

The first SIGINT or SIGTERM lets the current step finish, saves a checkpoint of every running
run at that step and raises `TrainingInterrupted` (a KeyboardInterrupt); a second one stops at
once. A work dir records its store's fingerprint (`data.fingerprint`) when a run starts; a
resume on a store whose splits, sequence table or skeleton changed is refused unless accepted.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from posebert_jax.common.files import read_json, write_json
from posebert_jax.config.loading import save_config, to_dict
from posebert_jax.config.sections import Config
from posebert_jax.data.fingerprint import fingerprint_changes
from posebert_jax.training import parallel
from posebert_jax.training.checkpoint import CheckpointError, RunCheckpointer, host_copy, verify
from posebert_jax.training.step import TrainState
from posebert_jax.training.workdir import METRICS_NAME, MetricsLog, read_metrics, truncate_metrics

FINGERPRINT_NAME = "store_fingerprint.json"
SKELETON_NAME = "skeleton.json"  # = evaluation.trained.SKELETON_FILE (the floor above reads it)


class TrainingInterrupted(KeyboardInterrupt):
    """A SIGINT / SIGTERM stopped training after a step, once a checkpoint of it was saved."""


class _StopOnSignal:
    """While active (main thread only: Python runs handlers there), the first SIGINT / SIGTERM
    is recorded for the loop to stop at the end of the step (after a checkpoint); a second one
    raises KeyboardInterrupt where the program is."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.received: str | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame):
        if self.received is not None:
            raise KeyboardInterrupt(f"second {signal.Signals(signum).name}: stopped at once")
        self.received = signal.Signals(signum).name

    def __enter__(self) -> "_StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)

log = logging.getLogger(__name__)


@dataclasses.dataclass
class LoopState:
    """The loop's state besides parameters and optimizer state, saved whole in every checkpoint
    (run.json) so that a resumed run takes every decision the uninterrupted one would."""
    step: int = 0                      # steps trained
    evals_since_best: int = 0          # validations since the best one (early stopping)
    best_val_loss: float | None = None
    best_step: int | None = None       # the step of the best validation (best/<step> when kept)
    stopped: str | None = None         # why the run stopped before train.steps; None while it runs
    pending: list = dataclasses.field(default_factory=list)  # step metrics not yet logged

    def to_json(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        # [value, dtype] so a resumed run averages the very same numbers
        d["pending"] = [{k: [float(v), np.asarray(v).dtype.name] for k, v in m.items()}
                        for m in jax.device_get(self.pending)]
        return d

    @classmethod
    def from_json(cls, d: dict) -> "LoopState":
        pending = [{k: np.asarray(v, dtype=jnp.dtype(t)) for k, (v, t) in m.items()}
                   for m in d.get("pending", [])]
        return cls(**{**d, "pending": pending})


def _has_run_files(workdir: Path) -> bool:
    return any((workdir / n).exists() for n in ("checkpoints", "best", "config.json", METRICS_NAME))


def resume(workdir: Path, cfg: Config, cfg_dict: dict, trainer, ckpt: RunCheckpointer,
           data_iter) -> tuple[LoopState, TrainState]:
    """The (loop state, train state) to continue from: the newest intact checkpoint, or a fresh
    start when none was committed (files of an interrupted first save are replaced as the run
    reaches them again). Damaged checkpoints are moved aside to <step>.damaged, never deleted.
    `trainer` gives the fresh state (`init_state`) and the checkpoint's tree (`checkpoint_tree`);
    `data_iter` is set to the checkpoint's position in the stream."""
    state = trainer.init_state()
    if not cfg.ckpt.resume and _has_run_files(workdir):
        raise CheckpointError(f"{workdir} already holds a run and ckpt.resume is off: choose a new "
                              "work dir (nothing was changed)")
    if not ckpt.steps():
        if ckpt.steps(best=True):
            log.info("%s: no checkpoint was committed (interrupted before the first save): "
                     "starting from step 0", workdir)
        return LoopState(), state
    restored, damaged = ckpt.restore_newest(trainer.checkpoint_tree(state), config=cfg_dict)
    for folder, _ in damaged:
        log.warning("moved the damaged %s to %s", folder, ckpt.set_aside(folder))
    try:
        loop = LoopState.from_json(restored.run["loop"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{restored.folder}/run.json: not a loop state ({e})") from e
    if cfg.ckpt.keep_best and loop.best_step is not None:
        try:
            verify(ckpt.folder(loop.best_step, best=True))
        except CheckpointError as e:
            raise CheckpointError(
                f"{e} (the best checkpoint {restored.folder} refers to): set ckpt.keep_best=False "
                f"to continue without it, or train in a new work dir") from e
    # Finish the retention an interrupted save may not have reached (never a newer folder).
    ckpt.prune(best_step=loop.best_step if cfg.ckpt.keep_best else None)
    if restored.run.get("iterator"):
        data_iter.set_state(restored.run["iterator"])
    tree = restored.state
    log.info("resumed %s at step %d", workdir, loop.step)
    return loop, TrainState(tree["params"], tree["opt_state"], loop.step)


# A tree of the runner's train state (params, optimizer state, step metrics) -> run k's part.
MemberView = Callable[[Any, int], Any]


def _whole(tree, k: int):
    return tree


class RunnerState:
    """The train state being stepped (one run's, or K runs' stacked) and the step metrics not
    yet fetched to the host, with each run's view of them."""

    def __init__(self, params, opt_state, member: MemberView):
        self.params, self.opt_state, self.member = params, opt_state, member
        self.pending: list = []  # device metrics of the steps since the last log step

    def params_of(self, k: int):
        return self.member(self.params, k)

    def opt_state_of(self, k: int):
        return self.member(self.opt_state, k)

    def rows_of(self, host: list[dict], k: int) -> list[dict]:
        return [self.member(h, k) for h in host]

    def pending_of(self, k: int) -> list[dict]:
        return self.rows_of(jax.device_get(self.pending), k)


def background_saves(cfg: Config) -> bool:
    """Whether `ckpt.background` writes this run's checkpoints on a thread (see CkptConfig)."""
    return cfg.ckpt.background == "on" or (cfg.ckpt.background == "auto"
                                           and jax.default_backend() != "cpu")


class RunBook:
    """One run's bookkeeping in the loop: its work dir's files (config.json, metrics.jsonl,
    checkpoints/, best/), its LoopState and the decisions taken after each step.

    Build it with the work dir locked; `open` resumes it. The metrics of the steps not logged
    yet live on the runner's side (on the device until a log step); a checkpoint carries them in
    `LoopState.pending`, and after a resume they are `carried` into the next average."""

    def __init__(self, cfg: Config, workdir: Path, trainer, data_iter, val_batches: list, *,
                 store_fingerprint: dict | None = None, accept_store_change: bool = False,
                 skeleton=None):
        self.cfg, self.workdir, self.trainer = cfg, Path(workdir), trainer
        self.data_iter, self.val_batches = data_iter, val_batches
        self.store_fingerprint, self.accept_store_change = store_fingerprint, accept_store_change
        self.skeleton = skeleton  # saved with the run: evaluate / refine compare files against it
        self.saved_step: int | None = None  # the step of the newest checkpoints/ save
        # A new best is kept in host memory and written to best/ just before the checkpoint that
        # names it (one write per checkpoint, not one per improvement; a crash in between resumes
        # from the checkpoint before, and the replayed steps find the same best again). Several
        # processes hold no host copy of a sharded state: they write it at once.
        self.best_pending: tuple | None = None  # (step, host checkpoint tree, run.json)
        self.defer_best = jax.process_count() == 1
        self.cfg_dict = to_dict(cfg)
        self.ckpt = RunCheckpointer(workdir, keep=cfg.ckpt.keep, keep_best=cfg.ckpt.keep_best,
                                     background=background_saves(cfg))
        self.loop = LoopState()
        self.carried: list = []       # host metrics restored with the checkpoint, not yet logged
        self.mlog: Any = None
        self.t_last, self.s_last = 0.0, 0  # time and step of the last train row (steps_per_s)

    @property
    def keep_best_step(self) -> int | None:
        """The best/ folder to keep when pruning (None: keep none)."""
        return self.loop.best_step if self.cfg.ckpt.keep_best else None

    @property
    def finished(self) -> bool:
        return bool(self.loop.stopped) or self.loop.step >= self.cfg.train.steps

    def open(self) -> TrainState:
        """Resumes the run (see `resume`), truncates metrics.jsonl to its step and writes
        config.json and the store's fingerprint; returns the train state to continue from."""
        self._check_store()
        self.loop, state = resume(self.workdir, self.cfg, self.cfg_dict, self.trainer, self.ckpt,
                                  self.data_iter)
        self.carried = jax.device_get(list(self.loop.pending))
        if parallel.is_primary():  # the one process that writes the run's files
            truncate_metrics(self.workdir, self.loop.step)  # rows past the checkpoint come again
            save_config(self.cfg, self.workdir / "config.json")
            if self.store_fingerprint is not None:
                write_json(self.workdir / FINGERPRINT_NAME, self.store_fingerprint)
            if self.skeleton is not None:  # read back by evaluation.trained, also when the store moves
                write_json(self.workdir / SKELETON_NAME, self.skeleton.to_dict())
        if self.loop.stopped:
            log.info("%s: the run already stopped at step %d (%s); use a new work dir to train on",
                     self.workdir, self.loop.step, self.loop.stopped)
        return state

    def _check_store(self) -> None:
        """Refuses to resume on a store other than the one the run's checkpoints were trained
        on (unless accepted). A work dir without a fingerprint resumes as it is (and gets one)."""
        path = self.workdir / FINGERPRINT_NAME
        if (self.store_fingerprint is None or not path.is_file()
                or not (self.ckpt.steps() or self.ckpt.steps(best=True))):
            return
        try:
            saved = read_json(path)
            changes = fingerprint_changes(saved, self.store_fingerprint)
        except (ValueError, AttributeError) as e:
            raise CheckpointError(f"{path}: not a store fingerprint ({e})") from e
        if not changes:
            return
        what = (f"the store {self.cfg.data.store} is not the one this run was trained on: "
                f"{', '.join(changes)} changed")
        if self.accept_store_change:
            log.warning("%s: %s; resuming on it as asked", self.workdir, what)
            return
        raise CheckpointError(
            f"{path}: {what}; resuming would train (and compare validation losses for best/) on "
            f"other data: train in a new work dir, or accept the change knowingly "
            f"(accept_store_change=True, `posebert-jax train --accept-store-change`)")

    def start(self, record: dict, now: float) -> None:
        """Opens metrics.jsonl and, when there is training left, logs this (re)start's `record`."""
        self.mlog = MetricsLog(self.workdir) if parallel.is_primary() else parallel.NullLog()
        if not self.finished:
            self.mlog.write(self.loop.step, "run", record)
        self.t_last, self.s_last = now, self.loop.step

    def log_train(self, step: int, rows: list[dict], now: float, t0: float, *,
                  stop_on_nonfinite: bool, step_ms: float) -> dict:
        """Writes the average of the host `rows` (the steps since the last row) and returns it,
        with the timing of the interval (see `run_loop`). A non-finite loss raises
        FloatingPointError, or stops this run with `stop_on_nonfinite` (a vmapped member, whose
        group trains on)."""
        rows = self.carried + rows
        self.carried = []
        avg = {k: float(np.mean([h[k] for h in rows])) for k in rows[0]}
        seconds = max(now - self.t_last, 1e-9)
        avg["steps_per_s"] = (step - self.s_last) / seconds
        avg["loop_ms"] = 1000 * seconds / max(step - self.s_last, 1)
        avg["step_ms"] = step_ms
        avg["loop_over_step"] = avg["loop_ms"] / max(step_ms, 1e-9)
        self.t_last, self.s_last = now, step
        if not math.isfinite(avg["loss"]):
            if not stop_on_nonfinite:
                raise FloatingPointError(f"loss became {avg['loss']} at step {step}; "
                                         "lower optim.lr or set optim.clip_norm")
            self.loop.stopped = f"loss became {avg['loss']} at step {step}"
            log.warning("%s: %s; this member stops", self.workdir, self.loop.stopped)
        self.mlog.write(step, "train", avg)
        limit = self.cfg.train.time_limit_s
        if limit and now - t0 > limit:
            self.loop.stopped = f"time limit {limit:.0f}s"
        return avg

    def after_step(self, step: int, last: bool, state: RunnerState, k: int,
                   say: Callable[[str], None] | None = None) -> None:
        """Validation (best, early stop), then checkpoint and prune, when `step` calls for them.
        `state` holds the runner's train state, of which this run is member `k`; `say` shows
        the validation line (the lone run's progress bar)."""
        loop, t = self.loop, self.cfg.train
        if self.val_batches and (step % t.eval_every == 0 or last or loop.stopped):
            vm = self.trainer.evaluate(state.params_of(k), self.val_batches)
            self.mlog.write(step, "val", vm)
            loop.evals_since_best += 1
            if math.isfinite(vm["loss"]) and (loop.best_val_loss is None
                                              or vm["loss"] < loop.best_val_loss):
                loop.best_val_loss, loop.best_step, loop.evals_since_best = vm["loss"], step, 0
                if self.cfg.ckpt.keep_best:
                    self.save(state, k, best=True)  # written with the next checkpoint, which names it
            if say is not None:
                say(f"step {step}: val loss {vm['loss']:.4g} (best {loop.best_val_loss:.4g})")
            if t.early_stop_patience and loop.evals_since_best >= t.early_stop_patience:
                loop.stopped = f"no validation improvement in {loop.evals_since_best} evaluations"
        if step % self.cfg.ckpt.every == 0 or last or loop.stopped:
            self.save(state, k)
            self.ckpt.prune(best_step=self.keep_best_step)
        if loop.stopped:
            log.info("%s: stopping at step %d: %s", self.workdir, step, loop.stopped)

    def save(self, state: RunnerState, k: int, *, best: bool = False) -> None:
        """Checkpoints (or best/) this run at its step, with the metrics not logged yet; a best/
        save waits in host memory for the next checkpoint (`best_pending`)."""
        self.loop.pending = self.carried + state.pending_of(k)
        tree = self.trainer.checkpoint_tree(
            TrainState(state.params_of(k), state.opt_state_of(k), self.loop.step))
        run = {"loop": self.loop.to_json(), "iterator": self.data_iter.get_state()}
        if best and self.defer_best:  # a copy: the next step donates these buffers
            self.best_pending = (self.loop.step, host_copy(tree), run)
            return
        if not best:
            self.saved_step = self.loop.step
            if self.best_pending is not None:  # the best this checkpoint names, first
                step, host, best_run = self.best_pending
                self.ckpt.save(step, host, config=self.cfg_dict, best=True, run=best_run)
                self.best_pending = None
        self.ckpt.save(self.loop.step, tree, config=self.cfg_dict, best=best, run=run)

    def result(self, seconds: float, start_step: int) -> dict:
        """What both runners return for this run."""
        return dict(model_config=self.cfg.model, config=self.cfg, steps=self.loop.step,
                    best_step=self.loop.best_step, best_val_loss=self.loop.best_val_loss,
                    history=read_metrics(self.workdir), seconds=seconds,
                    ms_per_step=1000 * seconds / max(self.loop.step - start_step, 1),
                    stopped=self.loop.stopped)


def run_loop(books: list[RunBook], params, opt_state, step_fn, next_batch: Callable[[], dict], *,
             member: MemberView | None, record: dict, stop_on_nonfinite: bool,
             progress: bool, desc: str, show_losses: bool) -> tuple[Any, Any, float, int]:
    """Trains every book's run from their (common) step to train.steps or until each stops.

    step_fn(params, opt_state, batch, step) -> (params, opt_state, metrics) steps them all;
    next_batch() gives its batch. member(tree, k): run k's part of a tree of the train state or
    of a host metrics row (None: one run, the tree itself). A stopped run keeps being computed
    (the program's shapes are shared) but is never logged or saved again: its dir holds the
    state it stopped with. record: the "run" row of this (re)start. show_losses: the loss on the
    progress bar and a line per validation (a lone run).

    Each train row tells where the time of its log interval went:
      loop_ms         wall time per step of the loop over the interval (1000 / steps_per_s):
                      the step, the data, validation, checkpoints, logging;
      step_ms         the jitted step alone on a batch that is ready: the interval's last step,
                      timed from its dispatch to its metrics on the host, after the device has
                      finished the steps before it (the one extra sync of an interval; steps
                      are otherwise dispatched without waiting);
      loop_over_step  loop_ms / step_ms: 1.0 when the loop costs nothing besides the step.

    The first SIGINT / SIGTERM finishes the step, saves a checkpoint of each running run at
    it (unless the step just saved one) and raises TrainingInterrupted; a second stops at once.
    Returns (params, opt_state, seconds of training, step it started from)."""
    t = books[0].cfg.train
    live = RunnerState(params, opt_state, member or _whole)
    start_step = step = books[0].loop.step
    bar = tqdm(total=t.steps, initial=step, disable=not progress, desc=desc, dynamic_ncols=True,
               leave=True)
    t0 = time.perf_counter()
    for b in books:
        b.start(record, t0)
    say = bar.write if show_losses else None
    try:
        with _StopOnSignal() as stop:
            while step < t.steps and not all(b.loop.stopped for b in books):
                batch = next_batch()
                log_step = (step + 1) % t.log_every == 0 or step + 1 == t.steps
                if log_step:  # the steps before finished, so the clock sees this step alone
                    jax.block_until_ready((live.params, live.opt_state, live.pending))
                    t_step = time.perf_counter()
                live.params, live.opt_state, m = step_fn(live.params, live.opt_state, batch,
                                                         jnp.asarray(step))
                live.pending.append(m)
                step += 1
                last = step == t.steps
                running = [(k, b) for k, b in enumerate(books) if not b.loop.stopped]
                for _, b in running:
                    b.loop.step = step
                if log_step:
                    host = jax.device_get(live.pending)  # the loop's one host sync per log step
                    live.pending = []
                    now = time.perf_counter()
                    step_ms = 1000 * (now - t_step)
                    avgs = [b.log_train(step, live.rows_of(host, k), now, t0, step_ms=step_ms,
                                        stop_on_nonfinite=stop_on_nonfinite) for k, b in running]
                    if show_losses:
                        bar.set_postfix(loss=f"{avgs[0]['loss']:.4g}",
                                        it_s=f"{avgs[0]['steps_per_s']:.1f}")
                bar.update(1)
                for k, b in running:
                    b.after_step(step, last, live, k, say)
                if stop.received and not last:
                    _save_and_stop(books, live, step, stop.received)
        for b in books:  # every checkpoint on disk (and its errors raised) before returning
            b.ckpt.wait()
    finally:
        bar.close()
        for b in books:
            _drain(b)
            if b.mlog is not None:
                b.mlog.close()
    return live.params, live.opt_state, time.perf_counter() - t0, start_step


def _drain(book: RunBook) -> None:
    """Lets a queued checkpoint write finish while another error leaves the loop (its own
    error is logged: the one already raised is the one to report)."""
    try:
        book.ckpt.wait()
    except BaseException as e:  # noqa: B902
        log.warning("%s: a checkpoint written in the background failed too: %s", book.workdir, e)


def _save_and_stop(books: list[RunBook], live: RunnerState, step: int, signame: str) -> None:
    """Checkpoints every running run at `step` (unless it just did) and raises TrainingInterrupted."""
    saved = []
    for k, b in enumerate(books):
        if b.loop.stopped:
            continue
        if b.saved_step != step:
            b.save(live, k)
            b.ckpt.prune(best_step=b.keep_best_step)
        b.ckpt.wait()
        saved.append(str(b.ckpt.folder(step)))
    where = ", ".join(saved) if len(saved) <= 2 else f"{saved[0]} and {len(saved) - 1} more"
    raise TrainingInterrupted(f"{signame}: stopped after step {step}, saved {where or 'nothing'}; "
                              f"run the same command to resume")
