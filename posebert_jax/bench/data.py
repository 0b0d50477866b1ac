"""Throughput of the training data pipeline (windows/s): is the step ever waiting on its data?

    python benchmarks/bench_data.py [--store DIR] [--batch 32] [--window 16] [--batches 60]
                                    [--workers 0 2] [--representation rotations keypoints3d]

`main` (the script above): every augmentation and perturbation on, time-warp on every window,
per representation and number of grain workers. Without --store it uses the prepared lafan
store when there is one, else writes a synthetic LAFAN-sized store (22 joints, LAFAN1-like names
and a symmetric rest skeleton, ~10k frames in 2 sequences) to a temporary folder. A PoseBERT
train step at B=32 takes ~0.1-0.3 s, so the pipeline must deliver well over ~300 windows/s not
to be what training waits on. `posebert-jax bench` reports `preset_windows_per_s` beside the
windows/s its train step consumes.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def pipeline_throughput(cfg, store, split=None, *, batch_size: int, batches: int, warmup: int,
                        num_workers: int = 0, seed: int = 0) -> tuple[float, float]:
    """(windows/s in steady state, seconds to the first batch) of `make_train_dataset(cfg,
    store, split)`: the first batch, `warmup` more untimed (worker start-up, first-call caches),
    then `batches` timed."""
    from posebert_jax.data.pipeline import make_train_dataset
    t0 = time.perf_counter()
    ds = make_train_dataset(cfg, store, split, batch_size=batch_size, seed=seed,
                            num_workers=num_workers)
    it = iter(ds)
    next(it)
    first = time.perf_counter() - t0
    for _ in range(warmup):
        next(it)
    t1 = time.perf_counter()
    for _ in range(batches):
        next(it)
    dt = time.perf_counter() - t1
    if hasattr(it, "close"):
        it.close()
    return batches * batch_size / dt, first


def feed_host_throughput(cfg, store, split=None, *, batch_size: int, batches: int,
                         warmup: int = 2, seed: int = 0) -> tuple[float, float]:
    """The device feed's host side (`training.device_batches`): (windows/s, CPU ms per batch)
    of its window-index stream and the transfer of each index batch to the device: all the host
    does per step when the batch is built in the jitted program. CPU time of this thread's
    process: the work one core does."""
    import jax

    from posebert_jax.training.device_batches import DeviceFeed
    feed = DeviceFeed(cfg, store, split)
    it = iter(feed.stream(batch_size=batch_size, seed=seed))
    for _ in range(warmup + 1):
        jax.block_until_ready(jax.device_put(next(it)))
    t, c = time.perf_counter(), time.process_time()
    for _ in range(batches):
        jax.block_until_ready(jax.device_put(next(it)))
    dt, dc = time.perf_counter() - t, time.process_time() - c
    return batches * batch_size / dt, 1000 * dc / batches


def preset_windows_per_s(preset: str, B: int, T: int, batches: int = 20,
                         feed: str = "host") -> float:
    """Windows/s of the training pipeline (the preset's data/mask/augment config) on a synthetic
    store of the preset's skeleton size (written to a temporary folder); feed="device": of the
    device feed's host side (`feed_host_throughput`)."""
    from posebert_jax.bench.inputs import synthetic_store, with_window
    from posebert_jax.config.loading import load_config
    from posebert_jax.data.store import MotionStore
    cfg = with_window(load_config(preset), T)
    with tempfile.TemporaryDirectory() as d:
        path = synthetic_store(Path(d) / "store", cfg.model.num_joints, cfg.data.train_split,
                               name="bench")
        if feed == "device":
            wps, _ = feed_host_throughput(cfg, MotionStore.open(path), batch_size=B,
                                          batches=batches)
        else:
            wps, _ = pipeline_throughput(cfg, MotionStore.open(path), batch_size=B,
                                         batches=batches, warmup=2)
    return wps


def augmented_config(representation: str, window: int):
    """Every augmentation on (time-warp on every window) and the perturbations that apply to
    `representation` (joint perturbation always, keypoint noise for keypoint inputs)."""
    from posebert_jax.bench.inputs import with_window
    from posebert_jax.config.sections import AugmentConfig, Config, DataConfig, MaskConfig
    return with_window(Config(data=DataConfig(representation=representation),
                              mask=MaskConfig(joint_perturb=True,
                                              keypoint_noise=representation != "rotations"),
                              augment=AugmentConfig(time_warp_prob=1.0)), window)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--store", default=None)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--window", type=int, default=16)
    ap.add_argument("--batches", type=int, default=60)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    ap.add_argument("--representation", nargs="+", default=["rotations", "keypoints3d+2d"])
    args = ap.parse_args(argv)

    from posebert_jax.bench.inputs import synthetic_lafan_store
    from posebert_jax.common.paths import default_data_dir
    from posebert_jax.data.store import MotionStore

    with tempfile.TemporaryDirectory() as tmp:
        path = args.store
        if path is None:
            lafan = default_data_dir("lafan")
            path = (lafan if (lafan / "manifest.json").is_file()
                    else synthetic_lafan_store(Path(tmp) / "store"))
        store = MotionStore.open(path)
        print(f"store: {store}")
        print(f"B={args.batch} T={args.window}, all augmentations (time-warp on every window) "
              f"and perturbations on, {args.batches} batches after 5 warm-up batches, "
              f"{os.cpu_count()} CPUs")
        print("| representation | workers | windows/s | batches/s | first batch (s) |")
        print("|---|---|---|---|---|")
        for r in args.representation:
            for w in args.workers:
                wps, first = pipeline_throughput(
                    augmented_config(r, args.window), store, "train", batch_size=args.batch,
                    batches=args.batches, warmup=5, num_workers=w)
                print(f"| {r} | {w} | {wps:,.0f} | {wps / args.batch:.1f} | {first:.2f} |",
                      flush=True)
        wps, ms = feed_host_throughput(augmented_config("rotations", args.window), store, "train",
                                       batch_size=args.batch, batches=max(args.batches, 200))
        print(f"| rotations, device feed: host side (index stream + transfer; the batch is "
              f"built in the jitted step) | 0 | {wps:,.0f} | {wps / args.batch:.1f} | "
              f"{ms:.2f} ms CPU/batch |")
    return 0
