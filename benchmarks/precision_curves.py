"""fp32 vs bf16 mixed precision: loss curves side by side (same seed, same batches).

    python benchmarks/precision_curves.py --preset tiny --steps 300
    python benchmarks/precision_curves.py --preset lafan --steps 200 [--store DIR]

Trains the preset's model with train.precision=fp32 and =bf16 on the same stream of batches
(the preset's data pipeline over a synthetic store of its skeleton size, or --store), and
prints the mean training loss per block of steps for both, their ratio, and the seed-to-seed
spread of fp32 itself (a second fp32 run with another dropout seed) as the noise yardstick.
"""
from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from posebert_jax.bench.inputs import synthetic_store
from posebert_jax.config.loading import apply_overrides, load_config
from posebert_jax.data.derived import resolve_model_config
from posebert_jax.data.pipeline import make_train_dataset
from posebert_jax.data.store import MotionStore
from posebert_jax.training.step import train_step
from posebert_jax.training.train import Trainer


def curve(cfg, store, steps: int, dropout_seed: int) -> tuple[np.ndarray, float]:
    model_cfg = resolve_model_config(cfg, store)
    cfg = dataclasses.replace(cfg, model=model_cfg)
    tr = Trainer(cfg, model_cfg, store.skeleton)
    # the same init (train.seed) for every curve, dropout from `dropout_seed`
    step_fn = jax.jit(partial(train_step, tr.graphdef, tr.tx, tr.loss,
                              base_key=jax.random.key(dropout_seed, impl="unsafe_rbg")),
                      donate_argnums=(0, 1))
    ds = make_train_dataset(cfg, store, seed=0, num_workers=0)
    it = iter(ds)
    st = tr.init_state()
    p, o = st.params, st.opt_state
    losses = []
    t0 = time.perf_counter()
    for s in range(steps):
        b = {k: jnp.asarray(v) for k, v in next(it).items()}
        p, o, m = step_fn(p, o, b, jnp.asarray(s))
        losses.append(m["loss"])
    losses = np.asarray(jax.device_get(losses))
    return losses, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--block", type=int, default=50)
    ap.add_argument("--store", default=None)
    a = ap.parse_args()
    base = apply_overrides(load_config(a.preset), [f"train.steps={a.steps}"])
    with tempfile.TemporaryDirectory() as d:
        store = MotionStore.open(a.store or synthetic_store(
            Path(d) / "s", base.model.num_joints, base.data.train_split, name="curves",
            lengths=(4000, 1000)))
        runs = {}
        for name, prec, seed in (("fp32", "fp32", 0), ("bf16", "bf16", 0), ("fp32_seed1", "fp32", 1)):
            cfg = apply_overrides(base, [f"train.precision={prec}"])
            runs[name] = curve(cfg, store, a.steps, seed)
            print(f"{name}: {runs[name][1]:.1f} s for {a.steps} steps")
    nb = a.steps // a.block
    print(f"\n{a.preset}: mean training loss per {a.block} steps")
    print(f"{'steps':>10} {'fp32':>10} {'bf16':>10} {'bf16/fp32':>10} {'fp32 seed 1':>12} {'seed1/fp32':>11}")
    for i in range(nb):
        sl = slice(i * a.block, (i + 1) * a.block)
        f, b, f1 = (float(np.mean(runs[k][0][sl])) for k in ("fp32", "bf16", "fp32_seed1"))
        print(f"{i * a.block:>4}-{(i + 1) * a.block:<5} {f:10.4f} {b:10.4f} {b / f:10.3f} {f1:12.4f} {f1 / f:11.3f}")


if __name__ == "__main__":
    main()
