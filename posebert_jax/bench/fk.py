"""Forward-kinematics speed: the throughput the train step's position loss pays for, and the
two traversals of `maths.kinematics` (unrolled per joint vs. level by level) side by side.

    python benchmarks/bench_fk.py [--runs 200] [--grad]

`main` (the script above): trees SMPL (24 joints, depth 9) and LAFAN1 (22 joints, depth 8);
batches of 512 poses and 32 x 16 (a PoseBERT batch of 32 windows of 16 frames). Each variant is
jitted, warmed up, then timed with block_until_ready; the table shows the median (and the
10th-90th percentile range) over --runs calls, in milliseconds, plus the compile time of each
jitted function. With --grad it also times value_and_grad of a loss on the positions (what a
training step pays). Its numbers chose `maths.kinematics.DEFAULT_FK_METHOD`.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from posebert_jax.bench.inputs import LAFAN_PARENTS, chain_skeleton
from posebert_jax.bench.machine import median_time, timings

BATCHES = {"512": (512,), "32x16": (32, 16)}


def fk_frames_per_s(J: int = 22, frames: int = 32 * 16, reps: int = 20) -> float:
    """Frames/s of jitted forward kinematics (root at origin) over a (frames, J) batch."""
    import jax
    import jax.numpy as jnp

    from posebert_jax.maths.kinematics import positions_root_at_origin
    from posebert_jax.maths.np_rotations import rotvec_to_rotmat
    sk = chain_skeleton(J)
    R = jnp.asarray(rotvec_to_rotmat(np.random.default_rng(0).normal(0, .5, (frames, J, 3))),
                    jnp.float32)
    f = jax.jit(lambda r: positions_root_at_origin(r, sk))
    return frames / median_time(lambda: f(R).block_until_ready(), reps)


def _compile_ms(fn, args) -> float:
    t0 = time.perf_counter()
    fn.lower(*args).compile()
    return (time.perf_counter() - t0) * 1e3


def _ms_spread(fn, args, runs) -> tuple[float, float, float]:
    """(median, 10th, 90th percentile) ms of `runs` calls after six untimed ones."""
    import jax
    ts = 1e3 * timings(lambda: jax.block_until_ready(fn(*args)), runs, warmup=6)[0]
    return np.median(ts), np.percentile(ts, 10), np.percentile(ts, 90)


def compare_methods(runs: int, grad: bool = False) -> list[tuple]:
    """Rows (tree, J, depth, batch, {(method, pass): value}) with pass "fwd" / "grad" (median,
    p10, p90 ms) and "compile" / "gcompile" (ms), for every FK method on every tree and batch."""
    import jax
    import jax.numpy as jnp

    from posebert_jax.maths.kinematics import FK_METHODS, forward_kinematics, tree_levels
    from posebert_jax.maths.rotations import rotvec_to_rotmat
    from posebert_jax.maths.skeleton import SMPL_PARENTS
    rows = []
    for tname, parents in {"smpl24": SMPL_PARENTS, "lafan22": LAFAN_PARENTS}.items():
        J = len(parents)
        depth = len(tree_levels(parents)[0])
        rng = np.random.default_rng(0)
        offsets = jnp.asarray(rng.normal(size=(J, 3)) * 0.1, jnp.float32)
        for bname, bshape in BATCHES.items():
            rot = rotvec_to_rotmat(jnp.asarray(rng.normal(size=bshape + (J, 3)) * 0.5, jnp.float32))
            transl = jnp.asarray(rng.normal(size=bshape + (3,)), jnp.float32)
            args = (rot, offsets, transl)
            res = {}
            for method in FK_METHODS:
                fk = jax.jit(lambda r, o, t, m=method: forward_kinematics(r, o, parents, t, method=m))
                res[(method, "compile")] = _compile_ms(fk, args)
                res[(method, "fwd")] = _ms_spread(fk, args, runs)
                if grad:
                    def loss(r, o, t, m=method):
                        return jnp.sum(forward_kinematics(r, o, parents, t, method=m)[1] ** 2)
                    g = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
                    res[(method, "gcompile")] = _compile_ms(g, args)
                    res[(method, "grad")] = _ms_spread(g, args, runs)
            rows.append((tname, J, depth, bname, res))
    return rows


def format_comparison(rows: list[tuple], grad: bool) -> str:
    from posebert_jax.maths.kinematics import FK_METHODS
    kinds = ["fwd", "grad"] if grad else ["fwd"]
    header = f"{'tree':8s} {'J':>3s} {'lvls':>4s} {'batch':>6s} {'pass':5s}" + "".join(
        f" {m + ' ms (p10-p90)':>26s}" for m in FK_METHODS) + "  faster"
    lines = [header, "-" * len(header)]
    for tname, J, depth, bname, res in rows:
        for k in kinds:
            cells = "".join(f" {res[(m, k)][0]:8.3f} ({res[(m, k)][1]:.3f}-{res[(m, k)][2]:.3f})"
                            .rjust(27) for m in FK_METHODS)
            best = min(FK_METHODS, key=lambda m: res[(m, k)][0])
            lines.append(f"{tname:8s} {J:3d} {depth:4d} {bname:>6s} {k:5s}{cells}  {best}")
    lines.append("\ncompile (trace + XLA compile, ms):")
    for tname, J, depth, bname, res in rows:
        lines.append(f"  {tname:8s} {bname:>6s} " + "  ".join(
            f"{m} fwd {res[(m, 'compile')]:.0f}"
            + (f" grad {res[(m, 'gcompile')]:.0f}" if grad else "") for m in FK_METHODS))
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--grad", action="store_true", help="also time value_and_grad")
    args = ap.parse_args(argv)

    import jax
    dev = jax.devices()[0]
    print(f"device: {dev.platform} ({dev.device_kind}), jax {jax.__version__}, runs={args.runs}")
    print(format_comparison(compare_methods(args.runs, args.grad), args.grad))
    return 0
