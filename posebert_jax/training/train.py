"""Training PoseBERT: the loss, one pure jitted train step, evaluation, and the loop around them.

    from posebert_jax.config.loading import load_config
    from posebert_jax.training.train import train_and_evaluate
    result = train_and_evaluate(load_config("tiny"), "runs/tiny")

The step is a pure function `(params, opt_state, batch, step) -> (params, opt_state, metrics)`
(`Trainer.train_step`, `step` a scalar int array); the model's graph is split from its
parameters once (`nnx.split`) and merged inside the jitted function, so params and optimizer
state are plain pytrees that Orbax saves and that later export / sweep code can vmap or shard.
The dropout key of step s is
`fold_in(key(seed), s)`, so a resumed run draws exactly the keys it would have drawn.
"""
from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from functools import partial
from pathlib import Path
from typing import Any, Iterator

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from tqdm.auto import tqdm

from posebert_jax.data import pipeline as data_lib
from posebert_jax.training import parallel
from posebert_jax.training.checkpoint import CheckpointError, RunCheckpointer, verify
from posebert_jax.config.loading import save_config, to_dict
from posebert_jax.config.sections import Config
from posebert_jax.data.derived import resolve_model_config
from posebert_jax.maths.kinematics import positions_root_at_origin
from posebert_jax.models.posebert import PoseBERT, build_model
from posebert_jax.config.sections import PoseBERTConfig
from posebert_jax.data.store import MotionStore
from posebert_jax.training.workdir import METRICS_NAME, MetricsLog, WorkdirLock, read_metrics, truncate_metrics

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------ loss
def pose_loss(out: dict, batch: dict, *, masked_weight: float = 1.0,
              translation_weight: float = 1.0, position_weight: float = 0.0,
              joint_positions=None) -> tuple[jax.Array, dict]:
    """Paper loss: sum over frames of ||R - R_gt||^2 (+ ||gamma - gamma_gt||^2), mean over batch.

    Frames of padding (valid = 0) weigh nothing; masked frames weigh `masked_weight`.
    With `position_weight` > 0, adds that times the sum over frames of sum_j ||p_j - p_j,gt||^2
    (metres^2) of the joint positions `joint_positions(rotmats)` (forward kinematics, root at the
    origin): the rotation loss weighs every joint alike, while MPJPE is dominated by the root and
    the joints near it, whose rotation errors move everything below them.
    """
    valid = batch["valid"]
    w = valid * (1.0 + (masked_weight - 1.0) * (1.0 - batch["mask"]))            # (B, T)
    sq = jnp.sum((out["rotmats"] - batch["target_rotmats"]) ** 2, axis=(-3, -2, -1))  # (B, T)
    pose = jnp.mean(jnp.sum(w * sq, axis=-1))
    metrics = {"loss_pose": pose}
    total = pose
    if position_weight:
        if joint_positions is None:
            raise ValueError("train.position_weight > 0 needs the skeleton for forward kinematics")
        psq = jnp.sum((joint_positions(out["rotmats"]) - joint_positions(batch["target_rotmats"])) ** 2,
                      axis=(-2, -1))
        positions = jnp.mean(jnp.sum(w * psq, axis=-1))
        metrics["loss_positions"] = positions
        total = total + position_weight * positions
    if "transl_params" in out and "target_transl" in batch:
        tsq = jnp.sum((out["transl_params"] - batch["target_transl"]) ** 2, axis=-1)
        transl = jnp.mean(jnp.sum(w * tsq, axis=-1))
        metrics["loss_transl"] = transl
        total = total + translation_weight * transl
    metrics["loss"] = total
    return total, metrics


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    o = cfg.optim
    if o.schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(
            init_value=0.0 if o.warmup_steps else o.lr, peak_value=o.lr,
            warmup_steps=o.warmup_steps,
            decay_steps=max(o.decay_steps or cfg.train.steps, o.warmup_steps + 1),
            end_value=o.lr * o.final_lr_ratio)
    elif o.schedule == "constant":
        lr = (optax.linear_schedule(0.0, o.lr, o.warmup_steps) if o.warmup_steps else o.lr)
        if o.warmup_steps:
            lr = optax.join_schedules([lr, optax.constant_schedule(o.lr)], [o.warmup_steps])
    adam = (optax.adamw(lr, b1=o.b1, b2=o.b2, weight_decay=o.weight_decay) if o.weight_decay
            else optax.adam(lr, b1=o.b1, b2=o.b2))
    return optax.chain(optax.clip_by_global_norm(o.clip_norm), adam) if o.clip_norm else adam


# ------------------------------------------------------------------------------ precision
def bf16_hardware() -> str | None:
    """What makes bf16 matmuls fast here: an accelerator, or the CPU flags amx_bf16 /
    avx512_bf16 (/proc/cpuinfo); None when bf16 would be emulated (slower than fp32)."""
    platform = jax.devices()[0].platform
    if platform != "cpu":
        return platform
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    flags = set(next((l.split(":", 1)[1].split() for l in text.splitlines()
                      if l.startswith("flags")), []))
    return next((f for f in ("amx_bf16", "avx512_bf16") if f in flags), None)


@functools.lru_cache(maxsize=None)
def bf16_is_faster(m: int, k: int, n: int, reps: int = 5) -> bool:
    """Probe: is the forward + backward of a (m, k) -> GELU(n) -> (m, k) MLP faster with bf16
    matmuls (f32 weights and loss) than in fp32? The backward's weight-gradient matmuls matter
    (with autodiff's layout XLA:CPU ran them as f32 Eigen dots and the bf16 step was slower than
    fp32), so the probe uses the model's own `layers.dense`. Min of `reps` timings; cached."""
    from posebert_jax.models.layers import dense

    def best(dtype):
        x = jnp.ones((m, k), jnp.float32)
        w1, w2 = jnp.full((k, n), 0.01, jnp.float32), jnp.full((n, k), 0.01, jnp.float32)

        def loss(w1, w2):
            h = jax.nn.gelu(dense(x.astype(dtype), w1, None, jnp.dtype(dtype)), approximate=False)
            return jnp.sum(dense(h, w2, None, jnp.dtype(dtype)).astype(jnp.float32) ** 2)

        f = jax.jit(jax.grad(loss, argnums=(0, 1)))
        jax.block_until_ready(f(w1, w2))
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(f(w1, w2))
            ts.append(time.perf_counter() - t0)
        return min(ts)
    return best(jnp.bfloat16) < best(jnp.float32)


def resolve_precision(precision: str, model_cfg: PoseBERTConfig, tokens: int) -> PoseBERTConfig:
    """The model config the trainer computes with, for `train.precision`:
    "fp32" keeps `model.dtype` (float32 unless set); "bf16" sets bfloat16 (bf16 matmuls and
    activations, f32 master weights, f32 residual stream and loss); "auto" sets bfloat16 only
    where `bf16_hardware()` exists and `bf16_is_faster` on the model's widest matmul at
    `tokens` rows (B * T), so it never picks the slower one."""
    if precision == "bf16" or (
            precision == "auto" and bf16_hardware() is not None and bf16_is_faster(
                max(tokens, 64), model_cfg.dim, 3 * model_cfg.num_heads * model_cfg.head_dim)):
        return dataclasses.replace(model_cfg, dtype="bfloat16")
    return model_cfg


# ---------------------------------------------------------------------------------- trainer
@dataclasses.dataclass
class TrainState:
    params: Any
    opt_state: Any
    step: int


class Trainer:
    """Owns the model graph, the optimizer and the jitted pure train / eval steps."""

    def __init__(self, cfg: Config, model_cfg: PoseBERTConfig, skeleton=None):
        self.cfg = cfg
        model_cfg = resolve_precision(getattr(cfg.train, "precision", "fp32"), model_cfg,
                                      cfg.train.batch_size * cfg.data.window)
        self.model_cfg = model_cfg  # as computed with (train.precision resolved into .dtype)
        model = build_model(model_cfg, nnx.Rngs(cfg.train.seed))  # model_cfg.arch picks it
        # The model holds only nnx.Param state (no RNG, no buffers): params is all of it.
        self.graphdef, params = nnx.split(model, nnx.Param)
        self.tx = make_optimizer(cfg)
        self.init_params = params
        # Threefry (the default): the dropout key of step s is fold_in(key(seed), s), so a resumed
        # run draws the same masks, and the bits do not change under vmap (K-runs) or sharding.
        self.base_key = jax.random.key(cfg.train.seed)
        kw = dict(masked_weight=cfg.train.masked_weight, translation_weight=cfg.train.translation_weight,
                  position_weight=cfg.train.position_weight, joint_positions=None)
        if skeleton is not None:
            kw["joint_positions"] = partial(positions_root_at_origin, skeleton=skeleton)
        self._loss = partial(pose_loss, **kw)
        self.train_step = jax.jit(self._train_step, donate_argnums=(0, 1))
        self.eval_step = jax.jit(self._eval_step)
        self.predict = jax.jit(self._predict)

    def init_state(self) -> TrainState:
        params = jax.tree.map(jnp.copy, self.init_params)
        return TrainState(params, self.tx.init(params), 0)

    def model(self, params) -> PoseBERT:
        return nnx.merge(self.graphdef, params)

    def _train_step(self, params, opt_state, batch, step):
        key = jax.random.fold_in(self.base_key, step)

        def loss_fn(p):
            out = nnx.merge(self.graphdef, p)(batch["inputs"], batch["mask"] * batch["valid"],
                                                          dropout_key=key)
            return self._loss(out, batch)

        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = self.tx.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        metrics["grad_norm"] = optax.tree.norm(grads)
        return params, opt_state, metrics

    def _eval_step(self, params, batch):
        out = nnx.merge(self.graphdef, params)(batch["inputs"], batch["mask"] * batch["valid"])
        return self._loss(out, batch)[1]

    def _predict(self, params, inputs, mask):
        out = nnx.merge(self.graphdef, params)(inputs, mask)
        return {k: v for k, v in out.items() if not k.startswith("layers")}

    def evaluate(self, params, batches: list[dict]) -> dict:
        ms = [self.eval_step(params, b) for b in batches]
        return {k: float(np.mean([jax.device_get(m[k]) for m in ms])) for k in ms[0]}

    def checkpoint_tree(self, state: TrainState) -> dict:
        return {"params": state.params, "opt_state": state.opt_state, "step": jnp.asarray(state.step)}


# ------------------------------------------------------------------------------------ loop
def _to_device(batch: dict) -> dict:
    """Host batch -> device arrays: the one place the loop puts data on devices."""
    return {k: jnp.asarray(v) for k, v in batch.items()}


def make_val_batches(cfg: Config, store: MotionStore, num_batches: int = 8) -> list[dict]:
    """A fixed set of perturbed validation batches (same seed every time: comparable losses)."""
    split = cfg.train.eval_split
    if split not in {s.split for s in store.sequences}:
        log.warning("%s has no %r split: no validation, no best/ checkpoint (prepare with a "
                    "validation fraction, or set train.eval_split / train.eval_every=0)",
                    store.path, split)
        return []
    ds = data_lib.make_train_dataset(
        store, split, window=cfg.data.window, batch_size=cfg.train.batch_size, seed=12345,
        data_cfg=cfg.data, mask_cfg=cfg.mask, aug_cfg=data_lib.no_augmentation(cfg.augment))
    it = iter(ds)
    return [_to_device(next(it)) for _ in range(num_batches)]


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


def _resume(workdir: Path, cfg: Config, cfg_dict: dict, trainer: Trainer, ckpt: RunCheckpointer,
            data_iter) -> tuple[LoopState, TrainState]:
    """The (loop state, train state) to continue from: the newest intact checkpoint, or a fresh
    start when none was committed (files of an interrupted first save are replaced as the run
    reaches them again). Damaged checkpoints are moved aside to <step>.damaged, never deleted."""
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


def train_and_evaluate(cfg: Config, workdir: str | Path, *, store: MotionStore | None = None,
                       progress: bool = True) -> dict:
    """Trains `cfg` in `workdir`, resuming from its newest intact checkpoint when there is one.

    Everything that can reject the config (store, model, data pipeline) runs before the work dir
    is created; the work dir is locked for the run (a second `train` on it is refused).

    Returns {"trainer", "params" (best/ by validation when kept, else the last), "last_params",
    "model_config", "config" (resolved), "steps" (steps trained), "best_step", "best_val_loss"
    (None without validation), "stopped" (why it stopped early, or None), "history"
    (metrics.jsonl rows), "seconds" (this call's training time), "ms_per_step"}.
    """
    workdir = Path(workdir)
    if store is None:
        if not cfg.data.store or not Path(cfg.data.store).exists():
            raise FileNotFoundError(
                f"data store {cfg.data.store!r} does not exist: prepare one first (e.g. "
                f"`posebert-jax prepare lafan`) or point --set data.store=PATH at one")
        store = MotionStore.open(cfg.data.store)
    model_cfg = resolve_model_config(cfg, store)
    cfg = dataclasses.replace(cfg, model=model_cfg)
    trainer = Trainer(cfg, model_cfg, store.skeleton)
    dp = parallel.setup(cfg.train.devices, cfg.train.batch_size)  # batch split over the devices
    ds = data_lib.make_train_dataset(
        store, cfg.data.train_split, window=cfg.data.window, **dp.stream_kwargs(),
        seed=cfg.train.seed, data_cfg=cfg.data, mask_cfg=cfg.mask, aug_cfg=cfg.augment,
        num_workers=cfg.train.num_workers)
    val_batches = [dp.put_batch(b, same_on_every_process=True)
                   for b in (make_val_batches(cfg, store) if cfg.train.eval_every else [])]
    workdir.mkdir(parents=True, exist_ok=True)
    with parallel.on_primary(WorkdirLock(workdir)):  # several processes: process 0 holds it
        return _train_locked(cfg, workdir, trainer, iter(ds), val_batches, progress, dp)


def _train_locked(cfg: Config, workdir: Path, trainer: Trainer, data_iter, val_batches,
                  progress: bool, dp: parallel.DataParallel) -> dict:
    cfg_dict = to_dict(cfg)
    ckpt = RunCheckpointer(workdir, keep=cfg.ckpt.keep, keep_best=cfg.ckpt.keep_best)
    loop, state = _resume(workdir, cfg, cfg_dict, trainer, ckpt, data_iter)
    if parallel.is_primary():  # the one process that writes the run's files
        truncate_metrics(workdir, loop.step)  # rows past the checkpoint are logged again
        save_config(cfg, workdir / "config.json")
    if loop.stopped:
        log.info("%s: the run already stopped at step %d (%s); use a new work dir to train on",
                 workdir, loop.step, loop.stopped)
    params, opt_state = dp.replicate((state.params, state.opt_state))  # on every device

    def save(best: bool = False):
        tree = trainer.checkpoint_tree(TrainState(params, opt_state, loop.step))
        ckpt.save(loop.step, tree, run={"loop": loop.to_json(), "iterator": data_iter.get_state()},
                  config=cfg_dict, best=best)

    t, patience = cfg.train, cfg.train.early_stop_patience
    mlog = MetricsLog(workdir) if parallel.is_primary() else parallel.NullLog()
    if loop.step < t.steps and not loop.stopped:
        mlog.write(loop.step, "run", dp.describe())  # devices and mesh of this (re)start
    bar = tqdm(total=t.steps, initial=loop.step, disable=not progress, desc="train",
               dynamic_ncols=True, leave=True)
    t0 = t_last = time.perf_counter()
    start_step = s_last = loop.step
    try:
        while loop.step < t.steps and not loop.stopped:
            batch = dp.put_batch(next(data_iter))  # this process's rows, sharded over devices
            params, opt_state, m = trainer.train_step(params, opt_state, batch, jnp.asarray(loop.step))
            loop.pending.append(m)
            loop.step += 1
            step, last = loop.step, loop.step == t.steps
            if step % t.log_every == 0 or last:
                host = jax.device_get(loop.pending)  # the only host sync of the loop
                loop.pending = []
                avg = {k: float(np.mean([h[k] for h in host])) for k in host[0]}
                now = time.perf_counter()
                avg["steps_per_s"] = (step - s_last) / max(now - t_last, 1e-9)
                t_last, s_last = now, step
                if not math.isfinite(avg["loss"]):
                    raise FloatingPointError(f"loss became {avg['loss']} at step {step}; "
                                             "lower optim.lr or set optim.clip_norm")
                mlog.write(step, "train", avg)
                bar.set_postfix(loss=f"{avg['loss']:.4g}", it_s=f"{avg['steps_per_s']:.1f}")
                if t.time_limit_s and now - t0 > t.time_limit_s:
                    loop.stopped = f"time limit {t.time_limit_s:.0f}s"
            bar.update(1)
            if val_batches and (step % t.eval_every == 0 or last or loop.stopped):
                vm = trainer.evaluate(params, val_batches)
                mlog.write(step, "val", vm)
                loop.evals_since_best += 1
                if math.isfinite(vm["loss"]) and (loop.best_val_loss is None
                                                  or vm["loss"] < loop.best_val_loss):
                    loop.best_val_loss, loop.best_step, loop.evals_since_best = vm["loss"], step, 0
                    if cfg.ckpt.keep_best:
                        save(best=True)  # committed by the next checkpoint, which names it
                bar.write(f"step {step}: val loss {vm['loss']:.4g} (best {loop.best_val_loss:.4g})")
                if patience and loop.evals_since_best >= patience:
                    loop.stopped = f"no validation improvement in {loop.evals_since_best} evaluations"
            if step % cfg.ckpt.every == 0 or last or loop.stopped:
                save()
                ckpt.prune(best_step=loop.best_step if cfg.ckpt.keep_best else None)
            if loop.stopped:
                log.info("stopping at step %d: %s", step, loop.stopped)
    finally:
        bar.close()
        mlog.close()
    seconds = time.perf_counter() - t0
    best_params = params
    if cfg.ckpt.keep_best and loop.best_step is not None:
        like = trainer.checkpoint_tree(TrainState(params, opt_state, loop.step))
        best_params = ckpt.restore(like, step=loop.best_step, best=True).state["params"]
    return dict(trainer=trainer, params=best_params, last_params=params, model_config=cfg.model,
                config=cfg, steps=loop.step, best_step=loop.best_step,
                best_val_loss=loop.best_val_loss, history=read_metrics(workdir), seconds=seconds,
                ms_per_step=1000 * seconds / max(loop.step - start_step, 1), stopped=loop.stopped)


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
