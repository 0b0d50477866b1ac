"""`posebert-jax bench`: our train step against a PyTorch twin of it, side by side, one process.

    posebert-jax bench [--quick] [--json out.json] [--presets smpl lafan]
                       [--sizes B32xT16 B128xT16 B32xT64] [--precisions fp32 bf16] [--no-torch]
                       [--threads 1] [--nnx-layers]

For every preset x size x precision: the full train step (forward, loss, backward, clipping,
Adam) of ours (jitted, donated) and of `torch_twin.TorchTrainStep` (eager, fused Adam; bf16 =
CPU autocast), alternating step by step after warm-up, on the same random batch. Reports the
median and interquartile spread of wall ms/step, the median CPU ms/step (process time: steadier
on a shared machine), sequences/s, the compile time, achieved GFLOP/s from an analytic FLOP
count (`train_step_flops`, checked against XLA's cost analysis) and that as a fraction of a
matmul peak measured in the same run, right before each case (the best of jitted n x n x n
fp32 / bf16 matmuls over `--peak-n` sizes, and torch's), so that a case and its peak see the
same machine load. `--nnx-layers` also times our step built on plain nnx.Linear / nnx.Dropout
(the code before `layers.py`), alternating with the others: what that module buys, in one run.
One core, fair to both: `taskset -c N posebert-jax bench --threads 1` (XLA sizes its thread pool
by the CPU affinity; `--threads` sets torch's).
bf16 runs only where the hardware has bf16 matmul units (CPU flags amx_bf16 / avx512_bf16, or
an accelerator); elsewhere its records say "skipped". Also: the data pipeline's windows/s
against what the step consumes, and forward-kinematics throughput.
The machine is shared: compare ratios measured in one run, not absolute numbers across runs.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

SIZES = ("B32xT16", "B128xT16", "B32xT64")
PRESETS = ("smpl", "lafan")
PRECISIONS = ("fp32", "bf16")
_FILE = "posebert_jax/bench/train_step.py"


# ----------------------------------------------------------------------------- machine
def cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def bf16_hardware() -> str | None:
    """Why bf16 matmuls are fast here ("amx_bf16", "avx512_bf16", "gpu", ...), or None."""
    import jax
    platform_ = jax.devices()[0].platform
    if platform_ != "cpu":
        return platform_
    flags = cpu_flags()
    for f in ("amx_bf16", "avx512_bf16"):
        if f in flags:
            return f
    return None


def machine_info() -> dict:
    import jax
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


def _median_time(fn, reps):
    fn()
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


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
        best = max(best, 2 * size ** 3 / _median_time(lambda: f(a, b).block_until_ready(),
                                                      reps) / 1e9)
    return best


def torch_matmul_peak(n=(1024, 2048), dtype: str = "float32", reps: int = 5) -> float:
    import torch
    dt = getattr(torch, dtype)
    best = 0.0
    for size in np.atleast_1d(n):
        a, b = torch.ones(int(size), int(size), dtype=dt), torch.ones(int(size), int(size), dtype=dt)
        best = max(best, 2 * int(size) ** 3 / _median_time(lambda: a @ b, reps) / 1e9)
    return best


def measure_peaks(n, *, bf16: bool, with_torch: bool) -> dict:
    """{jax_fp32, torch_fp32[, jax_bf16, torch_bf16]} matmul GFLOP/s, measured now."""
    peaks = {"jax_fp32": jax_matmul_peak(n)}
    if with_torch:
        peaks["torch_fp32"] = torch_matmul_peak(n)
    if bf16:
        peaks["jax_bf16"] = jax_matmul_peak(n, "bfloat16")
        if with_torch:
            peaks["torch_bf16"] = torch_matmul_peak(n, "bfloat16")
    return {k: round(v, 1) for k, v in peaks.items()}


@contextlib.contextmanager
def nnx_layers():
    """Models built (and traced) inside use plain nnx.Linear and nnx.Dropout, as before
    `layers.py` (same parameters, same dropout masks): the `--nnx-layers` baseline."""
    from flax import nnx

    from posebert_jax.models import bigru
    from posebert_jax.models import posebert as model
    saved = model._linear, model._dropout, bigru._linear

    def linear(n_in, n_out, *, dtype, rngs, **kw):
        import jax.numpy as jnp
        return nnx.Linear(n_in, n_out, dtype=dtype, param_dtype=jnp.float32, rngs=rngs, **kw)

    model._linear = bigru._linear = linear
    model._dropout = lambda layer, x, key: layer(x, deterministic=key is None, rngs=key)
    try:
        yield
    finally:
        model._linear, model._dropout, bigru._linear = saved


# ----------------------------------------------------------------------------- FLOPs
def forward_matmul_flops(m, B: int, T: int) -> dict:
    """Multiply-add FLOPs (2 per MAC) of PoseBERT's forward matmuls, by part."""
    N = B * T
    inner = m.num_heads * m.head_dim
    block = (2 * N * m.dim * 3 * inner                      # to_qkv
             + 2 * 2 * B * m.num_heads * T * T * m.head_dim  # logits and attn @ v
             + 2 * N * inner * m.dim                         # to_out
             + 2 * 2 * N * m.dim * m.mlp_dim)                # fc1, fc2
    applications = m.regressor_iters * (1 if m.regressor_at_end else m.depth)
    out = m.output_dim
    reg = applications * 2 * N * ((m.dim + out) * m.mlp_dim + m.mlp_dim * out)
    if m.predict_translation:
        reg += applications * 2 * N * ((m.dim + 3) * m.mlp_dim + m.mlp_dim * 3)
    return {"embed": 2 * N * m.input_dim * m.dim, "blocks": m.depth * block, "regressors": reg,
            "noise_embed": 2 * N * m.dim if m.noise_conditioning else 0}


def train_step_flops(m, B: int, T: int) -> int:
    """Analytic matmul FLOPs of one train step: forward + backward (2x forward, less the
    embedding's input gradient, which nothing needs). Elementwise work is not counted."""
    f = forward_matmul_flops(m, B, T)
    total = sum(f.values())
    return int(3 * total - f["embed"] - f["noise_embed"])


def xla_flops(compiled) -> float | None:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float(ca["flops"]) if ca and "flops" in ca else None


# ----------------------------------------------------------------------------- inputs
def chain_skeleton(J: int, seed: int = 0):
    """A J-joint chain with random offsets: FK costs the same as any tree of J joints."""
    from posebert_jax.maths.skeleton import Skeleton
    return Skeleton(tuple(f"j{j}" for j in range(J)), tuple(range(-1, J - 1)),
                    np.random.default_rng(seed).normal(0, 0.1, (J, 3)))


def random_batch(model_cfg, B: int, T: int, seed: int = 0) -> dict:
    """NumPy batch of the train step's keys: rotation inputs of random poses, 1/8 masked."""
    from posebert_jax.maths.np_rotations import rotvec_to_rotmat
    rng = np.random.default_rng(seed)
    J = model_cfg.num_joints
    R = rotvec_to_rotmat(rng.normal(0, 0.5, (B, T, J, 3))).astype(np.float32)
    inputs = R[..., :, :2].reshape(B, T, J * 6)
    if model_cfg.input_dim > J * 6:
        inputs = np.concatenate([inputs, rng.normal(size=(B, T, model_cfg.input_dim - J * 6))], -1)
    return {"inputs": inputs.astype(np.float32),
            "mask": (rng.random((B, T)) > 0.125).astype(np.float32),
            "valid": np.ones((B, T), np.float32), "target_rotmats": R}


def parse_size(s: str) -> tuple[int, int]:
    try:
        b, t = s.upper().lstrip("B").split("XT")
        return int(b), int(t)
    except ValueError:
        raise ValueError(f"{_FILE}: size {s!r} is not of the form B32xT16") from None


def bench_config(preset: str, T: int, precision: str):
    """The preset's run config for window T at `precision` (model sizes of the preset)."""
    from posebert_jax.config.loading import load_config
    cfg = load_config(preset)
    model = dataclasses.replace(cfg.model, max_len=max(cfg.model.max_len, T),
                                dtype="bfloat16" if precision == "bf16" else "float32")
    train = dataclasses.replace(cfg.train, **({"precision": precision}
                                              if hasattr(cfg.train, "precision") else {}))
    return dataclasses.replace(cfg, model=model, train=train)


# ----------------------------------------------------------------------------- one case
def _jax_stepper(trainer, batch):
    """A closure running trainer.train_step on its own (donated) state."""
    import jax
    import jax.numpy as jnp
    state = trainer.init_state()
    carry = [state.params, state.opt_state]

    def step(i):
        carry[0], carry[1], _ = trainer.train_step(carry[0], carry[1], batch, jnp.asarray(i))
        jax.block_until_ready(carry[0])
    return step


def bench_case(preset: str, size: str, precision: str, *, steps: int, warmup: int,
               peaks: dict, with_torch: bool = True, threads: int | None = None,
               with_nnx: bool = False) -> dict:
    import jax.numpy as jnp

    from posebert_jax.training.train import Trainer
    B, T = parse_size(size)
    cfg = bench_config(preset, T, precision)
    m = cfg.model
    sk = chain_skeleton(m.num_joints)
    rec = {"preset": preset, "size": size, "precision": precision, "batch": B, "window": T,
           "peaks_gflops": dict(peaks)}
    trainer = Trainer(cfg, m, sk)
    state = trainer.init_state()
    batch_np = random_batch(m, B, T)
    batch = {k: jnp.asarray(v) for k, v in batch_np.items()}
    t0 = time.perf_counter()
    compiled = trainer.train_step.lower(state.params, state.opt_state, batch,
                                        jnp.asarray(0)).compile()
    rec["jax_compile_s"] = round(time.perf_counter() - t0, 2)
    rec["analytic_gflop"] = train_step_flops(m, B, T) / 1e9
    xf = xla_flops(compiled)
    rec["xla_gflop"] = None if xf is None else xf / 1e9
    del compiled, state
    runners = {"jax": _jax_stepper(trainer, batch)}
    if with_nnx:
        with nnx_layers():  # built and traced (first warm-up step) on the nnx layers
            runners["jax_nnx"] = _jax_stepper(Trainer(cfg, m, sk), batch)
            runners["jax_nnx"](0)

    if with_torch:
        import torch

        from posebert_jax.bench.torch_twin import TorchTrainStep
        tstep = TorchTrainStep(cfg, m, sk, precision=precision, params=trainer.init_params,
                               threads=threads)
        tbatch = {k: torch.from_numpy(v) for k, v in batch_np.items()}
        runners["torch"] = lambda i: float(tstep.step(tbatch))
    for i in range(warmup):
        for run_ in runners.values():
            run_(i)
    names = list(runners)
    times = {name: [] for name in names}
    cpu = {name: [] for name in names}
    for i in range(steps):  # alternating, order reversed every step: all see the same load
        for name in (names if i % 2 == 0 else names[::-1]):
            w0, c0 = time.perf_counter(), time.process_time()
            runners[name](warmup + i)
            times[name].append(time.perf_counter() - w0)
            cpu[name].append(time.process_time() - c0)
    peak_key = "jax_bf16" if precision == "bf16" else "jax_fp32"
    for name in names:
        ms = 1000 * np.asarray(times[name])
        q1, med, q3 = np.percentile(ms, [25, 50, 75])
        rec[f"{name}_ms_median"] = round(float(med), 2)
        rec[f"{name}_ms_iqr"] = [round(float(q1), 2), round(float(q3), 2)]
        rec[f"{name}_cpu_ms_median"] = round(1000 * float(np.median(cpu[name])), 2)
        rec[f"{name}_seq_per_s"] = round(B / (med / 1000), 1)
        rec[f"{name}_gflops"] = round(rec["analytic_gflop"] / (med / 1000), 1)
        pk = peaks.get(peak_key.replace("jax", "torch") if name == "torch" else peak_key)
        rec[f"{name}_fraction_of_peak"] = round(rec[f"{name}_gflops"] / pk, 3) if pk else None
    if "torch" in times:
        rec["speedup_vs_torch"] = round(rec["torch_ms_median"] / rec["jax_ms_median"], 3)
        rec["speedup_vs_torch_cpu"] = round(rec["torch_cpu_ms_median"] / rec["jax_cpu_ms_median"], 3)
    if "jax_nnx" in times:
        rec["speedup_vs_nnx_layers"] = round(rec["jax_nnx_ms_median"] / rec["jax_ms_median"], 3)
    rec["analytic_gflop"] = round(rec["analytic_gflop"], 3)
    rec["xla_gflop"] = None if xf is None else round(rec["xla_gflop"], 3)
    return rec


# ----------------------------------------------------------------------------- extras
def synthetic_store(path: Path, J: int, train_split: str, *, name: str = "bench",
                    lengths: tuple[int, int] = (3000, 2000)) -> Path:
    """A store of two smooth random J-joint sequences (train_split, then "val") on
    `chain_skeleton(J)`, for benchmarks that need data but no real clips."""
    from posebert_jax.maths.np_rotations import rotvec_to_rotmat
    from posebert_jax.data.store import write_store
    rng = np.random.default_rng(0)

    def seq(n, k, split):
        t = np.arange(n)[:, None, None]
        rv = 0.5 * np.sin(rng.uniform(0.02, 0.2, (1, J, 3)) * t + rng.normal(size=(1, J, 3)))
        return dict(name=f"s{k}", split=split, clip=f"s{k}.bvh", rotmats=rotvec_to_rotmat(rv),
                    root_translation=np.cumsum(rng.normal(0, 0.01, (n, 3)), 0))

    return write_store(path, name=name, skeleton=chain_skeleton(J), fps=30, source="synthetic",
                       sequences=[seq(lengths[0], 0, train_split), seq(lengths[1], 1, "val")])


def bench_data_pipeline(preset: str, B: int, T: int, batches: int = 20) -> float:
    """Windows/s of the training pipeline (the preset's data/mask/augment config) on a synthetic
    store of the preset's skeleton size (written to a temporary folder)."""
    from posebert_jax.config.loading import load_config
    from posebert_jax.data.pipeline import make_train_dataset
    from posebert_jax.data.store import MotionStore
    cfg = load_config(preset)
    J = cfg.model.num_joints
    with tempfile.TemporaryDirectory() as d:
        path = synthetic_store(Path(d) / "store", J, cfg.data.train_split, name="bench")
        store = MotionStore.open(path)
        ds = make_train_dataset(store, cfg.data.train_split, window=T, batch_size=B, seed=0,
                                data_cfg=cfg.data, mask_cfg=cfg.mask, aug_cfg=cfg.augment)
        it = iter(ds)
        for _ in range(3):
            next(it)
        t0 = time.perf_counter()
        for _ in range(batches):
            next(it)
        dt = time.perf_counter() - t0
        if hasattr(it, "close"):
            it.close()
    return batches * B / dt


def bench_fk(J: int = 22, frames: int = 32 * 16, reps: int = 20) -> float:
    """Frames/s of jitted forward kinematics (root at origin) over a (frames, J) batch."""
    import jax
    import jax.numpy as jnp

    from posebert_jax.maths.kinematics import positions_root_at_origin
    from posebert_jax.maths.np_rotations import rotvec_to_rotmat
    sk = chain_skeleton(J)
    R = jnp.asarray(rotvec_to_rotmat(np.random.default_rng(0).normal(0, .5, (frames, J, 3))),
                    jnp.float32)
    f = jax.jit(lambda r: positions_root_at_origin(r, sk))
    return frames / _median_time(lambda: f(R).block_until_ready(), reps)


# ----------------------------------------------------------------------------- table
def format_table(records: list[dict], machine: dict) -> str:
    n = "/".join(str(v) for v in machine.get("matmul_peak_n", []))
    lines = [f"machine: {machine['cpu']}, {machine['cores']} cores, bf16 hardware: "
             f"{machine['bf16_hardware'] or 'none'}, jax {machine['jax']} on {machine['platform']}"
             f" (1-min load {machine.get('load_avg_1min')}), torch threads "
             f"{machine.get('torch_threads') or 'default'}, {machine.get('wall_s')} s in all",
             f"matmul peak (best of n^3, n = {n}; GFLOP/s) measured before each case: "
             "jax fp32 / torch fp32 [/ jax bf16 / torch bf16]",
             "",
             "| preset | size | prec | jax ms (IQR) | torch ms (IQR) | speedup (cpu) | jax cpu-ms |"
             " torch cpu-ms | jax seq/s | GFLOP/step (XLA) | jax GFLOP/s | of peak | torch of"
             " peak | peaks | nnx-layers ms (ours vs it) | compile s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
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
            f"{r.get('torch_fraction_of_peak', '-')} | {pks} | {nnx_ms} | {r['jax_compile_s']} |")
    return "\n".join(lines)


def run(args) -> int:
    import jax
    if args.quick:
        steps, warmup = args.steps or 6, args.warmup or 2
    else:
        steps, warmup = args.steps or 20, args.warmup or 3
    with_torch = not args.no_torch
    if with_torch:
        try:
            import torch  # noqa: F401
        except ImportError:
            print("torch is not installed (pip install 'posebert-jax[bench]'): timing ours only")
            with_torch = False
    if args.threads and with_torch:
        import torch
        torch.set_num_threads(args.threads)
    machine = machine_info()
    machine["torch_threads"] = args.threads or None
    hw = machine["bf16_hardware"]
    want_bf16 = bool(hw) and "bf16" in args.precisions
    t_start = time.perf_counter()
    peaks = measure_peaks(args.peak_n, bf16=want_bf16, with_torch=with_torch)
    machine["matmul_peak_gflops"] = peaks  # at the start; each record has its own
    machine["matmul_peak_n"] = list(args.peak_n)
    print(f"machine: {machine}")
    records = []
    cases = [(p, s, q) for p in args.presets for s in args.sizes for q in args.precisions]
    from tqdm.auto import tqdm
    for preset, size, prec in tqdm(cases, desc="bench", disable=args.no_progress):
        if prec == "bf16" and not hw:
            records.append({"preset": preset, "size": size, "precision": prec,
                            "skipped": "no bf16 matmul hardware (no amx_bf16 / avx512_bf16 "
                                       "CPU flag, no accelerator)"})
            continue
        peaks = measure_peaks(args.peak_n, bf16=want_bf16, with_torch=with_torch)
        r = bench_case(preset, size, prec, steps=steps, warmup=warmup, peaks=peaks,
                       with_torch=with_torch, threads=args.threads, with_nnx=args.nnx_layers)
        records.append(r)
        tqdm.write(json.dumps(r))
    extras = {}
    if not args.no_extras:
        for preset in args.presets:
            B, T = parse_size(args.sizes[0])
            wps = bench_data_pipeline(preset, B, T)
            need = [r["jax_seq_per_s"] for r in records
                    if r["preset"] == preset and r["size"] == args.sizes[0] and "jax_seq_per_s" in r]
            extras[preset] = {"data_windows_per_s": round(wps, 1),
                              "step_consumes_windows_per_s": max(need) if need else None}
        from posebert_jax.config.presets import model_preset
        extras["fk_frames_per_s"] = {p: round(bench_fk(model_preset(p).num_joints), 1)
                                     for p in args.presets}
    machine["wall_s"] = round(time.perf_counter() - t_start, 1)
    table = format_table(records, machine)
    print("\n" + table)
    if extras:
        print("\n" + json.dumps(extras))
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"machine": machine, "records": records, "extras": extras}, indent=2) + "\n")
        print(f"wrote {args.json}")
    del jax
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="fewer steps (~10 min on 2 cores)")
    p.add_argument("--json", metavar="PATH", help="write {machine, records, extras} here")
    p.add_argument("--presets", nargs="+", default=list(PRESETS))
    p.add_argument("--sizes", nargs="+", default=list(SIZES), help="BxT, e.g. B32xT16")
    p.add_argument("--precisions", nargs="+", default=list(PRECISIONS), choices=PRECISIONS)
    p.add_argument("--steps", type=int, default=0, help="timed steps per side (default 20, quick 6)")
    p.add_argument("--warmup", type=int, default=0, help="untimed steps first (default 3, quick 2)")
    p.add_argument("--peak-n", type=int, nargs="+", default=[1024, 2048],
                   help="matmul sizes of the peak measurement (the best counts)")
    p.add_argument("--threads", type=int, default=0,
                   help="torch intra-op threads (0 = torch's default); XLA follows the CPU "
                        "affinity, so pin with taskset for one core")
    p.add_argument("--nnx-layers", action="store_true",
                   help="also time our step on plain nnx.Linear / nnx.Dropout (before layers.py)")
    p.add_argument("--no-torch", action="store_true", help="time ours only")
    p.add_argument("--no-extras", action="store_true", help="skip the data-pipeline and FK numbers")
    p.add_argument("--no-progress", action="store_true")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="posebert-jax bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
