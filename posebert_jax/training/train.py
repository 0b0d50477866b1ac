"""Training PoseBERT alone: the Trainer (model graph, optimizer, jitted steps) and the run.

    from posebert_jax.config.loading import load_config
    from posebert_jax.training.train import train_and_evaluate
    result = train_and_evaluate(load_config("tiny"), "runs/tiny")

The step is the pure `step.train_step`, jitted here with the Trainer's graph, optimizer, loss
settings and dropout key bound: `Trainer.train_step(params, opt_state, batch, step)` ->
(params, opt_state, metrics), `step` a scalar int array. The loop around it (logging,
validation, best, early stop, checkpoints) is `loop.run_loop`, shared with the vmapped runner.
"""
from __future__ import annotations

import dataclasses
import logging
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from posebert_jax.config.loading import to_dict
from posebert_jax.config.sections import Config, PoseBERTConfig
from posebert_jax.data import pipeline as data_lib
from posebert_jax.data.derived import resolve_model_config
from posebert_jax.data.fingerprint import store_fingerprint
from posebert_jax.data.store import MotionStore
from posebert_jax.maths.kinematics import positions_root_at_origin
from posebert_jax.models.build import architecture
from posebert_jax.training import device_batches, parallel
from posebert_jax.training.checkpoint import CheckpointError, RunCheckpointer
from posebert_jax.training.loop import RunBook, run_loop
from posebert_jax.training.exported import PersistentJit, persisted_tree
from posebert_jax.training.precision import resolve_precision
from posebert_jax.training.step import (LossSettings, TrainState, eval_step, make_optimizer,
                                        predict, train_step)
from posebert_jax.training.workdir import WorkdirLock, read_metrics, refuse_linked_run_files

__all__ = ["initial_params", "Trainer", "TrainState", "to_device", "make_val_batches",
           "train_and_evaluate", "load_trained", "read_metrics"]

log = logging.getLogger(__name__)


def initial_params(model_cfg: PoseBERTConfig, seed: int, *, folder=...):
    """(graphdef, params) of the model `models.build.build_model(model_cfg, nnx.Rngs(seed))`
    builds, the same values bit for bit. Persisted (`exported`): a warm start loads the values
    and the graph (~10 ms) instead of tracing, lowering and running the constructor (~1 s for
    `lafan` on a 2-core CPU); a new seed runs the constructor's persisted program. folder:
    where both live (default: beside the compilation cache)."""
    cls = architecture(model_cfg)

    def init(seed):  # the graph comes back as the output's static part (it pickles)
        return nnx.split(cls(model_cfg, rngs=nnx.Rngs(jax.random.key(seed))), nnx.Param)
    name = f"init_{model_cfg.arch}"
    make = PersistentJit(init, static=model_cfg, name=name, folder=folder)
    # int32: the key nnx.Rngs(seed) makes of a Python int
    return persisted_tree(f"{name}_values", (model_cfg, int(seed)),
                          lambda: make(jnp.asarray(seed)), folder=folder)


class Trainer:
    """Owns the model graph, the optimizer, the loss settings and the jitted pure steps."""

    def __init__(self, cfg: Config, model_cfg: PoseBERTConfig, skeleton=None):
        self.cfg = cfg
        model_cfg = resolve_precision(cfg.train.precision, model_cfg,
                                      cfg.train.batch_size * cfg.data.window)
        self.model_cfg = model_cfg  # as computed with (train.precision resolved into .dtype)
        # The model holds only nnx.Param state (no RNG, no buffers): params is all of it.
        self.graphdef, params = initial_params(model_cfg, cfg.train.seed)  # .arch picks it
        self.tx = make_optimizer(cfg)
        self.init_params = params
        # Threefry (the default): the dropout key of step s is fold_in(key(seed), s), so a resumed
        # run draws the same masks, and the bits do not change under vmap (K-runs) or sharding.
        self.base_key = jax.random.key(cfg.train.seed)
        joints = (partial(positions_root_at_origin, skeleton=skeleton) if skeleton is not None
                  else None)
        self.loss = LossSettings.from_config(cfg, joints)
        # traced once per config and code version, then loaded by every later process
        # (`exported`): a warm start skips tracing the step
        self.train_step = PersistentJit(
            partial(train_step, self.graphdef, self.tx, self.loss, base_key=self.base_key),
            static=(to_dict(cfg), model_cfg, skeleton), donate_argnums=(0, 1), name="train_step")
        self.eval_step = jax.jit(partial(eval_step, self.graphdef, self.loss))
        self._eval_all = jax.jit(lambda params, stacked: jax.lax.map(
            partial(eval_step, self.graphdef, self.loss, params), stacked))
        self._val = None  # (the validation batches, stacked)
        self.predict = jax.jit(partial(predict, self.graphdef))
        # a plain jit: as a persisted program, lowering the loaded call of its ~250 leaves took
        # longer (0.33 s) than tracing and lowering the function (0.23 s). Its outputs are
        # committed to the device, as the step's are: the step called on uncommitted arrays is
        # another lowering (and another 1.3 s executable to load at a warm start) than the one
        # every later step uses
        self._init_state = jax.jit(
            lambda p: (jax.tree.map(jnp.copy, p), self.tx.init(p)),
            out_shardings=jax.sharding.SingleDeviceSharding(jax.local_devices()[0]))

    def init_state(self) -> TrainState:
        """A fresh copy of the initial parameters and their optimizer state: one program (one
        eager copy per leaf and one zeros per moment were ~30 programs to load at every start)."""
        params, opt_state = self._init_state(self.init_params)
        return TrainState(params, opt_state, 0)

    def model(self, params) -> nnx.Module:
        return nnx.merge(self.graphdef, params)

    def evaluate(self, params, batches: list[dict]) -> dict:
        """Mean over `batches` of each loss term: one program over all of them (stacked once
        per list) and one host transfer, instead of a dispatch and a sync per batch."""
        if self._val is None or self._val[0] is not batches:
            self._val = (batches, jax.tree.map(lambda *xs: jnp.stack(xs), *batches))
        per_batch = jax.device_get(self._eval_all(params, self._val[1]))
        return {k: float(np.mean(v)) for k, v in per_batch.items()}

    def checkpoint_tree(self, state: TrainState) -> dict:
        return {"params": state.params, "opt_state": state.opt_state, "step": jnp.asarray(state.step)}


def to_device(batch: dict) -> dict:
    """Host batch -> device arrays."""
    return {k: jnp.asarray(v) for k, v in batch.items()}


def make_val_batches(cfg: Config, store: MotionStore, num_batches: int = 8) -> list[dict]:
    """A fixed set of perturbed validation batches (same seed every time: comparable losses)."""
    split = cfg.train.eval_split
    if split not in {s.split for s in store.sequences}:
        log.warning("%s has no %r split: no validation, no best/ checkpoint (prepare with a "
                    "validation fraction, or set train.eval_split / train.eval_every=0)",
                    store.path, split)
        return []
    ds = data_lib.make_train_dataset(cfg, store, split, seed=12345, augment=False, num_workers=0)
    it = iter(ds)
    return [to_device(next(it)) for _ in range(num_batches)]


def open_store(cfg: Config) -> MotionStore:
    """The store `cfg.data.store` names, or a FileNotFoundError saying how to make one."""
    if not cfg.data.store or not Path(cfg.data.store).exists():
        raise FileNotFoundError(
            f"data store {cfg.data.store!r} does not exist: prepare one first (e.g. "
            f"`posebert-jax prepare lafan`) or point --set data.store=PATH at one")
    return MotionStore.open(cfg.data.store)


def _keep_the_runs_mean_pose(cfg: Config, workdir: Path) -> Config:
    """Resuming knowingly on a changed store continues the same model: its mean pose (a model
    constant derived from the store it started on) is the saved run's, not the new store's."""
    saved = workdir / "config.json"
    if cfg.model.mean_pose is not None or not saved.is_file():
        return cfg
    from posebert_jax.config.loading import load_config
    mean = load_config(str(saved)).model.mean_pose
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, mean_pose=mean))


def train_and_evaluate(cfg: Config, workdir: str | Path, *, store: MotionStore | None = None,
                       progress: bool = True, accept_store_change: bool = False) -> dict:
    """Trains `cfg` in `workdir`, resuming from its newest intact checkpoint when there is one.

    Everything that can reject the config (store, model, data pipeline) runs before the work dir
    is created; the work dir is locked for the run (a second `train` on it is refused), and a
    run file that is a link (a `cp -rs` copy of a run) is refused. A resume on a store whose
    content changed since the run started is refused unless `accept_store_change`.

    Returns {"trainer", "params" (best/ by validation when kept, else the last), "last_params",
    "model_config", "config" (resolved), "steps" (steps trained), "best_step", "best_val_loss"
    (None without validation), "stopped" (why it stopped early, or None), "history"
    (metrics.jsonl rows), "seconds" (this call's training time), "ms_per_step"}.
    """
    workdir = Path(workdir)
    store = open_store(cfg) if store is None else store
    if accept_store_change:
        cfg = _keep_the_runs_mean_pose(cfg, workdir)
    model_cfg = resolve_model_config(cfg, store)
    cfg = dataclasses.replace(cfg, model=model_cfg)
    trainer = Trainer(cfg, model_cfg, store.skeleton)
    dp = parallel.setup(cfg.train.devices, cfg.train.batch_size)  # batch split over the devices
    feed = device_batches.DeviceFeed.for_config(cfg, store)
    if feed is None:  # the host pipeline computes every batch
        ds = data_lib.make_train_dataset(cfg, store, **dp.stream_kwargs())
    else:  # the host sends window indices; the device builds each batch one step ahead
        ds = feed.stream(**dp.stream_kwargs())
        make_batch = device_batches.batch_fn(feed, dp.replicate(feed.device_arrays()),
                                             feed.data_key(cfg.train.seed))
    val_batches = [dp.put_batch(b, same_on_every_process=True)
                   for b in (make_val_batches(cfg, store) if cfg.train.eval_every else [])]
    fingerprint = store_fingerprint(store)
    workdir.mkdir(parents=True, exist_ok=True)
    refuse_linked_run_files(workdir)
    with parallel.on_primary(WorkdirLock(workdir)):  # several processes: process 0 holds it
        data_iter = iter(ds)
        if feed is None:
            next_batch = lambda: dp.put_batch(next(data_iter))  # noqa: E731 - this process's rows
        else:
            data_iter = device_batches.PrefetchedBatches(data_iter, make_batch, dp.put_batch)
            next_batch = data_iter.__next__
        book = RunBook(cfg, workdir, trainer, data_iter, val_batches,
                       store_fingerprint=fingerprint, accept_store_change=accept_store_change,
                       skeleton=store.skeleton)
        state = book.open()
        params, opt_state = dp.replicate((state.params, state.opt_state))  # on every device
        params, opt_state, seconds, start_step = run_loop(
            [book], params, opt_state, trainer.train_step, next_batch,  # sharded over devices
            member=None, record=dict(dp.describe(), **device_batches.describe(feed)),
            stop_on_nonfinite=False, progress=progress,
            desc="train", show_losses=True)
        best_params = params
        if cfg.ckpt.keep_best and book.loop.best_step is not None:
            like = trainer.checkpoint_tree(TrainState(params, opt_state, book.loop.step))
            best_params = book.ckpt.restore(like, step=book.loop.best_step,
                                            best=True).state["params"]
        return dict(book.result(seconds, start_step), trainer=trainer, params=best_params,
                    last_params=params)


def load_trained(workdir: str | Path, *, best: bool = True) -> tuple[Trainer, Any, Config]:
    """(trainer, params, config) of a finished or running work dir: the newest intact best/
    checkpoint by default (else the newest intact one), verified before it is read."""
    from posebert_jax.config.loading import load_config
    workdir = Path(workdir)
    if not (workdir / "config.json").exists():
        raise FileNotFoundError(f"{workdir}: no config.json; is this a posebert-jax work dir?")
    cfg = load_config(str(workdir / "config.json"))
    skeleton = MotionStore.open(cfg.data.store).skeleton if cfg.train.position_weight else None
    trainer = Trainer(cfg, cfg.model, skeleton)
    ckpt = RunCheckpointer(workdir, keep=cfg.ckpt.keep, read_only=True)
    use_best = best and bool(ckpt.steps(best=True))
    if not use_best and not ckpt.steps():
        raise CheckpointError(f"{workdir}: no checkpoint saved yet")
    like = trainer.checkpoint_tree(trainer.init_state())
    restored, _ = ckpt.restore_newest(like, best=use_best, config=to_dict(cfg))
    return trainer, restored.state["params"], cfg
