"""Throughput of the training data pipeline (windows/s), all augmentations and perturbations on.

    python benchmarks/bench_data.py [--store DIR] [--batch 32] [--window 16] [--batches 60]
                                    [--workers 0 2] [--representation rotations keypoints3d]

Without --store it uses ~/.cache/posebert-jax/data/lafan when prepared, else writes a synthetic
LAFAN-sized store (22 joints, LAFAN1-like names and a symmetric rest skeleton, ~10k frames in
2 sequences) to a temporary folder. A PoseBERT train step at B=32 takes ~0.1-0.3 s, so the
pipeline must deliver well over ~300 windows/s not to be what training waits on.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LAFAN_NAMES = ("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToe", "RightUpLeg", "RightLeg",
               "RightFoot", "RightToe", "Spine", "Spine1", "Spine2", "Neck", "Head",
               "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "RightShoulder", "RightArm",
               "RightForeArm", "RightHand")
LAFAN_PARENTS = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 12, 11, 14, 15, 16, 11, 18, 19, 20)


def synthetic_lafan_store(path: Path, frames: int = 10_000, seed: int = 0) -> Path:
    """Write a LAFAN-sized synthetic store (smooth random rotations) with the store writer."""
    from posebert_jax.maths.np_rotations import rotvec_to_rotmat
    from posebert_jax.maths.skeleton import Skeleton
    from posebert_jax.data.store import write_store

    # LAFAN1-like rest offsets (metres): bones along local x, left/right differ in the sign of z
    off = np.zeros((22, 3))
    leg = [[0.001, 0.019, 0.105], [0.435, 0, 0], [0.424, 0, 0], [0.173, 0, 0]]
    arm = [[0.197, -0.015, 0.06], [0.113, 0, 0], [0.33, 0, 0], [0.252, 0, 0]]
    off[0] = [0.0, 0.9, 0.0]
    off[1:5] = leg
    off[5:9] = np.array(leg) * [1, 1, -1]
    off[9:14] = [[0.069, -0.026, 0], [0.126, 0, 0], [0.123, 0, 0], [0.258, 0, 0], [0.118, 0, 0]]
    off[14:18] = arm
    off[18:22] = np.array(arm) * [1, 1, -1]
    sk = Skeleton(LAFAN_NAMES, LAFAN_PARENTS, off, "m")
    rng = np.random.default_rng(seed)

    def seq(n, k):
        t = np.arange(n)[:, None, None]
        rv = 0.5 * np.sin(rng.uniform(0.02, 0.2, (1, 22, 3)) * t + rng.normal(size=(1, 22, 3)))
        tr = np.cumsum(rng.normal(0, 0.01, (n, 3)), 0)
        return dict(name=f"synthetic{k}", split="train", clip=f"synthetic{k}.bvh",
                    rotmats=rotvec_to_rotmat(rv), root_translation=tr)

    n0 = int(frames * 0.65)
    return write_store(path, name="synthetic_lafan", skeleton=sk, fps=30,
                       sequences=[seq(n0, 0), seq(frames - n0, 1)], source="synthetic")


def bench(store, *, batch: int, window: int, batches: int, workers: int,
          representation: str) -> tuple[float, float]:
    """(windows/s in steady state, seconds to the first batch)."""
    from posebert_jax.config.sections import AugmentConfig
    from posebert_jax.data.pipeline import make_train_dataset
    from posebert_jax.config.sections import DataConfig
    from posebert_jax.config.sections import MaskConfig

    mask_cfg = MaskConfig(joint_perturb=True, keypoint_noise=representation != "rotations")
    aug_cfg = AugmentConfig(time_warp_prob=1.0)  # every augmentation on, time-warp every window
    data_cfg = DataConfig(representation=representation)
    t0 = time.perf_counter()
    ds = make_train_dataset(store, "train", window=window, batch_size=batch, seed=0,
                            data_cfg=data_cfg, mask_cfg=mask_cfg, aug_cfg=aug_cfg,
                            num_workers=workers)
    it = iter(ds)
    next(it)
    first = time.perf_counter() - t0
    warm = 5
    for _ in range(warm):
        next(it)
    t1 = time.perf_counter()
    for _ in range(batches):
        next(it)
    dt = time.perf_counter() - t1
    if hasattr(it, "close"):
        it.close()
    return batches * batch / dt, first


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--store", default=None)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--window", type=int, default=16)
    ap.add_argument("--batches", type=int, default=60)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--representation", nargs="+", default=["rotations", "keypoints3d+2d"])
    args = ap.parse_args()

    from posebert_jax.data.store import MotionStore

    tmp = None
    path = args.store
    if path is None:
        default = Path(os.environ.get("POSEBERT_JAX_CACHE", "~/.cache/posebert-jax")).expanduser()
        default = default / "data" / "lafan"
        if (default / "manifest.json").is_file():
            path = default
        else:
            tmp = tempfile.TemporaryDirectory()
            path = synthetic_lafan_store(Path(tmp.name) / "store")
    store = MotionStore.open(path)
    print(f"store: {store}")
    print(f"B={args.batch} T={args.window}, all augmentations (time-warp on every window) and "
          f"perturbations on, {args.batches} batches after 5 warm-up batches, {os.cpu_count()} CPUs")
    print(f"| representation | workers | windows/s | batches/s | first batch (s) |")
    print(f"|---|---|---|---|---|")
    for r in args.representation:
        for w in args.workers:
            wps, first = bench(store, batch=args.batch, window=args.window, batches=args.batches,
                               workers=w, representation=r)
            print(f"| {r} | {w} | {wps:,.0f} | {wps / args.batch:.1f} | {first:.2f} |", flush=True)
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":  # grain workers are spawned: this guard is required
    main()
