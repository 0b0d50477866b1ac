"""What every source preparer shares: reading a clip in metres and resampling it, collecting
input files, grouping clips by skeleton into stores, and summarising skipped files."""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Mapping

import numpy as np

from posebert_jax.formats.bvh import load_bvh
from posebert_jax.formats.motion import units_to_metres
from posebert_jax.maths.skeleton import Skeleton
from posebert_jax.data.sources.resample import resample
from posebert_jax.data.sources.splits import carve
from posebert_jax.data.store import StoreError, check_target, store_kind, write_store

try:  # progress bars are optional niceties
    from tqdm.auto import tqdm
except ImportError:  # pragma: no cover
    def tqdm(it, **_):
        return it

__all__ = ["tqdm", "check_units", "load_bvh_metres", "skeleton_key", "resample_motion",
           "summarise_skips", "first_problems", "collect_files", "display_names", "write_groups",
           "check_output"]

log = logging.getLogger(__name__)


def check_units(units: str | None) -> None:
    """Validate a length-unit override early (ValueError for an unknown unit)."""
    if units is not None:
        units_to_metres(units)


def load_bvh_metres(path: Path, units: str | None):
    """load_bvh in metres; ``units`` overrides the loader's guess of the file's unit."""
    return load_bvh(path, to_metres=True, units=units)


def skeleton_key(skel: Skeleton) -> tuple:
    return (skel.names, skel.parents)


def _check_finite(path, rotmats, trans) -> None:
    if not (np.isfinite(rotmats).all() and np.isfinite(trans).all()):
        bad = int((~np.isfinite(np.asarray(rotmats)).reshape(len(rotmats), -1).all(1)).sum())
        raise ValueError(f"{path}: motion contains NaN/inf values ({bad} bad frames)")


def resample_motion(path, motion, fps, src_fps=None):
    """-> (rotmats, root_translation, source fps) at ``fps``; ValueError naming ``path`` when the
    frame rate is not positive, the motion holds NaN/inf, or resampling would leave one frame of
    a longer clip (an implausible frame rate, e.g. a BVH Frame Time of 1e-9 s)."""
    src = float(src_fps if src_fps is not None else motion.fps)
    if not (np.isfinite(src) and src > 0):
        raise ValueError(f"{path}: frame rate {src} is not a positive number")
    R = np.asarray(motion.rotmats, np.float32)
    t = np.asarray(motion.root_translation, np.float32)
    _check_finite(path, R, t)
    n = len(R)
    seconds = (n - 1) / src
    if n > 1 and seconds * float(fps) < 1.0:
        raise ValueError(f"{path}: {n} frames at {src:g} fps last {seconds:.3g} s, so resampling "
                         f"to {float(fps):g} fps would leave 1 frame; the file's frame rate "
                         "(BVH Frame Time) looks wrong")
    return resample(R, t, src, float(fps)) + (src,)


def summarise_skips(skipped: list[tuple[str, str]], what: str) -> None:
    if skipped:
        log.warning("%s: skipped %d file(s):\n%s", what, len(skipped),
                    "\n".join(f"  {why}" if why.startswith(p) else f"  {p}: {why}"
                              for p, why in skipped))


def first_problems(skipped: list[tuple[str, str]], k: int = 3) -> str:
    """The first ``k`` skip reasons, for an error that says why nothing could be used."""
    lines = [why if why.startswith(p) else f"{p}: {why}" for p, why in skipped[:k]]
    more = f"; and {len(skipped) - k} more" if len(skipped) > k else ""
    return "; ".join(lines) + more


def collect_files(paths, suffix: str) -> list[Path]:
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() == suffix)
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return list(dict.fromkeys(files))


def display_names(files: list[Path]) -> list[str]:
    """Short unique names: paths relative to the files' common folder."""
    if len(files) == 1:
        return [files[0].name]
    common = Path(os.path.commonpath([str(f.resolve().parent) for f in files]))
    return [str(f.resolve().relative_to(common)) for f in files]



def write_groups(groups: dict, out: Path, *, name: str, fps: float, source: str,
                  split: str, val_fraction: float, test_fraction: float, gap: int,
                  extra: Mapping | None = None, force: bool = False) -> list[Path]:
    """One store per skeleton group: ``out`` itself when there is one group, else
    out/<name>_<k>_<J>j (each checked with `check_target`: existing ones rebuilt only with
    ``force``)."""
    paths = []
    many = len(groups) > 1
    if many and store_kind(out)[0] in ("store", "broken"):
        raise ValueError(f"{out} is a (single-skeleton) store but the files have {len(groups)} "
                         "different skeletons; choose another output folder")
    for k, (key, items) in enumerate(groups.items()):
        skel = items[0]["skeleton"]
        target = out / f"{name}_{k}_{len(key[0])}j" if many else out
        check_target(target, force=force)
        seqs = []
        for it in items:
            for sp, a, b in carve(len(it["rotmats"]), split, val_fraction, test_fraction, gap):
                whole = (a, b) == (0, len(it["rotmats"]))
                seqs.append(dict(name=it["name"] if whole else f"{it['name']}[{a}:{b}]", split=sp,
                                 clip=it["name"], source_range=[a, b], source_fps=it["src_fps"],
                                 file=str(it["path"]), rotmats=it["rotmats"][a:b],
                                 root_translation=it["trans"][a:b]))
            diff = float(np.abs(it["skeleton"].offsets - skel.offsets).max())
            if diff > 1e-3:
                log.warning("%s: rest offsets differ from %s by up to %.1f mm; the store keeps "
                            "the first file's offsets", it["path"], items[0]["path"], diff * 1000)
        paths.append(write_store(target, name=f"{name}_{k}" if many else name, skeleton=skel,
                                 fps=fps, sequences=seqs, source=source,
                                 extra_manifest={"up_axis": "y", **(extra or {})}))
    if many:
        log.warning("%d different skeletons (joint names/parents): wrote one store each: %s",
                    len(groups), ", ".join(map(str, paths)))
    return paths


def check_output(out: Path, *, force: bool = False) -> None:
    """Before any input is read: ``out`` may receive the store(s) of a BVH/ASF preparation.

    Fine: nothing there, an empty folder, a store this tool wrote (rebuilt only with ``force``),
    or a folder holding only such stores (one per skeleton, from an earlier run with several
    skeletons; also only with ``force``). Anything else raises StoreError (nothing is changed).
    """
    out = Path(out)
    if out.is_dir() and store_kind(out)[0] == "foreign":
        subs = [p for p in out.iterdir()]
        if subs and all(p.is_dir() and not p.name.startswith(".")
                        and store_kind(p)[0] in ("store", "broken") for p in subs):
            if not force:
                raise StoreError(f"{out} already holds stores ({', '.join(p.name for p in subs)}); "
                                 "use --force to rebuild them")
            return
    check_target(out, force=force)
