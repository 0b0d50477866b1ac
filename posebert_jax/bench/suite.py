"""`posebert-jax bench`: our train step against a PyTorch twin of it, side by side, one process.

    posebert-jax bench [--quick] [--json out.json] [--presets smpl lafan]
                       [--sizes B32xT16 B128xT16 B32xT64] [--precisions fp32 bf16] [--no-torch]
                       [--threads 1] [--nnx-layers] [--torch-compile-step]
                       [--loop [--loop-size B32xT16] [--loop-steps 20] [--torch-workers 2]
                        [--no-torch-compile]]

For every preset x size x precision: the full train step (forward, loss, backward, clipping,
Adam) of ours (jitted, donated) and of `torch_twin.TorchTrainStep` (eager, fused Adam; bf16 =
CPU autocast), alternating step by step after warm-up, on the same random batch. Reports the
median and interquartile spread of wall ms/step, the median CPU ms/step (process time: steadier
on a shared machine), sequences/s, the compile time, achieved GFLOP/s from an analytic FLOP
count (`flops.train_step_flops`, checked against XLA's cost analysis) and that as a fraction of
a matmul peak measured in the same run, right before each case (the best of jitted n x n x n
fp32 / bf16 matmuls over `--peak-n` sizes, and torch's), so that a case and its peak see the
same machine load. `--nnx-layers` also times our step built on plain nnx.Linear / nnx.Dropout
(`models.layers.nnx_reference`) instead of the fast layers of `models.layers`, alternating with
the others, so what those layers are worth is measured in one run. One core, fair to both: `taskset -c N posebert-jax bench --threads 1`
(XLA sizes its thread pool by the CPU affinity; `--threads` sets torch's).
bf16 runs only where the hardware has bf16 matmul units (CPU flags amx_bf16 / avx512_bf16, or
an accelerator); elsewhere its records say "skipped". Also: the data pipeline's windows/s
against what the step consumes, and forward-kinematics throughput. `--loop` (`bench.loop`) times
the whole training loop per preset: our data pipeline feeding our step against the twin fed by a
torch DataLoader with worker processes (per window, batched, and batched under torch.compile).
Every fraction of peak is of the higher of jax's and torch's matmul rates at that precision;
`torch_threads` is torch.get_num_threads() as it ran.
The machine is shared: compare ratios measured in one run, not absolute numbers across runs.
"""
from __future__ import annotations

import argparse
import json
import time

SIZES = ("B32xT16", "B128xT16", "B32xT64")
PRESETS = ("smpl", "lafan")
PRECISIONS = ("fp32", "bf16")


def format_table(records: list[dict], machine: dict) -> str:
    """The Markdown table of the records, under a line on the machine and its peaks."""
    n = "/".join(str(v) for v in machine.get("matmul_peak_n", []))
    lines = [f"machine: {machine['cpu']}, {machine['cores']} cores, bf16 hardware: "
             f"{machine['bf16_hardware'] or 'none'}, jax {machine['jax']} on {machine['platform']}"
             f" (1-min load {machine.get('load_avg_1min')}), torch threads "
             f"{machine.get('torch_threads') or 'default'}, {machine.get('wall_s')} s in all",
             f"matmul peak (best of n^3, n = {n}; GFLOP/s) measured before each case: "
             "jax fp32 / torch fp32 [/ jax bf16 / torch bf16]; both fractions of peak are of the"
             " higher one (used)",
             "",
             "| preset | size | prec | jax ms (IQR) | torch ms (IQR) | speedup (cpu) | jax cpu-ms |"
             " torch cpu-ms | jax seq/s | GFLOP/step (XLA) | jax GFLOP/s | of peak | torch of"
             " peak | peaks | nnx-layers ms (ours vs it) | compile s | torch.compile ms (ours vs"
             " it) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        if r.get("skipped"):
            lines.append(f"| {r['preset']} | {r['size']} | {r['precision']} | skipped: "
                         f"{r['skipped']} ||||||||||||")
            continue
        pk = r.get("peaks_gflops", {})
        pks = " / ".join(f"{pk[k]:.0f}" for k in ("jax_fp32", "torch_fp32", "jax_bf16",
                                                     "torch_bf16") if k in pk)
        nnx_ms = (f"{r['jax_nnx_ms_median']:.1f} ({r['speedup_vs_nnx_layers']})"
                  if "jax_nnx_ms_median" in r else "-")

        compiled = (f"{r['torch_compiled_ms_median']:.1f} ({r['speedup_vs_torch_compiled']})"
                    if "torch_compiled_ms_median" in r else r.get("torch_compiled_skipped", "-"))

        def ms(name):
            if f"{name}_ms_median" not in r:
                return "-"
            q = r[f"{name}_ms_iqr"]
            return f"{r[f'{name}_ms_median']:.1f} ({q[0]:.0f}-{q[1]:.0f})"
        lines.append(
            f"| {r['preset']} | {r['size']} | {r['precision']} | {ms('jax')} | {ms('torch')} | "
            f"{r.get('speedup_vs_torch', '-')} ({r.get('speedup_vs_torch_cpu', '-')}) | "
            f"{r['jax_cpu_ms_median']:.0f} | {r.get('torch_cpu_ms_median', '-')} | "
            f"{r['jax_seq_per_s']:.0f} | {r['analytic_gflop']:.2f} ({r['xla_gflop']:.2f}) | "
            f"{r['jax_gflops']:.0f} | {r['jax_fraction_of_peak']} | "
            f"{r.get('torch_fraction_of_peak', '-')} | {pks} (used {r.get('peak_gflops_used')}) | "
            f"{nnx_ms} | {r['jax_compile_s']} | {compiled} |")
    return "\n".join(lines)


def run(args) -> int:
    """`posebert-jax bench` with its parsed arguments (`add_arguments`)."""
    from tqdm.auto import tqdm

    from posebert_jax.bench.data import preset_windows_per_s
    from posebert_jax.bench.fk import fk_frames_per_s
    from posebert_jax.bench.inputs import parse_size
    from posebert_jax.bench.machine import machine_info, measure_peaks
    from posebert_jax.bench.step import bench_case
    from posebert_jax.common.files import write_json
    from posebert_jax.config.presets import model_preset
    if args.quick:
        steps, warmup = args.steps or 20, args.warmup or 2
    else:
        steps, warmup = args.steps or 20, args.warmup or 3
    machine = machine_info()  # starts jax's CPU client before torch sets up its thread pool
    with_torch = not args.no_torch
    if with_torch:
        try:
            import torch
        except ImportError:
            print("torch is not installed (pip install 'posebert-jax[bench]'): timing ours only")
            with_torch = False
    if args.threads and with_torch:
        torch.set_num_threads(args.threads)
    machine["torch_threads"] = torch.get_num_threads() if with_torch else None  # the real count
    hw = machine["bf16_hardware"]
    want_bf16 = bool(hw) and "bf16" in args.precisions
    t_start = time.perf_counter()
    peaks = measure_peaks(args.peak_n, bf16=want_bf16, with_torch=with_torch)
    machine["matmul_peak_gflops"] = peaks  # at the start; each record has its own
    machine["matmul_peak_n"] = list(args.peak_n)
    print(f"machine: {machine}")
    records = []
    cases = [(p, s, q) for p in args.presets for s in args.sizes for q in args.precisions]
    for preset, size, prec in tqdm(cases, desc="bench", disable=args.no_progress):
        if prec == "bf16" and not hw:
            records.append({"preset": preset, "size": size, "precision": prec,
                            "skipped": "no bf16 matmul hardware (no amx_bf16 / avx512_bf16 "
                                       "CPU flag, no accelerator)"})
            continue
        peaks = measure_peaks(args.peak_n, bf16=want_bf16, with_torch=with_torch)
        r = bench_case(preset, size, prec, steps=steps, warmup=warmup, peaks=peaks,
                       with_torch=with_torch, threads=args.threads, with_nnx=args.nnx_layers,
                       torch_compile=with_torch and args.torch_compile_step)
        records.append(r)
        tqdm.write(json.dumps(r))
    extras = {}
    if not args.no_extras:
        for preset in args.presets:
            B, T = parse_size(args.sizes[0])
            wps = preset_windows_per_s(preset, B, T)
            fed = preset_windows_per_s(preset, B, T, batches=100, feed="device")
            need = [r["jax_seq_per_s"] for r in records
                    if r["preset"] == preset and r["size"] == args.sizes[0] and "jax_seq_per_s" in r]
            extras[preset] = {"data_windows_per_s": round(wps, 1),
                              "device_feed_host_windows_per_s": round(fed, 1),
                              "step_consumes_windows_per_s": max(need) if need else None}
        extras["fk_frames_per_s"] = {p: round(fk_frames_per_s(model_preset(p).num_joints), 1)
                                     for p in args.presets}
    loop_records = []
    if args.loop:
        from posebert_jax.bench.loop import format_loop_table, loop_case
        for preset in args.presets:
            B, T = parse_size(args.loop_size)
            r = loop_case(preset, B, T, steps=max(args.loop_steps, 1), warmup=warmup,
                          round_steps=args.loop_round, torch_workers=args.torch_workers,
                          with_torch=with_torch, torch_compile=not args.no_torch_compile,
                          threads=args.threads)
            loop_records.append(r)
            tqdm.write(json.dumps(r))
    machine["wall_s"] = round(time.perf_counter() - t_start, 1)
    table = format_table(records, machine)
    print("\n" + table)
    if loop_records:
        print("\nloop (our pipeline + step vs the twin fed by a DataLoader; steps/s, IQR of "
              "ms/step over rounds):\n" + format_loop_table(loop_records))
    if extras:
        print("\n" + json.dumps(extras))
    if args.json:
        write_json(args.json, {"machine": machine, "records": records, "extras": extras,
                               "loop": loop_records})
        print(f"wrote {args.json}")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="fewer warm-up steps")
    p.add_argument("--json", metavar="PATH", help="write {machine, records, extras} here")
    p.add_argument("--presets", nargs="+", default=list(PRESETS))
    p.add_argument("--sizes", nargs="+", default=list(SIZES), help="BxT, e.g. B32xT16")
    p.add_argument("--precisions", nargs="+", default=list(PRECISIONS), choices=PRECISIONS)
    p.add_argument("--steps", type=int, default=0, help="timed steps per side (default 20)")
    p.add_argument("--warmup", type=int, default=0, help="untimed steps first (default 3, quick 2)")
    p.add_argument("--peak-n", type=int, nargs="+", default=[1024, 2048],
                   help="matmul sizes of the peak measurement (the best counts)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch intra-op threads (0 = torch's default); XLA follows the CPU "
                        "affinity, so pin with taskset for one core")
    p.add_argument("--nnx-layers", action="store_true",
                   help="also time our step on plain nnx.Linear / nnx.Dropout instead of the "
                        "model's own layer helpers")
    p.add_argument("--no-torch", action="store_true", help="time ours only")
    p.add_argument("--no-extras", action="store_true", help="skip the data-pipeline and FK numbers")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--loop", action="store_true",
                   help="also time the whole loop per preset: our data pipeline feeding our step "
                        "against the twin fed by a torch DataLoader with worker processes")
    p.add_argument("--loop-size", default="B32xT16", help="BxT of the loop cases")
    p.add_argument("--loop-steps", type=int, default=20, help="timed steps per loop side")
    p.add_argument("--loop-round", type=int, default=2,
                   help="steps per timed round of the loop (the IQR is over rounds)")
    p.add_argument("--torch-workers", type=int, default=2,
                   help="DataLoader worker processes of the twin's loop")
    p.add_argument("--no-torch-compile", action="store_true",
                   help="skip the loop's torch.compile column")
    p.add_argument("--torch-compile-step", action="store_true",
                   help="also time the twin's step under torch.compile in the step table")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="posebert-jax bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
