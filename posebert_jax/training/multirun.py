"""K training runs in one jitted program: `jax.vmap` of the pure train step over a leading K axis.

    from posebert_jax.training.multirun import train_vmapped
    results = train_vmapped([cfg_seed0, cfg_seed1, ...], ["runs/s0", "runs/s1", ...])
    posebert-jax sweep experiments/STUDY.py --vmap 8     # groups a study's points by 8
    python -m posebert_jax.training.multirun --k 8 --steps 30    # throughput: K vmapped vs K sequential
    python benchmarks/bench_multirun.py --quick         # the same with machine, matmul peak, FLOPs

K runs that share every shape train as one program whose parameters and optimizer state carry
a leading (K, ...) axis. On a CPU core it pays only where the lone step is small: with the
`lafan` preset (B=32, 512 tokens), K=8 trains at 0.95-1.09x the throughput of 8 sequential runs
(CPU time on one core, `benchmarks/bench_multirun.py`), because that step is already bound by its
kernels (XLA's FLOPs x8, the same ops, ~1 ms of dispatch in a 60-70 ms step), not by overhead;
at B=4 / 8 / 16 per member it is 1.65x / 1.40x / 1.14x. Use it where small models leave the
device idle (accelerators, small batches); `sweep --jobs` uses a CPU's cores as well. What may
differ between the members (`VMAPPABLE`): the seed (init, dropout, data order), the learning
rate (optimizer updates are linear in it: each member's update is the shared optimizer's update
times lr_k / lr_0, the same optimizer state layout as a lone run), the masked / translation
loss weights (traced arguments of the loss), and everything the data pipeline alone reads
(mask.*, augment.*, the window start stride): each member has its own data stream, validation
batches, work dir, metrics.jsonl and checkpoints in the lone run's format, so a member's dir can
be evaluated, exported or resumed by `posebert-jax train` as if it had run alone.

The step is `Trainer._train_step` itself, called with a per-member view of the trainer (its dropout
key, optimizer and loss replaced by the member's traced values), so it follows the lone run's
step whatever it computes. The Trainer's dropout keys are threefry keys, whose bits are the same
under vmap, so a member draws the lone run's dropout masks too (the equivalence test runs at
dropout 0 to keep its tolerance tight and independent of that).
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import time
from contextlib import ExitStack
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from posebert_jax.config.loading import save_config, to_dict
from posebert_jax.config.sections import Config

log = logging.getLogger(__name__)

# Config keys that may differ between the members of one vmapped group (everything else must
# be equal). Sections listed whole are read by the data pipeline only.
VMAPPABLE_KEYS = ("train.seed", "optim.lr", "train.masked_weight", "train.translation_weight",
                  "data.stride", "name")
VMAPPABLE_SECTIONS = ("mask", "augment")


class MultiRunError(ValueError):
    """Configs that cannot train as one vmapped group."""


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def _shared_part(cfg: Config) -> dict:
    return {k: v for k, v in _flat(to_dict(cfg)).items()
            if k not in VMAPPABLE_KEYS and k.split(".")[0] not in VMAPPABLE_SECTIONS}


def group_key(cfg: Config) -> str:
    """Configs with the same key can be one vmapped group."""
    return repr(sorted(_shared_part(cfg).items()))


def check_group(cfgs: list[Config]) -> None:
    """Raises MultiRunError naming the first key (outside VMAPPABLE_*) on which members differ."""
    if not cfgs:
        raise MultiRunError("a vmapped group needs at least one config")
    ref = _shared_part(cfgs[0])
    for i, c in enumerate(cfgs[1:], 1):
        cur = _shared_part(c)
        diff = sorted(k for k in set(ref) | set(cur) if ref.get(k) != cur.get(k))
        if diff:
            raise MultiRunError(f"member {i} differs from member 0 in {diff[:5]}: only "
                                f"{VMAPPABLE_KEYS[:-1]} and the {VMAPPABLE_SECTIONS} sections "
                                "may differ within a vmapped group")


# ------------------------------------------------------------------------------ the step
class _MemberView:
    """The template Trainer with a member's (traced) dropout key, optimizer and loss."""

    def __init__(self, template, **overrides):
        self._template = template
        self.__dict__.update(overrides)

    def __getattr__(self, name):
        return getattr(self._template, name)


def _scaled(tx: optax.GradientTransformation, scale) -> optax.GradientTransformation:
    """`tx` with its updates multiplied by `scale`; the same state as `tx` (a lone run's)."""
    def update(grads, state, params=None):
        updates, state = tx.update(grads, state, params)
        return jax.tree.map(lambda u: (u * scale).astype(u.dtype), updates), state
    return optax.GradientTransformation(tx.init, update)


def _check_template(trainer) -> None:
    missing = [a for a in ("base_key", "tx", "_loss", "_train_step") if not hasattr(trainer, a)]
    if missing or not isinstance(trainer._loss, partial):
        raise MultiRunError(f"Trainer no longer has {missing or ['_loss as a functools.partial']}: "
                            "posebert_jax.training.multirun needs updating to the new train step")


def make_vmapped_step(template, width: int | None = None):
    """jit(vmap(step)): (params[K], opt_state[K], batch[K], step, keys[K], hp[K]) ->
    (params[K], opt_state[K], metrics[K]); hp = {"lr_scale", "masked_weight",
    "translation_weight"} (K,) float32 arrays. Params and optimizer state are donated.

    width: members per vmapped chain (None = all K in one vmap). With width < K the program holds
    ceil(K / width) independent vmapped chains, which XLA:CPU's thunk executor may run side by
    side on several cores (bench: `benchmarks/bench_multirun.py --widths`); same maths."""
    _check_template(template)
    step_fn = type(template)._train_step

    def member(params, opt_state, batch, step, key, hp):
        loss = partial(template._loss.func, **{**template._loss.keywords,
                                               "masked_weight": hp["masked_weight"],
                                               "translation_weight": hp["translation_weight"]})
        view = _MemberView(template, base_key=key, tx=_scaled(template.tx, hp["lr_scale"]),
                           _loss=loss)
        return step_fn(view, params, opt_state, batch, step)

    vm = jax.vmap(member, in_axes=(0, 0, 0, None, 0, 0))
    if width is None:
        return jax.jit(vm, donate_argnums=(0, 1))
    if width < 1:
        raise MultiRunError(f"width must be >= 1, got {width}")

    def chains(params, opt_state, batch, step, keys, hp):
        K = keys.shape[0]
        outs = []
        for g in range(0, K, width):  # static: the group size is part of the shapes
            part = lambda t: jax.tree.map(lambda x: x[g:g + width], t)  # noqa: E731
            outs.append(vm(part(params), part(opt_state), part(batch), step, keys[g:g + width],
                           part(hp)))
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *outs)

    return jax.jit(chains, donate_argnums=(0, 1))


def stack(trees: list) -> Any:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def stack_host_batches(batches: list[dict]) -> dict:
    """K host batches (dicts of NumPy arrays) -> one device batch with a leading K axis: stacked
    on the host, one transfer per key (K x keys device puts and a stack op per key cost ~3x as
    much at K=8, lafan)."""
    return {k: jnp.asarray(np.stack([np.asarray(b[k]) for b in batches])) for k in batches[0]}


def unstack(tree, k: int) -> Any:
    return jax.tree.map(lambda x: x[k], tree)


def member_hparams(cfgs: list[Config]) -> dict:
    lr0 = cfgs[0].optim.lr
    return {"lr_scale": jnp.asarray([c.optim.lr / lr0 for c in cfgs], jnp.float32),
            "masked_weight": jnp.asarray([c.train.masked_weight for c in cfgs], jnp.float32),
            "translation_weight": jnp.asarray([c.train.translation_weight for c in cfgs], jnp.float32)}


# ------------------------------------------------------------------------------ the loop
@dataclasses.dataclass
class _Member:
    cfg: Config
    cfg_dict: dict
    workdir: Path
    trainer: Any
    data_iter: Any
    val_batches: list
    ckpt: Any
    loop: Any
    mlog: Any = None
    t_last: float = 0.0
    s_last: int = 0


def train_vmapped(cfgs: list[Config], workdirs: list[str | Path], *, store=None,
                  progress: bool = True) -> list[dict]:
    """Trains K configs (one vmapped group, see `check_group`) in their own work dirs.

    Each dir gets what `train_and_evaluate` writes (config.json, metrics.jsonl, checkpoints/,
    best/), resumable by either loop; all members must be at the same step (fresh, or
    interrupted together). Returns one dict per member with the keys of
    `train_and_evaluate`'s result except "trainer" / "params" / "last_params".
    """
    from tqdm.auto import tqdm

    from posebert_jax.data import pipeline as data_lib
    from posebert_jax.training.checkpoint import RunCheckpointer
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.train import (MetricsLog, Trainer, TrainState, _resume, make_val_batches,
                                    read_metrics, resolve_model_config, truncate_metrics)
    from posebert_jax.training.workdir import WorkdirLock

    if len(cfgs) != len(workdirs):
        raise MultiRunError(f"{len(cfgs)} configs for {len(workdirs)} work dirs")
    check_group(cfgs)
    if len({str(Path(w).resolve()) for w in workdirs}) != len(workdirs):
        raise MultiRunError("two members share a work dir")
    if store is None:
        if not cfgs[0].data.store or not Path(cfgs[0].data.store).exists():
            raise FileNotFoundError(f"data store {cfgs[0].data.store!r} does not exist")
        store = MotionStore.open(cfgs[0].data.store)
    model_cfg = resolve_model_config(cfgs[0], store)
    cfgs = [dataclasses.replace(c, model=model_cfg) for c in cfgs]
    members: list[_Member] = []
    with ExitStack() as stack_:
        for cfg, wd in zip(cfgs, workdirs):
            wd = Path(wd)
            trainer = Trainer(cfg, model_cfg, store.skeleton)
            ds = data_lib.make_train_dataset(
                store, cfg.data.train_split, window=cfg.data.window,
                batch_size=cfg.train.batch_size, seed=cfg.train.seed, data_cfg=cfg.data,
                mask_cfg=cfg.mask, aug_cfg=cfg.augment, num_workers=cfg.train.num_workers)
            val = make_val_batches(cfg, store) if cfg.train.eval_every else []
            wd.mkdir(parents=True, exist_ok=True)
            stack_.enter_context(WorkdirLock(wd))
            ckpt = RunCheckpointer(wd, keep=cfg.ckpt.keep, keep_best=cfg.ckpt.keep_best)
            it = iter(ds)
            cfg_dict = to_dict(cfg)
            loop, state = _resume(wd, cfg, cfg_dict, trainer, ckpt, it)
            truncate_metrics(wd, loop.step)
            save_config(cfg, wd / "config.json")
            m = _Member(cfg, cfg_dict, wd, trainer, it, val, ckpt, loop)
            m.state = state
            members.append(m)
        steps0 = {m.loop.step for m in members}
        if len(steps0) != 1:
            raise MultiRunError(f"members are at different steps {sorted(steps0)}: train them alone")
        return _train_group(members, progress, tqdm, TrainState, MetricsLog, read_metrics)


def _train_group(members, progress, tqdm, TrainState, MetricsLog, read_metrics) -> list[dict]:
    K = len(members)
    cfg = members[0].cfg
    t = cfg.train
    template = members[0].trainer
    vstep = make_vmapped_step(template)
    params = stack([m.state.params for m in members])
    opt_state = stack([m.state.opt_state for m in members])
    keys = jnp.stack([m.trainer.base_key for m in members])
    hp = member_hparams([m.cfg for m in members])
    active = np.array([not m.loop.stopped for m in members])
    for m in members:
        m.mlog = MetricsLog(m.workdir)
        if m.loop.step < t.steps and not m.loop.stopped:
            m.mlog.write(m.loop.step, "run", {"vmapped_members": K})
    step = members[0].loop.step
    start_step = step
    t0 = time.perf_counter()
    for m in members:
        m.t_last, m.s_last = t0, step
    bar = tqdm(total=t.steps, initial=step, disable=not progress, desc=f"train x{K}",
               dynamic_ncols=True, leave=True)

    # the step's metrics stay stacked (K,) on the device until a log step (or a checkpoint, whose
    # LoopState carries them): one host transfer for all members, no per-member slicing ops
    # (a resumed member's LoopState brings the metrics pending at its checkpoint: they go first)
    pending: list = []
    carried = [jax.device_get(list(m.loop.pending)) for m in members]

    def member_pending(host: list, k: int) -> list:
        return carried[k] + [{kk: v[k] for kk, v in h.items()} for h in host]

    def save(k: int, best: bool = False):
        m = members[k]
        m.loop.pending = member_pending(jax.device_get(pending), k)
        tree = m.trainer.checkpoint_tree(TrainState(unstack(params, k), unstack(opt_state, k),
                                                    m.loop.step))
        m.ckpt.save(m.loop.step, tree, run={"loop": m.loop.to_json(),
                                            "iterator": m.data_iter.get_state()},
                    config=m.cfg_dict, best=best)

    try:
        while step < t.steps and active.any():
            batch = stack_host_batches([next(m.data_iter) for m in members])
            # a stopped member keeps being computed (shapes are shared) but is never logged or
            # saved again: its dir holds the state it stopped with
            params, opt_state, metrics = vstep(params, opt_state, batch, jnp.asarray(step), keys, hp)
            step += 1
            last = step == t.steps
            pending.append(metrics)
            for k, m in enumerate(members):
                if active[k]:
                    m.loop.step = step
            if step % t.log_every == 0 or last:
                now = time.perf_counter()
                host = jax.device_get(pending)  # the loop's one host sync per log step
                pending = []
                for k, m in enumerate(members):
                    if not active[k]:
                        continue
                    mine = member_pending(host, k)
                    m.loop.pending, carried[k] = [], []
                    avg = {kk: float(np.mean([h[kk] for h in mine])) for kk in mine[0]}
                    avg["steps_per_s"] = (step - m.s_last) / max(now - m.t_last, 1e-9)
                    m.t_last, m.s_last = now, step
                    if not math.isfinite(avg["loss"]):
                        m.loop.stopped = f"loss became {avg['loss']} at step {step}"
                        log.warning("%s: %s; this member stops", m.workdir, m.loop.stopped)
                    m.mlog.write(step, "train", avg)
                    if t.time_limit_s and now - t0 > t.time_limit_s:
                        m.loop.stopped = f"time limit {t.time_limit_s:.0f}s"
            bar.update(1)
            for k, m in enumerate(members):
                if not active[k]:
                    continue
                if m.val_batches and (step % t.eval_every == 0 or last or m.loop.stopped):
                    vm = m.trainer.evaluate(unstack(params, k), m.val_batches)
                    m.mlog.write(step, "val", vm)
                    m.loop.evals_since_best += 1
                    if math.isfinite(vm["loss"]) and (m.loop.best_val_loss is None
                                                      or vm["loss"] < m.loop.best_val_loss):
                        m.loop.best_val_loss, m.loop.best_step = vm["loss"], step
                        m.loop.evals_since_best = 0
                        if m.cfg.ckpt.keep_best:
                            save(k, best=True)
                    p = t.early_stop_patience
                    if p and m.loop.evals_since_best >= p:
                        m.loop.stopped = f"no validation improvement in {m.loop.evals_since_best} evaluations"
                if step % m.cfg.ckpt.every == 0 or last or m.loop.stopped:
                    save(k)
                    m.ckpt.prune(best_step=m.loop.best_step if m.cfg.ckpt.keep_best else None)
                if m.loop.stopped:
                    active[k] = False
    finally:
        bar.close()
        for m in members:
            m.mlog.close()
    seconds = time.perf_counter() - t0
    return [dict(model_config=m.cfg.model, config=m.cfg, steps=m.loop.step,
                 best_step=m.loop.best_step, best_val_loss=m.loop.best_val_loss,
                 history=read_metrics(m.workdir), seconds=seconds,
                 ms_per_step=1000 * seconds / max(m.loop.step - start_step, 1),
                 stopped=m.loop.stopped, vmapped_members=K) for m in members]


# ------------------------------------------------------------------------- benchmark
def _flops(compiled) -> float:
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return float((ca or {}).get("flops", 0.0))


def bench(config: str = "lafan", k: int = 8, steps: int = 20, rounds: int = 3,
          overrides: list[str] = (), widths: tuple[int | None, ...] = (None,),
          modes: tuple[str, ...] = ("with_data", "compute_only")) -> dict:
    """Throughput of K vmapped runs against K sequential lone runs, measured side by side in this
    process: rounds of (`steps` lone steps, `steps` steps of each K-run program), with the data
    pipeline as the loops run it (each member draws its own batch: `train._to_device` for the
    lone run, `stack_host_batches` for the group) and compute only (one fixed batch). Every
    block is timed in wall seconds and in this process's CPU seconds (on a shared core, CPU time
    is the work done; wall time counts the other processes too).

    widths: K-run programs to time, each `make_vmapped_step(width=w)` (None = one vmap of K).
    Returns per mode and program: median ms per step (wall, cpu), the throughput ratio
    K * t_lone / t_K (wall and cpu), the compiled programs' FLOPs per step and compile seconds.
    """
    from posebert_jax.data import pipeline as data_lib
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.train import Trainer, _to_device
    from posebert_jax.data.derived import resolve_model_config
    base = apply_overrides(load_config(config), list(overrides))
    store = MotionStore.open(base.data.store)
    cfgs = [apply_overrides(base, [f"train.seed={s}"]) for s in range(k)]
    model_cfg = resolve_model_config(base, store)
    cfgs = [dataclasses.replace(c, model=model_cfg) for c in cfgs]
    trainers = [Trainer(c, model_cfg, store.skeleton) for c in cfgs]
    iters = [iter(data_lib.make_train_dataset(
        store, c.data.train_split, window=c.data.window, batch_size=c.train.batch_size,
        seed=c.train.seed, data_cfg=c.data, mask_cfg=c.mask, aug_cfg=c.augment)) for c in cfgs]
    lone = trainers[0]
    keys = jnp.stack([t.base_key for t in trainers])
    hp = member_hparams(cfgs)
    b1 = _to_device(next(iters[0]))
    bk = stack_host_batches([next(it) for it in iters])
    st = lone.init_state()
    state = {"lone": [st.params, st.opt_state]}
    progs, info = {}, {}
    t0 = time.perf_counter()
    c = lone.train_step.lower(state["lone"][0], state["lone"][1], b1, jnp.asarray(0)).compile()
    info["lone"] = {"flops_per_step": _flops(c), "compile_s": time.perf_counter() - t0}
    for w in widths:
        name = f"vmap{k}" if w is None or w >= k else f"vmap{w}x{-(-k // w)}"
        state[name] = [stack([t.init_params for t in trainers]),
                       stack([t.tx.init(t.init_params) for t in trainers])]
        f = make_vmapped_step(lone, None if w is None or w >= k else w)
        t0 = time.perf_counter()
        c = f.lower(*state[name], bk, jnp.asarray(0), keys, hp).compile()
        info[name] = {"flops_per_step": _flops(c), "compile_s": time.perf_counter() - t0}
        progs[name] = f

    def run(name, n, fresh):
        p, o = state[name]
        w0, c0 = time.perf_counter(), time.process_time()
        for i in range(n):
            if name == "lone":
                b = _to_device(next(iters[0])) if fresh else b1
                p, o, m = lone.train_step(p, o, b, jnp.asarray(i))
            else:
                b = stack_host_batches([next(it) for it in iters]) if fresh else bk
                p, o, m = progs[name](p, o, b, jnp.asarray(i), keys, hp)
        jax.block_until_ready(m)
        state[name] = [p, o]
        return (time.perf_counter() - w0) / n, (time.process_time() - c0) / n

    for name in state:  # warm up (the first call of a jitted function pays its dispatch cache)
        run(name, 1, False)
    res = {"programs": info}
    for mode in modes:
        times = {name: [] for name in state}
        for _ in range(rounds):
            for name in state:
                times[name].append(run(name, steps, mode == "with_data"))
        med = {name: np.median(np.asarray(v), axis=0) for name, v in times.items()}
        res[mode] = {}
        for name, (wall, cpu) in med.items():
            row = {"wall_ms_per_step": 1000 * wall, "cpu_ms_per_step": 1000 * cpu}
            if name != "lone":
                row["throughput_ratio"] = k * med["lone"][0] / wall
                row["throughput_ratio_cpu"] = k * med["lone"][1] / cpu
            res[mode][name] = row
    res.update(config=config, k=k, steps=steps, rounds=rounds, devices=str(jax.devices()),
               overrides=list(overrides))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m posebert_jax.training.multirun",
                                description="K vmapped runs vs K sequential runs: throughput ratio "
                                            "(benchmarks/bench_multirun.py adds the machine and a "
                                            "matmul peak)")
    p.add_argument("--config", default="lafan")
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--steps", type=int, default=20, help="steps per timed block")
    p.add_argument("--rounds", type=int, default=3, help="alternating blocks of each (median)")
    p.add_argument("--set", dest="overrides", nargs="*", default=[])
    a = p.parse_args(argv)
    r = bench(a.config, a.k, a.steps, a.rounds, a.overrides)
    for tag in ("with_data", "compute_only"):
        lo, x = r[tag]["lone"], r[tag][f"vmap{a.k}"]
        print(f"{tag:>12}: lone {lo['wall_ms_per_step']:.1f} ms/step, {a.k} vmapped "
              f"{x['wall_ms_per_step']:.1f} ms/step -> {x['throughput_ratio']:.2f}x the "
              f"throughput of {a.k} sequential runs (CPU time: {x['throughput_ratio_cpu']:.2f}x)")
    return 0


if __name__ == "__main__":
    import sys
    sys.exit(main())
