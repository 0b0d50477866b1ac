"""A store's fingerprint: content hashes of each split's frames, the sequence table and the
skeleton, so a run can tell whether the store it resumes on is the one it started on.

    fp = store_fingerprint(store)        # {"splits": {"train": sha256, ...}, "sequences": ...}
    changes = fingerprint_changes(saved, fp)   # ["split 'train' (its frames)", ...] or []

A split's hash covers the rotations, root translations and positions of its sequences, in the
sequence table's order. The arrays are hashed from the memory maps once per call, one thread per
(split, array) (hashlib releases the GIL): about the store's bytes at sha256's speed per core.
"""
from __future__ import annotations

import hashlib
import json
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = ["FORMAT", "store_fingerprint", "fingerprint_changes"]

FORMAT = "posebert-jax store fingerprint"
_ARRAYS = ("rotations", "root_translation", "positions")


def _update(h, a: np.ndarray) -> None:
    a = np.ascontiguousarray(a)
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(memoryview(a).cast("B"))


def store_fingerprint(store) -> dict:
    """{"format", "splits": {split: sha256 of its frames}, "sequences": sha256 of the table,
    "skeleton": sha256 of the skeleton} of an open MotionStore."""
    by_split: dict[str, list] = {}
    for s in store.sequences:
        by_split.setdefault(s.split, []).append(s)

    def digest(job):
        split, key = job
        h = hashlib.sha256()
        for s in by_split[split]:
            _update(h, getattr(store, key)[s.start:s.start + s.length])
        return h.digest()
    jobs = [(split, key) for split in sorted(by_split) for key in _ARRAYS]
    with ThreadPoolExecutor(max_workers=max(1, min(len(jobs), os.cpu_count() or 1))) as pool:
        digests = dict(zip(jobs, pool.map(digest, jobs)))
    splits = {split: hashlib.sha256(b"".join(digests[split, key] for key in _ARRAYS)).hexdigest()
              for split in sorted(by_split)}
    table = [{"name": s.name, "start": s.start, "length": s.length, "split": s.split,
              "meta": s.meta} for s in store.sequences]
    sk = store.skeleton
    skeleton = hashlib.sha256(json.dumps(
        {"names": list(sk.names), "parents": np.asarray(sk.parents).tolist(),
         "offsets": np.asarray(sk.offsets, np.float64).tolist(), "units": sk.units}, sort_keys=True).encode())
    return {"format": FORMAT,
            "splits": splits,
            "sequences": hashlib.sha256(json.dumps(table, sort_keys=True, default=str)
                                        .encode()).hexdigest(),
            "skeleton": skeleton.hexdigest()}


def fingerprint_changes(saved: dict, now: dict) -> list[str]:
    """What differs between two fingerprints, one short phrase each ([] when they agree)."""
    out = []
    a, b = saved.get("splits", {}), now.get("splits", {})
    for split in sorted(set(a) | set(b)):
        if split not in a:
            out.append(f"split {split!r} is new")
        elif split not in b:
            out.append(f"split {split!r} is gone")
        elif a[split] != b[split]:
            out.append(f"split {split!r} (its frames)")
    if saved.get("sequences") != now.get("sequences"):
        out.append("the sequence table (sequences.json)")
    if saved.get("skeleton") != now.get("skeleton"):
        out.append("the skeleton")
    return out
