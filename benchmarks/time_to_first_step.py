"""Seconds from process start to the first completed training step, cold and warm cache.

    python benchmarks/time_to_first_step.py [--runs 2] [--config lafan] [--keep DIR]

Generates a small LAFAN-shaped store (the LAFAN1 tree, smooth random motion; train / val / test
splits), then runs `posebert-jax train --config lafan` `--runs` times, each in a fresh process
and a fresh work dir, all sharing one new compilation cache folder: the first run compiles
(cold), the later ones read the cache (warm). The first step is the first "train" row of the
run's metrics.jsonl (train.log_every=1), seen by polling the file; the time counts from just
before the process starts, so it includes the interpreter, the imports and the store open.
Then `posebert-jax evaluate --task denoise` on the last run, `--runs` times, timed to its exit.
Each line also gives the process's CPU seconds (user + system, from its rusage): on a machine
shared with other work the wall times swing with the load, the CPU seconds much less.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _store(path: Path) -> Path:
    import numpy as np

    from posebert_jax.bench.inputs import _smooth_sequence, lafan_skeleton
    from posebert_jax.data.store import write_store
    rng = np.random.default_rng(0)
    seqs = [_smooth_sequence(rng, 22, n, f"s{i}", split)
            for i, (n, split) in enumerate([(1500, "train"), (400, "val"), (400, "test")])]
    return write_store(path, name="ttfs_lafan", skeleton=lafan_skeleton(), fps=30,
                       sequences=seqs, source="synthetic")


def _first_train_row(metrics: Path) -> bool:
    try:
        lines = metrics.read_text().splitlines()
    except FileNotFoundError:
        return False
    for line in lines:
        try:
            if json.loads(line).get("kind") == "train":
                return True
        except json.JSONDecodeError:  # a row being written
            pass
    return False


def _wait(proc: subprocess.Popen, poll=None) -> tuple[int, float]:
    """Waits for `proc` (calling `poll()` every 10 ms meanwhile): (exit status, CPU seconds)."""
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            proc.returncode = os.waitstatus_to_exitcode(status)
            return proc.returncode, usage.ru_utime + usage.ru_stime
        if poll is not None:
            poll()
        time.sleep(0.01)


def _check(proc, cmd, err) -> None:
    if proc.returncode != 0:
        err.seek(0)
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{err.read()}")
    err.close()


def _cpu_now(pid: int) -> float:
    """CPU seconds (user + system, all threads) a running process has used (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


def time_train(config: str, store: Path, workdir: Path, env: dict) -> tuple[float, float, float]:
    """(seconds to the first step, seconds to exit, CPU seconds of the process to its first
    step)."""
    cmd = [sys.executable, "-m", "posebert_jax.cli", "train", "--config", config,
           "--workdir", str(workdir), "--set", f"data.store={str(store)!r}", "train.steps=3",
           "train.log_every=1", "train.eval_every=0"]
    t0 = time.perf_counter()
    err = tempfile.TemporaryFile("w+")  # a pipe nobody reads could fill and stall the run
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err, text=True)
    first = cpu = None

    def poll():
        nonlocal first, cpu
        if first is None and _first_train_row(workdir / "metrics.jsonl"):
            first, cpu = time.perf_counter() - t0, _cpu_now(proc.pid)
    _, cpu_all = _wait(proc, poll)
    total = time.perf_counter() - t0
    _check(proc, cmd, err)
    if first is None and _first_train_row(workdir / "metrics.jsonl"):
        first, cpu = total, cpu_all
    if first is None:
        return float("nan"), total, float("nan")
    return first, total, cpu


def time_evaluate(workdir: Path, out: Path, env: dict) -> tuple[float, float]:
    """(seconds to exit, CPU seconds of the process)."""
    cmd = [sys.executable, "-m", "posebert_jax.cli", "evaluate", "--workdir", str(workdir),
           "--task", "denoise", "--out", str(out)]
    t0 = time.perf_counter()
    err = tempfile.TemporaryFile("w+")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err, text=True)
    _, cpu = _wait(proc)
    total = time.perf_counter() - t0
    _check(proc, cmd, err)
    return total, cpu


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--config", default="lafan")
    ap.add_argument("--keep", default=None, help="work in this folder (default: a temporary one)")
    args = ap.parse_args(argv)
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="ttfs-"))
    root.mkdir(parents=True, exist_ok=True)
    store = _store(root / "store")
    env = {**os.environ, "POSEBERT_JAX_COMPILE_CACHE": str(root / f"xla-{time.time_ns()}")}
    env.setdefault("JAX_PLATFORMS", "cpu")
    print(f"store {store}; cache {env['POSEBERT_JAX_COMPILE_CACHE']}")
    for k in range(args.runs):
        first, total, cpu = time_train(args.config, store, root / f"run{k}", env)
        print(f"train    {'cold' if k == 0 else 'warm'}: first step {first:6.2f} s, "
              f"process {total:6.2f} s, CPU to the first step {cpu:6.2f} s", flush=True)
    last = root / f"run{args.runs - 1}"
    for k in range(args.runs):
        total, cpu = time_evaluate(last, root / f"eval{k}", env)
        print(f"evaluate {'cold' if k == 0 else 'warm'}: process {total:6.2f} s, "
              f"CPU {cpu:6.2f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
