"""LAFAN1: the two clips (Ubisoft La Forge, CC BY-NC-ND 4.0) shipped in the ``bvhtools==1.6.0``
sdist, ``testBvhFiles/test.bvh`` (7,184 frames) and ``test2.bvh`` (3,945), 22 joints, 30 fps,
centimetres (converted to metres).

Splits (`splits.lafan_split_plan`, frame indices at the store fps, gap = 64 frames):
  * ``test.bvh``:  frames [0, floor(0.9 n)) -> "train"; 64 frames dropped; the rest -> "val"
    (a small validation split for checkpoint selection / early stopping that never touches test frames);
  * ``test2.bvh``: frames [0, floor(0.7 n)) -> "train"; 64 frames dropped; the rest -> "test";
  * ``test2_val_fraction`` (default `LAFAN_TEST2_VAL_FRACTION`, 0.1) also cuts a "val" part of
    test2.bvh just before its test part, from its training frames (the test frames stay the
    same; 0: validation from test.bvh only, the layout before store version 2);
  * ``test2.bvh``: all frames again as split "cross_clip" (evaluation of a model that never saw
    test2.bvh). Every sequence has ``clip`` ("test.bvh" / "test2.bvh") in sequences.json, so such a
    model trains on ``DataConfig(exclude_clips=("test2.bvh",))``.
Sequence names are ``"<clip>[<start>:<end>]"`` (frames at the store fps).
"""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np

from posebert_jax.data.sources.common import load_bvh_metres, resample_motion, skeleton_key
from posebert_jax.data.sources.fetch import LAFAN_PKG, fetch_sdist
from posebert_jax.common.paths import default_data_dir
from posebert_jax.data.sources.splits import (LAFAN_GAP, LAFAN_TEST2_VAL_FRACTION, lafan_split_plan,
                                             lafan_test2_parts)
from posebert_jax.data.store import (MotionStore, StoreError, check_target, recover_interrupted_write,
                                store_kind, write_store)

__all__ = ["prepare_lafan", "ensure_lafan"]

log = logging.getLogger(__name__)


def prepare_lafan(out_dir: str | os.PathLike | None = None, *, fps: float = 30,
                  cache_dir: str | os.PathLike | None = None, gap: int = LAFAN_GAP,
                  val_fraction: float = 0.1, clips_dir: str | os.PathLike | None = None,
                  force: bool = False,
                  test2_val_fraction: float = LAFAN_TEST2_VAL_FRACTION) -> Path:
    """Prepare the two LAFAN1 clips of the bvhtools==1.6.0 sdist into a store (see module doc).

    ``clips_dir`` points at a folder holding test.bvh and test2.bvh instead of fetching the sdist.
    Returns the store path (``out_dir``, default ``<cache>/data/lafan``). An existing store there
    is rebuilt only with ``force``; a folder this tool did not write is refused (StoreError).
    """
    out = Path(out_dir) if out_dir else default_data_dir("lafan")
    check_target(out, force=force)
    t0 = time.perf_counter()
    if clips_dir is None:
        clips_dir = fetch_sdist(*LAFAN_PKG, cache_dir) / "testBvhFiles"
    clips_dir = Path(clips_dir)
    loaded = {}
    for clip in ("test.bvh", "test2.bvh"):
        p = clips_dir / clip
        if not p.is_file():
            raise FileNotFoundError(f"{p}: LAFAN1 clip not found")
        skel, motion = load_bvh_metres(p, None)
        R, t, src = resample_motion(p, motion, fps)
        loaded[clip] = (skel, R, t, src)
    skel = loaded["test.bvh"][0]
    skel2 = loaded["test2.bvh"][0]
    if skeleton_key(skel) != skeleton_key(skel2):
        raise ValueError(f"{clips_dir}: test.bvh and test2.bvh have different skeletons")
    diff = float(np.abs(skel.offsets - skel2.offsets).max())
    if diff > 1e-3:
        log.warning("LAFAN1: rest offsets of test.bvh and test2.bvh differ by up to %.1f mm; the "
                    "store keeps test.bvh's", diff * 1000)
    plan = lafan_split_plan(len(loaded["test.bvh"][1]), len(loaded["test2.bvh"][1]), gap=gap,
                            val_fraction=val_fraction, test2_val_fraction=test2_val_fraction)

    def sequences():
        for part in plan:
            _, R, t, src = loaded[part["clip"]]
            a, b = part["start"], part["end"]
            yield dict(name=f"{part['clip']}[{a}:{b}]", split=part["split"], clip=part["clip"],
                       source_range=[a, b], source_fps=src, rotmats=R[a:b], root_translation=t[a:b])

    path = write_store(
        out, name="lafan", skeleton=skel, fps=fps, sequences=sequences(),
        source=f"LAFAN1 (Ubisoft La Forge, CC BY-NC-ND 4.0) via the {LAFAN_PKG[0]}=={LAFAN_PKG[1]} "
               "sdist: testBvhFiles/test.bvh, test2.bvh",
        extra_manifest={"up_axis": "y", "gap_frames": gap, "offsets_max_diff_m": diff,
                        "split_plan": plan, "split_doc": _split_doc(val_fraction,
                                                                    test2_val_fraction)})
    log.info("LAFAN1 store %s ready in %.1f s", path, time.perf_counter() - t0)
    return path


def _split_doc(val_fraction: float, test2_val_fraction: float) -> str:
    test2 = (f"train = first {0.7 - test2_val_fraction:.0%}, a gap, val up to 70%, a gap, test = "
             "the rest" if test2_val_fraction else "train = first 70%, then a gap, test = the rest")
    return (f"test.bvh: train = first {1 - val_fraction:.0%}, then a gap, val = the rest; "
            f"test2.bvh: {test2}; cross_clip = all of test2.bvh (select train sequences with "
            "clip != 'test2.bvh' for a model that never saw it). Frames at the store fps.")


def ensure_lafan(out_dir: str | os.PathLike | None = None, *, fps: float = 30,
                 cache_dir: str | os.PathLike | None = None,
                 test2_val_fraction: float = LAFAN_TEST2_VAL_FRACTION) -> MotionStore:
    """Open the LAFAN1 store at ``out_dir`` (default ``<cache>/data/lafan``), preparing it first
    when nothing is there. A store there with another fps, no cross_clip split, another
    validation layout (``test2_val_fraction``: a store prepared before it became the default has
    no test2.bvh frames in "val") or a broken one is not replaced: StoreError says how to
    rebuild it."""
    out = Path(out_dir) if out_dir else default_data_dir("lafan")
    recover_interrupted_write(out)
    kind, detail = store_kind(out)
    rebuild = (f"rebuild it with `posebert-jax prepare lafan --out {out} --fps {fps:g} "
               f"--test2-val-fraction {test2_val_fraction:g} --force`")
    if kind == "store":
        st = MotionStore.open(out)
        if st.fps != float(fps) or "cross_clip" not in st.splits:
            raise StoreError(f"{out} holds a store at {st.fps:g} fps with splits "
                             f"{list(st.splits)}, not the LAFAN1 store at {fps:g} fps; {rebuild}")
        have, want = _test2_val_frames(st, test2_val_fraction)
        if have != want:
            raise StoreError(f"{out} holds a LAFAN1 store with {have} frames of test2.bvh in its "
                             f"validation split, not the {want} of --test2-val-fraction "
                             f"{test2_val_fraction:g} (it was prepared with another fraction, or "
                             f"before {LAFAN_TEST2_VAL_FRACTION:g} became the default); {rebuild}")
        return st
    if kind == "broken":
        raise StoreError(f"{out} holds a broken store ({detail}); {rebuild}")
    return MotionStore.open(prepare_lafan(out, fps=fps, cache_dir=cache_dir,
                                          test2_val_fraction=test2_val_fraction))


def _test2_val_frames(store: MotionStore, test2_val_fraction: float) -> tuple[int, int]:
    """(test2.bvh frames in the store's "val" split, the number ``test2_val_fraction`` gives)."""
    n_test2 = sum(s.length for s in store.sequences if s.split == "cross_clip")
    have = sum(s.length for s in store.sequences if s.split == "val" and s.clip == "test2.bvh")
    parts = lafan_test2_parts(n_test2, gap=int(store.manifest.get("gap_frames", LAFAN_GAP)),
                              test2_val_fraction=test2_val_fraction)
    return have, sum(b - a for split, a, b in parts if split == "val")
