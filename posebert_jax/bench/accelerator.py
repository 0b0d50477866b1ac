"""The accelerator check (`benchmarks/gpu_check.sh`): on a GPU machine, in one run,

1. the `smpl` train step at B=256 in fp32 and bf16: ms and the fraction of the chip's matmul peak
   (measured in the same run, n x n x n matmuls; the higher of jax's and torch's rate), beside the
   PyTorch twin on the same chip when torch sees it;
2. the loop's steps/s (the device feed building each batch in the jitted step, and the host
   pipeline beside it) against the step's;
3. the data path's windows/s against what the step consumes (B x steps/s): the device feed's
   host side (window indices) and the host pipeline.

    python -m posebert_jax.bench.accelerator [--cpu-smoke] [--json out.json]

--cpu-smoke (or POSEBERT_JAX_GPU_CHECK_CPU_SMOKE=1): the `tiny` preset at B4xT8, few steps, small
matmuls, and no device required: the whole script runs on a CPU in seconds, so a test keeps it
working on machines without a GPU. Without it, a run on a CPU-only jax says so and stops.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

SMOKE_ENV = "POSEBERT_JAX_GPU_CHECK_CPU_SMOKE"


def settings(smoke: bool) -> dict:
    if smoke:
        return dict(preset="tiny", B=4, T=8, steps=4, warmup=1, peak_n=(128, 256), loop_steps=4,
                    data_batches=3)
    return dict(preset="smpl", B=256, T=16, steps=30, warmup=3, peak_n=(4096, 8192),
                loop_steps=40, data_batches=10)


def _torch_device() -> str | None:
    try:
        import torch
    except ImportError:
        return None
    return "cuda" if torch.cuda.is_available() else None


def run(smoke: bool, json_path: str | None = None) -> int:
    import jax

    from posebert_jax.bench.data import preset_windows_per_s
    from posebert_jax.bench.loop import loop_case
    from posebert_jax.bench.machine import machine_info, measure_peaks
    from posebert_jax.bench.step import bench_case
    from posebert_jax.common.files import write_json
    s = settings(smoke)
    t0 = time.perf_counter()
    machine = machine_info()
    print(f"machine: {json.dumps(machine)}")
    platform = jax.devices()[0].platform
    if platform == "cpu" and not smoke:
        print("MISSING: jax sees no GPU (jax.devices() is CPU only): install a CUDA jax, e.g. "
              "pip install 'jax[cuda12]'; or run with --cpu-smoke to check the script itself")
        return 2
    tdev = _torch_device()
    print(f"torch on the accelerator: {tdev or 'no (torch missing or without CUDA): ours only'}")
    B, T, preset = s["B"], s["T"], s["preset"]
    steps = {}
    for prec in ("fp32", "bf16"):
        peaks = measure_peaks(s["peak_n"], bf16=prec == "bf16", with_torch=tdev is not None,
                              torch_device=tdev or "cpu")
        r = bench_case(preset, f"B{B}xT{T}", prec, steps=s["steps"], warmup=s["warmup"],
                       peaks=peaks, with_torch=tdev is not None, torch_device=tdev or "cpu")
        steps[prec] = r
        line = (f"step {preset} B{B}xT{T} {prec}: {r['jax_ms_median']:.2f} ms "
                f"(IQR {r['jax_ms_iqr'][0]:.2f}-{r['jax_ms_iqr'][1]:.2f}), "
                f"{r['jax_gflops']:.0f} GFLOP/s = {r['jax_fraction_of_peak']} of the "
                f"{r['peak_gflops_used']} GFLOP/s matmul peak (peaks {r['peaks_gflops']}), "
                f"compile {r['jax_compile_s']} s")
        if "torch_ms_median" in r:
            line += (f"; torch twin {r['torch_ms_median']:.2f} ms "
                     f"({r['torch_fraction_of_peak']} of peak), ours {r['speedup_vs_torch']}x")
        print(line, flush=True)
    loop = loop_case(preset, B, T, steps=s["loop_steps"], warmup=s["warmup"], round_steps=5,
                     with_torch=False)
    print(f"loop {preset} B{B}xT{T} fp32 ({loop['jax_feed']} feed): "
          f"{loop['jax_loop']['steps_per_s']} steps/s against the step's "
          f"{loop['jax_step']['steps_per_s']} steps/s (loop/step {loop['jax_loop_over_step']}); "
          f"on the host pipeline {loop['jax_host_loop']['steps_per_s']} steps/s", flush=True)
    need = B * 1000 / steps["fp32"]["jax_ms_median"]  # the fp32 step's consumption
    data = {}
    for feed in ("device", "host"):
        data[feed] = wps = preset_windows_per_s(preset, B, T, batches=s["data_batches"], feed=feed)
        what = ("device feed, host side (index stream + transfer)" if feed == "device"
                else "host pipeline")
        print(f"data path {preset} B{B}xT{T}, {what}: {wps:,.0f} windows/s on one host core "
              f"against {need:,.0f} windows/s the step consumes ({wps / need:.2f}x)")
    wps = data["device"]
    wall = round(time.perf_counter() - t0, 1)
    print(f"{wall} s in all")
    if json_path:
        write_json(json_path, {"machine": machine, "smoke": smoke, "steps": steps, "loop": loop,
                               "data_windows_per_s": round(wps, 1),
                               "host_pipeline_windows_per_s": round(data["host"], 1),
                               "step_consumes_windows_per_s": round(need, 1), "wall_s": wall})
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m posebert_jax.bench.accelerator", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cpu-smoke", action="store_true",
                   help=f"tiny sizes, no GPU needed (also {SMOKE_ENV}=1)")
    p.add_argument("--json", metavar="PATH")
    a = p.parse_args(argv)
    smoke = a.cpu_smoke or os.environ.get(SMOKE_ENV, "") not in ("", "0")
    return run(smoke, a.json)


if __name__ == "__main__":
    sys.exit(main())
