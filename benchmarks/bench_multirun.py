"""K runs in one program vs K sequential runs: throughput ratio, with and without the data pipeline.

    python benchmarks/bench_multirun.py --quick                      # ~3-5 min on 1-2 cores
    taskset -c 0 python benchmarks/bench_multirun.py --quick         # one core (1-core ratio)
    python benchmarks/bench_multirun.py --k 8 --widths all 4 --out benchmarks/results/multirun.json

Measured side by side in one process (`posebert_jax.training.multirun.bench`): rounds of `--steps` lone
train steps (`Trainer.train_step`, the lone loop's program) and `--steps` steps of each K-run
program (`multirun.make_vmapped_step`, K members differing in seed), medians over rounds.
"with data": every step draws fresh batches the way the loops do (the lone run one batch, the
group one per member, stacked on the host); "compute only": one fixed batch. Ratio =
K * t(lone step) / t(K-run step), > 1 means the K-run trains K runs faster than running them one
after another. Both wall time and this process's CPU time are reported: on a core shared with
other processes the CPU-time ratio is the one that measures the programs.

Also printed, measured in the same run: the machine (CPU model, usable cores, jax version),
a matmul peak (f32 1024^3 dot, best of N), the rate of the step's widest matmul shape lone and
batched K ways (are batched dot_generals slower per FLOP?), the programs' FLOPs per step (XLA cost
analysis) and the FLOP rate each step achieves, and the dispatch overhead of one jitted call with
the step's argument pytrees (the cost a K-run amortises).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def machine() -> dict:
    """bench.machine_info() (CPU model, usable cores, bf16 hardware, jax, load)."""
    from posebert_jax.bench.train_step import machine_info
    return machine_info()


def _best(f, *args, reps: int) -> tuple[float, float]:
    """(best wall s, best cpu s) of `reps` calls of jitted f."""
    jax.block_until_ready(f(*args))
    walls, cpus = [], []
    for _ in range(reps):
        w0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(f(*args))
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return min(walls), min(cpus)


def matmul_rates(k: int, reps: int) -> dict:
    """GFLOP/s of an f32 1024^3 dot and of the lafan step's widest matmul (512 tokens x 260 -> 256,
    the regressor's first layer) alone and as a K-batched dot_general; from the best wall time and
    (in "*_cpu") from the best CPU time, the one to read on a core shared with other processes."""
    rng = np.random.default_rng(0)
    r = lambda *s: jnp.asarray(rng.standard_normal(s), jnp.float32)  # noqa: E731
    out = {}
    m, kk, nn = 512, 260, 256
    f = 2 * m * kk * nn
    bmm = jax.jit(lambda a, b: jnp.einsum("bmk,bkn->bmn", a, b))
    for name, fn, args, flops, n in (
            ("peak_1024^3", jax.jit(jnp.dot), (r(1024, 1024), r(1024, 1024)), 2 * 1024 ** 3, reps),
            ("step_shape_lone", jax.jit(jnp.dot), (r(m, kk), r(kk, nn)), f, reps * 5),
            (f"step_shape_batched_{k}", bmm, (r(k, m, kk), r(k, kk, nn)), k * f, reps)):
        w, c = _best(fn, *args, reps=n)
        out[name] = flops / w / 1e9
        out[name + "_cpu"] = flops / max(c, 1e-9) / 1e9
    return out


def dispatch_overhead_ms(reps: int = 50) -> tuple[float, float]:
    """(wall ms, CPU ms) of a jitted identity on the lafan step's argument pytrees (params,
    optimizer state, batch, step), donated: what one step pays besides its kernels."""
    import dataclasses

    from posebert_jax.data import pipeline as data_lib
    from posebert_jax.config.loading import load_config
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.train import Trainer, _to_device
    from posebert_jax.data.derived import resolve_model_config
    cfg = load_config("lafan")
    store = MotionStore.open(cfg.data.store)
    mc = resolve_model_config(cfg, store)
    tr = Trainer(dataclasses.replace(cfg, model=mc), mc, store.skeleton)
    st = tr.init_state()
    b = _to_device(next(iter(data_lib.make_train_dataset(
        store, cfg.data.train_split, window=cfg.data.window, batch_size=cfg.train.batch_size,
        seed=0, data_cfg=cfg.data, mask_cfg=cfg.mask, aug_cfg=cfg.augment))))
    ident = jax.jit(lambda p, o, b, s: (p, o, {"loss": jnp.sum(b["valid"]) * s}),
                    donate_argnums=(0, 1))
    p, o, m = ident(st.params, st.opt_state, b, jnp.asarray(0))
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(reps):
        p, o, m = ident(p, o, b, jnp.asarray(i))
    jax.block_until_ready(m)
    return (1000 * (time.perf_counter() - t0) / reps, 1000 * (time.process_time() - c0) / reps)


def table(res: dict, k: int) -> str:
    rows = ["| mode | program | wall ms/step | CPU ms/step | ratio (wall) | ratio (CPU) | GFLOP/s (CPU) |",
            "|---|---|---|---|---|---|---|"]
    for mode in ("with_data", "compute_only"):
        if mode not in res:
            continue
        for name, r in res[mode].items():
            fl = res["programs"][name]["flops_per_step"]
            rate = fl / (r["cpu_ms_per_step"] / 1000) / 1e9 if r["cpu_ms_per_step"] else 0.0
            label = "lone (x1)" if name == "lone" else name
            ratio = "1 (ref.)" if name == "lone" else f"**{r['throughput_ratio']:.2f}x**"
            ratio_c = "1 (ref.)" if name == "lone" else f"{r['throughput_ratio_cpu']:.2f}x"
            rows.append(f"| {mode} | {label} | {r['wall_ms_per_step']:.1f} | "
                        f"{r['cpu_ms_per_step']:.1f} | {ratio} | {ratio_c} | {rate:.1f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="lafan")
    p.add_argument("--k", type=int, default=8)
    p.add_argument("--steps", type=int, default=10, help="steps per timed block")
    p.add_argument("--rounds", type=int, default=5, help="alternating blocks of each (median)")
    p.add_argument("--widths", nargs="*", default=["all"],
                   help="K-run programs: 'all' = one vmap of K; an integer w = K/w independent "
                        "vmapped chains of w members in one program")
    p.add_argument("--compute-only", action="store_true", help="skip the with-data blocks")
    p.add_argument("--quick", action="store_true",
                   help="--steps 3 --rounds 3 (~3-5 min on 1-2 quiet cores)")
    p.add_argument("--set", dest="overrides", nargs="*", default=[])
    p.add_argument("--out", help="also write the results as JSON here")
    a = p.parse_args(argv)
    if a.quick:
        a.steps, a.rounds = 3, 3
    from posebert_jax.training.multirun import bench

    widths = tuple(None if w == "all" else int(w) for w in a.widths)
    t_start = time.perf_counter()
    info = machine()
    print(f"machine: {info['cpu']}, {info['cores']} usable cores, jax {info['jax']}, "
          f"load avg {info['load_avg_1min']}", flush=True)
    mm = matmul_rates(a.k, reps=3 if a.quick else 5)
    print("matmul GFLOP/s: " + ", ".join(f"{n} {v:.1f}" for n, v in mm.items()), flush=True)
    disp = dispatch_overhead_ms()
    print(f"dispatch overhead of one jitted call with the step's pytrees: {disp[0]:.2f} ms wall, "
          f"{disp[1]:.2f} ms CPU", flush=True)
    modes = ("compute_only",) if a.compute_only else ("with_data", "compute_only")
    res = bench(a.config, a.k, a.steps, a.rounds, a.overrides, widths=widths, modes=modes)
    for name, pi in res["programs"].items():
        print(f"{name}: {pi['flops_per_step'] / 1e9:.2f} GFLOP/step (XLA cost analysis), "
              f"compiled in {pi['compile_s']:.1f} s")
    print(f"\nK={a.k} runs of `{a.config}` in one program vs {a.k} sequential runs "
          f"(median of {a.rounds} blocks of {a.steps} steps):\n")
    print(table(res, a.k))
    res.update(machine=info, matmul_gflops=mm, dispatch_overhead_ms=disp,
               seconds=time.perf_counter() - t_start, argv=sys.argv[1:])
    print(f"\ntotal {res['seconds']:.0f} s")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1, default=float))
        print("wrote", a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
