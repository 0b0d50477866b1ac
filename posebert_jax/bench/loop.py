"""Timing the whole training loop: our data pipeline feeding our jitted step, against the PyTorch
twin fed by a `torch.utils.data.DataLoader` with worker processes doing the same perturbations on
the same store, as a torch user runs it (`posebert-jax bench --loop`).

The torch side reuses our NumPy batch function (`data.pipeline.TrainBatch`: window draws, then the
batch transform) inside a map-style Dataset, so both loops draw from one distribution of masks,
noise and augmentations; only the machinery around it differs (grain and the jitted step, or
DataLoader workers and eager torch). It is timed fed per window (`__getitem__(i)`, collated: what
most torch code does) and fed whole batches (a BatchSampler: the vectorised, stronger baseline,
also the one torch.compile runs on). Each side also runs its step alone on one ready batch, so
the record shows what the loop costs beyond the step. The sides run one after the other, each with its own loader alive only
while it runs: worker processes prefetching in the background would otherwise steal the cores of
the side being timed.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from posebert_jax.bench.step import bench_config, ratio
from posebert_jax.data.pipeline import train_batch_fn

__all__ = ["TwinWindows", "TwinCollate", "loop_case", "format_loop_table"]


class TwinWindows:
    """Map-style dataset (what DataLoader indexes) over our NumPy batch function: an index gives
    one window (a batch of one, the way torch users write `__getitem__`, collated by
    `TwinCollate`); a list of indices (DataLoader with a BatchSampler) gives a whole batch at
    once. The generator is seeded by (seed, first index, the worker's torch seed), so the draws
    differ per worker and per epoch."""

    def __init__(self, batch_fn, n: int, seed: int = 0):
        self.batch_fn, self.n, self.seed = batch_fn, int(n), int(seed)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i) -> dict:
        import torch
        idx = np.atleast_1d(np.asarray(i, np.int64))
        rng = np.random.default_rng([self.seed, int(idx[0]), torch.initial_seed() % 2 ** 32])
        return self.batch_fn(idx, rng)


class TwinCollate:
    """DataLoader collate: the windows (or one whole batch) -> torch tensors of the step's keys."""

    KEYS = ("inputs", "mask", "valid", "target_rotmats")

    def __call__(self, elements) -> dict:
        import torch
        parts = elements if isinstance(elements, list) else [elements]
        return {k: torch.from_numpy(np.ascontiguousarray(
            np.concatenate([e[k] for e in parts]), np.float32)) for k in self.KEYS}


def _forever(loader):
    while True:
        yield from loader


def _time_rounds(step, n_steps: int, round_steps: int, sync) -> list[float]:
    """ms/step of each round of `round_steps` calls of `step` (synced at each round's end)."""
    out = []
    for _ in range(max(1, n_steps // round_steps)):
        t0 = time.perf_counter()
        for _ in range(round_steps):
            last = step()
        sync(last)
        out.append(1000 * (time.perf_counter() - t0) / round_steps)
    return out


def _summary(ms: list[float]) -> dict:
    q1, med, q3 = np.percentile(ms, [25, 50, 75])
    return {"ms_median": round(float(med), 2), "ms_iqr": [round(float(q1), 2), round(float(q3), 2)],
            "steps_per_s": round(1000 / float(med), 2)}


def _store_for(preset: str, J: int, folder):
    from pathlib import Path

    from posebert_jax.bench.inputs import synthetic_lafan_store, synthetic_store
    from posebert_jax.config.loading import load_config
    if preset == "lafan":  # the LAFAN1 tree and names: mirroring and the tree-shaped FK loss
        return synthetic_lafan_store(Path(folder) / "store", frames=6000)
    return synthetic_store(Path(folder) / "store", J, load_config(preset).data.train_split,
                           name="bench_loop")


def loop_case(preset: str, B: int, T: int, *, steps: int = 20, warmup: int = 3,
              round_steps: int = 2, torch_workers: int = 2, jax_workers: int | None = None,
              with_torch: bool = True, torch_compile: bool = True, threads: int | None = None,
              seed: int = 0, store=None) -> dict:
    """One record of the loop table: steps/s (median, IQR over rounds) of our step alone, our
    loop as `train` runs it (the device feed where the config takes it, `jax_feed`), our loop on
    the host pipeline (`jax_host_loop`), the twin's step alone, the twin's loop (DataLoader, `torch_workers` workers) and, with
    `torch_compile`, the twin's loop under torch.compile (or why it could not run); the ratios."""
    import tempfile

    import jax
    import jax.numpy as jnp

    from posebert_jax.data.derived import resolve_model_config
    from posebert_jax.data.pipeline import make_train_dataset
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.device_batches import DeviceFeed, PrefetchedBatches, batch_fn
    from posebert_jax.training.train import Trainer, to_device
    with tempfile.TemporaryDirectory() as tmp:
        cfg = bench_config(preset, T, "fp32")
        if store is None:
            store = MotionStore.open(_store_for(preset, cfg.model.num_joints, tmp))
        mc = resolve_model_config(cfg, store)
        cfg = dataclasses.replace(cfg, model=mc, train=dataclasses.replace(
            cfg.train, batch_size=B, seed=seed,
            num_workers=cfg.train.num_workers if jax_workers is None else jax_workers))
        rec = {"preset": preset, "size": f"B{B}xT{T}", "steps": steps, "round_steps": round_steps,
               "jax_workers": cfg.train.num_workers, "torch_workers": torch_workers}
        trainer = Trainer(cfg, mc, store.skeleton)
        st = trainer.init_state()
        carry = {"p": st.params, "o": st.opt_state, "i": 0}
        it = iter(make_train_dataset(cfg, store))

        def jax_step(batch):
            carry["p"], carry["o"], m = trainer.train_step(carry["p"], carry["o"], batch,
                                                           jnp.asarray(carry["i"]))
            carry["i"] += 1
            return m

        ready = to_device(next(it))
        for _ in range(warmup):  # compile, first-call caches
            jax_step(to_device(next(it)))
        sync = jax.block_until_ready
        rec["jax_step"] = _summary(_time_rounds(lambda: jax_step(ready), steps, round_steps, sync))
        rec["jax_host_loop"] = _summary(_time_rounds(lambda: jax_step(to_device(next(it))),
                                                     steps, round_steps, sync))
        if hasattr(it, "close"):
            it.close()
        feed = DeviceFeed.for_config(cfg, store)
        rec["jax_feed"] = "device" if feed is not None else "host"
        if feed is None:  # the loop `train` runs: the host pipeline
            rec["jax_loop"] = rec["jax_host_loop"]
        else:  # the loop `train` runs: window indices in, each batch built one step ahead
            batches = PrefetchedBatches(iter(feed.stream(batch_size=B, seed=seed)),
                                        batch_fn(feed, feed.device_arrays(), feed.data_key(seed)),
                                        to_device)

            def fed_step():
                return jax_step(next(batches))
            for _ in range(warmup):
                fed_step()
            rec["jax_loop"] = _summary(_time_rounds(fed_step, steps, round_steps, sync))
        if with_torch:
            rec.update(_torch_side(cfg, mc, store, trainer.init_params, steps=steps, warmup=warmup,
                                   round_steps=round_steps, workers=torch_workers,
                                   torch_compile=torch_compile, threads=threads, seed=seed))
    j = rec["jax_loop"]["steps_per_s"]
    rec["jax_loop_over_step"] = ratio(j, rec["jax_step"]["steps_per_s"])
    for name in ("torch_loop", "torch_batched_loop", "torch_compiled_loop"):
        if name in rec:
            rec[f"speedup_vs_{name}"] = ratio(j, rec[name]["steps_per_s"])
    if "torch_loop" in rec:
        rec["torch_loop_over_step"] = ratio(rec["torch_loop"]["steps_per_s"],
                                            rec["torch_step"]["steps_per_s"])
    return rec


def _torch_side(cfg, mc, store, params, *, steps, warmup, round_steps, workers, torch_compile,
                threads, seed) -> dict:
    import torch

    from posebert_jax.bench.torch_twin import TorchTrainStep
    batch_fn, n = train_batch_fn(cfg, store)
    B = cfg.train.batch_size

    def loader(per_window: bool):
        # spawn, not fork: the parent runs XLA's threads, which a forked child would inherit
        # locked; persistent workers pay their start once, in the warm-up
        kw = dict(collate_fn=TwinCollate(), num_workers=workers, persistent_workers=workers > 0,
                  prefetch_factor=2 if workers else None,
                  multiprocessing_context="spawn" if workers else None)
        ds = TwinWindows(batch_fn, n, seed)
        gen = torch.Generator().manual_seed(seed)
        if per_window:
            return torch.utils.data.DataLoader(ds, batch_size=B, shuffle=True, drop_last=True,
                                               generator=gen, **kw)
        sampler = torch.utils.data.BatchSampler(
            torch.utils.data.RandomSampler(ds, generator=gen), B, drop_last=True)
        return torch.utils.data.DataLoader(ds, sampler=sampler, batch_size=None, **kw)

    out = {"torch_threads": torch.get_num_threads()}
    # the twin's step alone and fed per window (the usual map-style Dataset), then fed whole
    # batches (a BatchSampler: our vectorised batch function, the stronger baseline), then that
    # under torch.compile
    sides = [("torch", False, True), ("torch_batched", False, False)]
    sides += [("torch_compiled", True, False)] if torch_compile else []
    for name, comp, per_window in sides:
        try:
            ts = TorchTrainStep(cfg, mc, store.skeleton, params=params, threads=threads,
                                compile=comp)
            batches = _forever(loader(per_window))
            ready = next(batches)
            for _ in range(warmup):
                ts.step(next(batches))
        except Exception as e:  # noqa: BLE001 - torch.compile fails in many ways
            if not comp:
                raise
            msg = (str(e).strip().splitlines() or [""])[0][:200]
            out[f"{name}_skipped"] = f"torch.compile failed: {type(e).__name__}: {msg}"
            continue
        sync = lambda loss: float(loss)  # noqa: E731 - eager CPU torch is synchronous anyway
        if name == "torch":
            out["torch_step"] = _summary(_time_rounds(lambda: ts.step(ready), steps, round_steps,
                                                      sync))
        out[f"{name}_loop"] = _summary(_time_rounds(lambda: ts.step(next(batches)), steps,
                                                    round_steps, sync))
        batches.close()
        out["torch_threads"] = torch.get_num_threads()
    return out


def format_loop_table(records: list[dict]) -> str:
    """The Markdown loop table: steps/s of each side (IQR of ms/step), the ratios."""
    def sps(r, k):
        if k not in r:
            return r.get(k.replace("_loop", "_skipped"), "-") if k == "torch_compiled_loop" else "-"
        v = r[k]
        return f"{v['steps_per_s']:.1f} ({v['ms_iqr'][0]:.0f}-{v['ms_iqr'][1]:.0f} ms)"
    lines = ["| preset | size | jax step/s | jax loop/s (feed) | jax loop/s (host pipeline) | loop/step |"
             " torch step/s | torch loop/s"
             " (per window) | torch loop/s (batched) | torch.compile loop/s (batched) | ours vs"
             " torch loops (window / batched / compiled) | torch threads / workers | jax workers |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        lines.append(
            f"| {r['preset']} | {r['size']} | {sps(r, 'jax_step')} | {sps(r, 'jax_loop')} "
            f"({r.get('jax_feed', 'host')}) | {sps(r, 'jax_host_loop')} | "
            f"{r['jax_loop_over_step']} | {sps(r, 'torch_step')} | {sps(r, 'torch_loop')} | "
            f"{sps(r, 'torch_batched_loop')} | {sps(r, 'torch_compiled_loop')} | "
            f"{r.get('speedup_vs_torch_loop', '-')} / {r.get('speedup_vs_torch_batched_loop', '-')}"
            f" / {r.get('speedup_vs_torch_compiled_loop', '-')} | {r.get('torch_threads', '-')} / "
            f"{r['torch_workers']} | {r['jax_workers']} |")
    return "\n".join(lines)
