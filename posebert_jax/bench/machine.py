"""The machine a benchmark runs on and what its matmuls can do, measured in the same run.

A timing means little without the CPU, the usable cores, the load and the bf16 units it ran with,
and on a shared machine only against a peak measured right beside it: `machine_info` and the
matmul rates here give every benchmark of this package those reference numbers.
"""
from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np


def timings(fn, reps: int, *, warmup: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(wall seconds, CPU seconds of this process) of each of `reps` calls of `fn`, after
    `warmup` untimed calls (compilation and first-call dispatch caches)."""
    for _ in range(warmup):
        fn()
    walls, cpus = [], []
    for _ in range(reps):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return np.asarray(walls), np.asarray(cpus)


def median_time(fn, reps: int) -> float:
    """Median wall seconds of `reps` calls of `fn` after two untimed ones."""
    return float(np.median(timings(fn, reps)[0]))


def machine_info() -> dict:
    """CPU model, usable cores (the affinity mask, which XLA sizes its thread pool by), the bf16
    matmul hardware, the jax version and device, and the 1-minute load average."""
    import jax

    from posebert_jax.training.precision import bf16_hardware
    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    return {"cpu": model, "cores": cores, "bf16_hardware": bf16_hardware(),
            "jax": jax.__version__, "platform": jax.devices()[0].platform,
            "device": jax.devices()[0].device_kind, "load_avg_1min": load}


def jax_matmul_peak(n=(1024, 2048), dtype: str = "float32", reps: int = 5) -> float:
    """GFLOP/s of a jitted n x n x n matmul (f32 accumulation), the best over the sizes n."""
    import jax
    import jax.numpy as jnp
    best = 0.0
    for size in np.atleast_1d(n):
        size = int(size)
        a = jnp.ones((size, size), dtype)
        b = jnp.ones((size, size), dtype)
        f = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=jnp.float32))
        best = max(best, 2 * size ** 3 / median_time(lambda: f(a, b).block_until_ready(),
                                                     reps) / 1e9)
    return best


def torch_matmul_peak(n=(1024, 2048), dtype: str = "float32", reps: int = 5,
                      device: str = "cpu") -> float:
    """GFLOP/s of torch's n x n x n matmul on `device`, the best over the sizes n."""
    import torch
    dt = getattr(torch, dtype)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    best = 0.0
    for size in np.atleast_1d(n):
        a = torch.ones(int(size), int(size), dtype=dt, device=device)
        b = torch.ones(int(size), int(size), dtype=dt, device=device)

        def mm(a=a, b=b):
            a @ b
            sync()
        best = max(best, 2 * int(size) ** 3 / median_time(mm, reps) / 1e9)
    return best


def measure_peaks(n, *, bf16: bool, with_torch: bool, torch_device: str = "cpu") -> dict:
    """{jax_fp32, torch_fp32[, jax_bf16, torch_bf16]} matmul GFLOP/s, measured now."""
    peaks = {"jax_fp32": jax_matmul_peak(n)}
    if with_torch:
        peaks["torch_fp32"] = torch_matmul_peak(n, device=torch_device)
    if bf16:
        peaks["jax_bf16"] = jax_matmul_peak(n, "bfloat16")
        if with_torch:
            peaks["torch_bf16"] = torch_matmul_peak(n, "bfloat16", device=torch_device)
    return {k: round(v, 1) for k, v in peaks.items()}


def matmul_rates(k: int, reps: int) -> dict:
    """GFLOP/s of an f32 1024^3 dot and of the lafan step's widest matmul (512 tokens x 260 -> 256,
    the regressor's first layer) alone and as a K-batched dot_general (are batched dot_generals
    slower per FLOP?); from the best wall time and (in "*_cpu") from the best CPU time, the one to
    read on a core shared with other processes."""
    import jax
    import jax.numpy as jnp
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
        walls, cpus = timings(lambda fn=fn, args=args: jax.block_until_ready(fn(*args)), n,
                              warmup=1)
        out[name] = flops / walls.min() / 1e9
        out[name + "_cpu"] = flops / max(cpus.min(), 1e-9) / 1e9
    return out
