"""Train-step speed of a preset: ms/step and sequences/s of the jitted pure train step.

    python benchmarks/bench_train_step.py --preset smpl --batch 32 --window 16 [--repeats 30]

Random inputs of the right shapes (the data pipeline is measured by bench_data.py); prints the
median and quartiles over repeats after compilation. The machine is shared: compare ratios
measured in one run.
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from posebert_jax.config.loading import apply_overrides, load_config
from posebert_jax.maths.rotations import rotvec_to_rotmat
from posebert_jax.maths.skeleton import Skeleton
from posebert_jax.training.train import Trainer


def random_batch(model_cfg, B, T, seed=0):
    rng = np.random.default_rng(seed)
    J = model_cfg.num_joints
    R = np.asarray(rotvec_to_rotmat(rng.normal(0, 0.5, (B, T, J, 3)).astype(np.float32)))
    inputs = R[..., :, :2].reshape(B, T, J * 6)
    if model_cfg.input_dim > J * 6:
        inputs = np.concatenate([inputs, rng.normal(size=(B, T, model_cfg.input_dim - J * 6))], -1)
    mask = (rng.random((B, T)) > 0.125).astype(np.float32)
    return {"inputs": jnp.asarray(inputs, jnp.float32), "mask": jnp.asarray(mask),
            "valid": jnp.ones((B, T), jnp.float32), "target_rotmats": jnp.asarray(R),
            "target_root": jnp.zeros((B, T, 3), jnp.float32)}


def bench(preset: str, B: int, T: int, repeats: int, overrides=()) -> dict:
    cfg = apply_overrides(load_config(preset), list(overrides))
    J = cfg.model.num_joints
    # Any tree of J joints for the position loss (its FK cost is the same for a chain).
    skeleton = Skeleton(tuple(f"j{j}" for j in range(J)), tuple(range(-1, J - 1)),
                        np.random.default_rng(0).normal(0, 0.1, (J, 3)))
    trainer = Trainer(cfg, cfg.model, skeleton)
    state = trainer.init_state()
    params, opt = state.params, state.opt_state
    batch = random_batch(cfg.model, B, T)
    t0 = time.perf_counter()
    params, opt, m = trainer.train_step(params, opt, batch, jnp.asarray(0))
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    times = []
    for s in range(repeats):
        t0 = time.perf_counter()
        params, opt, m = trainer.train_step(params, opt, batch, jnp.asarray(s + 1))
        jax.block_until_ready(params)
        times.append(time.perf_counter() - t0)
    q1, med, q3 = np.percentile(np.asarray(times) * 1000, [25, 50, 75])
    return dict(preset=preset, B=B, T=T, compile_s=compile_s, ms=med, q1=q1, q3=q3,
                seq_per_s=B / (med / 1000))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", nargs="+", default=["smpl", "lafan"])
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--window", type=int, default=16)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--set", dest="overrides", nargs="*", default=[])
    a = p.parse_args()
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {jax.device_count()} device(s)")
    print(f"{'preset':<8}{'B':>4}{'T':>4}{'compile s':>11}{'ms/step':>10}{'[q1, q3]':>18}{'seq/s':>9}")
    for name in a.preset:
        r = bench(name, a.batch, a.window, a.repeats, a.overrides)
        print(f"{r['preset']:<8}{r['B']:>4}{r['T']:>4}{r['compile_s']:>11.1f}{r['ms']:>10.1f}"
              f"   [{r['q1']:6.1f}, {r['q3']:6.1f}]{r['seq_per_s']:>9.0f}")


if __name__ == "__main__":
    main()
