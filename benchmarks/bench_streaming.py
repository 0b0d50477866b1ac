"""Per-frame latency of `StreamingRefiner` (one push = one jitted step + host transfer).

    python benchmarks/bench_streaming.py [--windows 16 64] [--pushes 400]

Model: the `lafan` preset (the demo's model: D=128, L=4, 22 joints; weights random, latency does
not depend on them), PoseBERT and the bi-GRU baseline. Side by side in one process: the
streaming push (ring-buffer write + window read + model + device_get of the pose) and a bare
jitted model call on one (1, T, D) window, so the overhead of streaming is a ratio. Prints
medians, 90th percentiles and minima in ms (on a shared, loaded machine the minimum is the
closest to the unloaded cost); goal <= 2 ms at T=64.
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from posebert_jax.config.loading import load_config
from posebert_jax.models.build import build_model
from posebert_jax.inference.streaming import StreamingRefiner


def _interleaved(fa, fb, n):
    """Medians and p90s (ms) of fa and fb called alternately: both see the same machine load."""
    ta, tb = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        fa()
        t1 = time.perf_counter()
        fb()
        t2 = time.perf_counter()
        ta.append(t1 - t0)
        tb.append(t2 - t1)
    return [(1000 * np.median(t), 1000 * np.percentile(t, 90), 1000 * np.min(t)) for t in (ta, tb)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--windows", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--pushes", type=int, default=400)
    ap.add_argument("--horizon", type=int, default=5)
    args = ap.parse_args()
    base = load_config("lafan").model
    J = 22
    base = dataclasses.replace(base, input_dim=6 * J, num_joints=J)
    rng = np.random.default_rng(0)
    frames = np.linalg.qr(rng.normal(size=(args.pushes, J, 3, 3)))[0].astype(np.float32)
    print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}, lafan preset "
          f"D={base.dim} L={base.depth}")
    print("| model | T | horizon | streaming push median / p90 / min (ms) | bare model call "
          "median / min (ms) | push / bare (medians) |")
    print("|---|---|---|---|---|---|")
    for arch in ("posebert", "bigru"):
        cfg = dataclasses.replace(base, arch=arch)
        graphdef, params = nnx.split(build_model(cfg, nnx.Rngs(0)))

        def apply_fn(p, inputs, mask, **kw):
            return nnx.merge(graphdef, p)(inputs, mask, **kw)
        bare = jax.jit(lambda p, x, m: apply_fn(p, x, m)["rotmats"][0, -1])
        for T in args.windows:
            x = jnp.zeros((1, T, 6 * J))
            m = jnp.ones((1, T))
            jax.block_until_ready(bare(params, x, m))
            for h, sel in [(h, sel) for h in (0, args.horizon)
                           for sel in ((False, True) if arch == "posebert" else (False,))]:
                s = StreamingRefiner(apply_fn, params, window=T, input_dim=6 * J, num_joints=J,
                                     horizon=h, selects_frames=sel)
                s.push(frames[0])  # compile
                it = iter(range(10 ** 9))
                (med, p90, lo), (b_med, _, b_lo) = _interleaved(
                    lambda: s.push(frames[next(it) % len(frames)]),
                    lambda: jax.device_get(bare(params, x, m)), args.pushes)
                name = arch + (" (frames= fast path)" if sel else "")
                print(f"| {name} | {T} | {h} | {med:.2f} / {p90:.2f} / {lo:.2f} | {b_med:.2f} / "
                      f"{b_lo:.2f} | {med / b_med:.2f} |", flush=True)


if __name__ == "__main__":
    main()
