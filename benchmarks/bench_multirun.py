"""K runs in one program vs K sequential runs: throughput ratio, with and without the data pipeline.

    python benchmarks/bench_multirun.py --quick                      # ~3-5 min on 1-2 cores
    taskset -c 0 python benchmarks/bench_multirun.py --quick         # one core (1-core ratio)
    python benchmarks/bench_multirun.py --k 8 --widths all 4 --out benchmarks/results/multirun.json

Measured side by side in one process (`posebert_jax.bench.multirun.bench`): rounds of `--steps`
lone train steps (the lone loop's program) and `--steps` steps of each K-run program
(`training.multirun.make_vmapped_step`, K members differing in seed), medians over rounds.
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


def table(res: dict, k: int) -> str:
    """The Markdown table of `bench`'s result: per mode and program, ms/step and the ratios."""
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
    from posebert_jax.bench.machine import machine_info, matmul_rates
    from posebert_jax.bench.step import dispatch_overhead_ms
    from posebert_jax.common.files import atomic_write
    from posebert_jax.bench.multirun import bench

    widths = tuple(None if w == "all" else int(w) for w in a.widths)
    t_start = time.perf_counter()
    info = machine_info()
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
        atomic_write(a.out, json.dumps(res, indent=1, default=float))
        print("wrote", a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
