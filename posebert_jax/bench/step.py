"""Timing the train step: ours (jitted, donated) beside the PyTorch twin and, optionally, beside
ours built on plain nnx layers (`models.layers.nnx_reference`), alternating step by step on one
random batch.

Alternating, with the order reversed every step, makes every side see the same machine load,
so the ratios of one run hold on a shared machine where absolute times drift.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from posebert_jax.bench.flops import train_step_flops, xla_flops
from posebert_jax.bench.inputs import bench_skeleton, parse_size, random_batch, with_window


def ratio(a: float, b: float) -> float:
    """a / b to 3 significant digits (3 decimals would leave 0.036 of a 0.0364 ratio)."""
    return float(f"{a / b:.3g}")


def bench_config(preset: str, T: int, precision: str, overrides=()):
    """The preset's run config (plus "section.key=value" overrides) for window T at `precision`
    ("fp32" | "bf16": the model's dtype and train.precision), model sizes of the preset."""
    from posebert_jax.config.loading import apply_overrides, load_config
    cfg = with_window(apply_overrides(load_config(preset), list(overrides)), T)
    model = dataclasses.replace(cfg.model, dtype="bfloat16" if precision == "bf16" else "float32")
    train = dataclasses.replace(cfg.train, precision=precision)
    return dataclasses.replace(cfg, model=model, train=train)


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
               with_nnx: bool = False, overrides=(), torch_compile: bool = False,
               torch_device: str = "cpu") -> dict:
    """One record of `posebert-jax bench`: the train step of `preset` at `size` ("B32xT16") and
    `precision`, ours [, the torch twin's, ours on nnx layers]: compile time, analytic and XLA
    FLOPs, then per side the median and IQR of wall ms/step, median CPU ms/step, sequences/s,
    GFLOP/s and its fraction of the higher of the two libraries' peaks of that precision in
    `peaks` (None where `peaks` has none). torch_device: where the twin runs ("cuda" on a GPU)."""
    import jax.numpy as jnp

    from posebert_jax.training.train import Trainer
    B, T = parse_size(size)
    cfg = bench_config(preset, T, precision, overrides)
    m = cfg.model
    sk = bench_skeleton(preset, m.num_joints)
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
        from posebert_jax.models.layers import nnx_reference
        with nnx_reference():  # built and traced (first warm-up step) on the nnx layers
            runners["jax_nnx"] = _jax_stepper(Trainer(cfg, m, sk), batch)
            runners["jax_nnx"](0)

    if with_torch:
        import torch

        from posebert_jax.bench.torch_twin import TorchTrainStep
        tstep = TorchTrainStep(cfg, m, sk, precision=precision, params=trainer.init_params,
                               threads=threads, device=torch_device)
        tbatch = {k: torch.from_numpy(v).to(torch_device) for k, v in batch_np.items()}
        runners["torch"] = lambda i: float(tstep.step(tbatch))
        if torch_compile:
            compiled_step, why = compiled_twin(cfg, m, sk, precision, trainer.init_params, threads,
                                               tbatch, device=torch_device)
            if compiled_step is None:
                rec["torch_compiled_skipped"] = why
            else:
                runners["torch_compiled"] = lambda i: float(compiled_step.step(tbatch))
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
    # one peak for every side, the higher of the two libraries' matmul rates: the fractions are
    # then of the same machine, and a slow matmul library cannot raise its own side's fraction
    prec = "bf16" if precision == "bf16" else "fp32"
    pk = max((v for k, v in peaks.items() if k.endswith(prec) and v), default=None)
    rec["peak_gflops_used"] = pk
    for name in names:
        ms = 1000 * np.asarray(times[name])
        q1, med, q3 = np.percentile(ms, [25, 50, 75])
        rec[f"{name}_ms_median"] = round(float(med), 2)
        rec[f"{name}_ms_iqr"] = [round(float(q1), 2), round(float(q3), 2)]
        rec[f"{name}_cpu_ms_median"] = round(1000 * float(np.median(cpu[name])), 2)
        rec[f"{name}_seq_per_s"] = round(B / (med / 1000), 1)
        rec[f"{name}_gflops"] = round(rec["analytic_gflop"] / (med / 1000), 1)
        rec[f"{name}_fraction_of_peak"] = round(rec[f"{name}_gflops"] / pk, 3) if pk else None
    if "torch" in times:
        rec["speedup_vs_torch"] = ratio(rec["torch_ms_median"], rec["jax_ms_median"])
        rec["speedup_vs_torch_cpu"] = ratio(rec["torch_cpu_ms_median"], rec["jax_cpu_ms_median"])
    if "torch_compiled" in times:
        rec["speedup_vs_torch_compiled"] = ratio(rec["torch_compiled_ms_median"],
                                                  rec["jax_ms_median"])
    if "jax_nnx" in times:
        rec["speedup_vs_nnx_layers"] = ratio(rec["jax_nnx_ms_median"], rec["jax_ms_median"])
    rec["analytic_gflop"] = round(rec["analytic_gflop"], 3)
    rec["xla_gflop"] = None if xf is None else round(rec["xla_gflop"], 3)
    return rec


def compiled_twin(cfg, model_cfg, skeleton, precision, params, threads, batch, *,
                  device: str = "cpu"):
    """(a `TorchTrainStep` under torch.compile, already compiled by one step on `batch`, None)
    or (None, why it cannot run here: the compiler's error, first line)."""
    from posebert_jax.bench.torch_twin import TorchTrainStep
    try:
        st = TorchTrainStep(cfg, model_cfg, skeleton, precision=precision, params=params,
                            threads=threads, compile=True, device=device)
        st.step(batch)
    except Exception as e:  # noqa: BLE001 - inductor fails in many ways (no compiler, no triton)
        msg = (str(e).strip().splitlines() or [""])[0][:200]
        return None, f"torch.compile failed: {type(e).__name__}: {msg}"
    return st, None


def dispatch_overhead_ms(reps: int = 50) -> tuple[float, float]:
    """(wall ms, CPU ms) of a jitted identity on the lafan step's argument pytrees (params,
    optimizer state, one batch of the prepared lafan store, step), donated: what one step pays
    besides its kernels, and what a K-run program amortises over its K members."""
    import jax
    import jax.numpy as jnp

    from posebert_jax.config.loading import load_config
    from posebert_jax.data.derived import resolve_model_config
    from posebert_jax.data.pipeline import make_train_dataset
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.train import Trainer
    cfg = load_config("lafan")
    store = MotionStore.open(cfg.data.store)
    mc = resolve_model_config(cfg, store)
    tr = Trainer(dataclasses.replace(cfg, model=mc), mc, store.skeleton)
    st = tr.init_state()
    host = next(iter(make_train_dataset(cfg, store, seed=0, num_workers=0)))
    b = {k: jnp.asarray(v) for k, v in host.items()}
    ident = jax.jit(lambda p, o, b, s: (p, o, {"loss": jnp.sum(b["valid"]) * s}),
                    donate_argnums=(0, 1))
    p, o, m = ident(st.params, st.opt_state, b, jnp.asarray(0))
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(reps):
        p, o, m = ident(p, o, b, jnp.asarray(i))
    jax.block_until_ready(m)
    return (1000 * (time.perf_counter() - t0) / reps, 1000 * (time.process_time() - c0) / reps)
