"""Time the two forward-kinematics traversals (unrolled per joint vs. level by level).

Run:  python benchmarks/bench_fk.py [--runs 200] [--grad]

Trees: SMPL (24 joints, depth 9) and a LAFAN1-like BVH tree (22 joints, depth 7).
Batches: 512 poses and 32 x 16 (a PoseBERT batch of 32 windows of 16 frames).
Each variant is jitted, warmed up, then timed with block_until_ready; the table shows the
median (and the 10th-90th percentile range) over --runs calls, in milliseconds, plus the
compile time of each jitted function. With --grad
it also times value_and_grad of a loss on the positions (what a training step pays).

Measured results are recorded in the docstring of posebert_jax/maths/kinematics.py's
DEFAULT_FK_METHOD choice and in the helper report.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from posebert_jax.maths.kinematics import FK_METHODS, forward_kinematics, tree_levels
from posebert_jax.maths.rotations import rotvec_to_rotmat

from posebert_jax.maths.skeleton import SMPL_PARENTS

# LAFAN1 (Ubisoft) skeleton: Hips; left leg 1-4; right leg 5-8; spine 9-11, neck 12, head 13;
# left arm 14-17 and right arm 18-21 hang off Spine2 (11).
LAFAN_PARENTS = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 12, 11, 14, 15, 16, 11, 18, 19, 20)

TREES = {"smpl24": SMPL_PARENTS, "lafan22": LAFAN_PARENTS}
BATCHES = {"512": (512,), "32x16": (32, 16)}


def _compile_ms(fn, args):
    t0 = time.perf_counter()
    fn.lower(*args).compile()
    return (time.perf_counter() - t0) * 1e3


def _time(fn, args, runs):
    out = fn(*args)
    jax.block_until_ready(out)
    for _ in range(5):
        jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    ts = np.asarray(ts) * 1e3
    return np.median(ts), np.percentile(ts, 10), np.percentile(ts, 90)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--grad", action="store_true", help="also time value_and_grad")
    args = ap.parse_args(argv)

    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}), jax {jax.__version__}, runs={args.runs}")
    rows = []
    for tname, parents in TREES.items():
        J = len(parents)
        depth = len(tree_levels(parents)[0])
        rng = np.random.default_rng(0)
        offsets = jnp.asarray(rng.normal(size=(J, 3)) * 0.1, jnp.float32)
        for bname, bshape in BATCHES.items():
            rot = rotvec_to_rotmat(jnp.asarray(rng.normal(size=bshape + (J, 3)) * 0.5, jnp.float32))
            transl = jnp.asarray(rng.normal(size=bshape + (3,)), jnp.float32)
            res = {}
            for method in FK_METHODS:
                fk = jax.jit(lambda r, o, t, m=method: forward_kinematics(r, o, parents, t, method=m))
                res[(method, "compile")] = _compile_ms(fk, (rot, offsets, transl))
                res[(method, "fwd")] = _time(fk, (rot, offsets, transl), args.runs)
                if args.grad:
                    def loss(r, o, t, m=method):
                        return jnp.sum(forward_kinematics(r, o, parents, t, method=m)[1] ** 2)
                    g = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
                    res[(method, "gcompile")] = _compile_ms(g, (rot, offsets, transl))
                    res[(method, "grad")] = _time(g, (rot, offsets, transl), args.runs)
            rows.append((tname, J, depth, bname, res))

    kinds = ["fwd", "grad"] if args.grad else ["fwd"]
    header = f"{'tree':8s} {'J':>3s} {'lvls':>4s} {'batch':>6s} {'pass':5s}" + "".join(
        f" {m + ' ms (p10-p90)':>26s}" for m in FK_METHODS) + "  faster"
    print(header)
    print("-" * len(header))
    for tname, J, depth, bname, res in rows:
        for k in kinds:
            cells = "".join(f" {res[(m, k)][0]:8.3f} ({res[(m, k)][1]:.3f}-{res[(m, k)][2]:.3f})".rjust(27)
                            for m in FK_METHODS)
            best = min(FK_METHODS, key=lambda m: res[(m, k)][0])
            print(f"{tname:8s} {J:3d} {depth:4d} {bname:>6s} {k:5s}{cells}  {best}")
    print("\ncompile (trace + XLA compile, ms):")
    for tname, J, depth, bname, res in rows:
        print(f"  {tname:8s} {bname:>6s} " + "  ".join(
            f"{m} fwd {res[(m, 'compile')]:.0f}" + (f" grad {res[(m, 'gcompile')]:.0f}" if args.grad else "")
            for m in FK_METHODS))


if __name__ == "__main__":
    main()
