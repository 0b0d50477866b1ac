"""Throughput of K vmapped training runs (`training.multirun`) against K sequential lone runs.

    python -m posebert_jax.bench.multirun --k 8 --steps 30
    python benchmarks/bench_multirun.py --quick         # the same with machine, matmul peak, FLOPs

On a CPU core the vmapped group pays only where the lone step is small: a step bound by its
kernels (the `lafan` preset, B=32) costs K times its FLOPs whether vmapped or not, while at a
few windows per member the shared dispatch makes the group faster.
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from posebert_jax.training.device_batches import DeviceFeed, PrefetchedBatches, batch_fn
from posebert_jax.training.multirun import (GroupBatches, make_vmapped_step, member_hparams, stack,
                                            stack_host_batches)


def _flops(compiled) -> float:
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return float((ca or {}).get("flops", 0.0))


def bench(config: str = "lafan", k: int = 8, steps: int = 20, rounds: int = 3,
          overrides: list[str] = (), widths: tuple[int | None, ...] = (None,),
          modes: tuple[str, ...] = ("with_data", "compute_only")) -> dict:
    """Throughput of K vmapped runs against K sequential lone runs, measured side by side in this
    process: rounds of (`steps` lone steps, `steps` steps of each K-run program), with the data
    pipeline as the loops run it (each member its own batches: on the device feed, its window
    indices and the batch built in the program, where the config takes it; else the host
    pipeline's batches, `stack_host_batches` for the group) and compute only (one fixed batch). Every
    block is timed in wall seconds and in this process's CPU seconds (on a shared core, CPU time
    is the work done; wall time counts the other processes too).

    widths: K-run programs to time, each `make_vmapped_step(width=w)` (None = one vmap of K).
    Returns per mode and program: median ms per step (wall, cpu), the throughput ratio
    K * t_lone / t_K (wall and cpu), the compiled programs' FLOPs per step and compile seconds.
    """
    from posebert_jax.data import pipeline as data_lib
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.train import Trainer, to_device
    from posebert_jax.data.derived import resolve_model_config
    base = apply_overrides(load_config(config), list(overrides))
    store = MotionStore.open(base.data.store)
    cfgs = [apply_overrides(base, [f"train.seed={s}"]) for s in range(k)]
    model_cfg = resolve_model_config(base, store)
    cfgs = [dataclasses.replace(c, model=model_cfg) for c in cfgs]
    trainers = [Trainer(c, model_cfg, store.skeleton) for c in cfgs]
    iters = [iter(data_lib.make_train_dataset(c, store, num_workers=0)) for c in cfgs]
    lone = trainers[0]
    feeds = [DeviceFeed.for_config(c, store) for c in cfgs]
    fed = all(f is not None for f in feeds)  # "with_data" times the loops `train` runs
    if fed:  # the loops' own batch iterators: each batch built one step ahead on the device
        lone_batches = PrefetchedBatches(iter(feeds[0].stream()), batch_fn(
            feeds[0], feeds[0].device_arrays(), feeds[0].data_key(cfgs[0].train.seed)),
            to_device)
        group = GroupBatches([iter(f.stream()) for f in feeds], feeds, cfgs)
    keys = jnp.stack([t.base_key for t in trainers])
    hp = member_hparams(cfgs)
    b1 = to_device(next(iters[0]))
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
            s = jnp.asarray(i)
            if name == "lone" and fresh and fed:
                p, o, m = lone.train_step(p, o, next(lone_batches), s)
            elif name == "lone":
                b = to_device(next(iters[0])) if fresh else b1
                p, o, m = lone.train_step(p, o, b, s)
            elif fresh and fed:
                p, o, m = progs[name](p, o, next(group), s, keys, hp)
            else:
                b = stack_host_batches([next(it) for it in iters]) if fresh else bk
                p, o, m = progs[name](p, o, b, s, keys, hp)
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
               feed="device" if fed else "host",
               overrides=list(overrides))
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m posebert_jax.bench.multirun",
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
