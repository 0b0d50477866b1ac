"""Anyone's own MoCap files: BVH files or folders, one ASF skeleton with its AMC motions."""
from __future__ import annotations

import logging
import os
from pathlib import Path

from posebert_jax.formats.asf import load_asf_amc
from posebert_jax.data.sources.common import (check_output, check_units, collect_files,
                                         display_names, load_bvh_metres, resample_motion,
                                         skeleton_key, summarise_skips, tqdm, write_groups)
from posebert_jax.data.sources.splits import LAFAN_GAP
from posebert_jax.data.store import check_target

__all__ = ["prepare_bvh", "prepare_asf"]

log = logging.getLogger(__name__)


def prepare_bvh(paths, out_dir, *, name: str = "bvh", fps: float = 30, split: str = "train",
                units: str | None = None, val_fraction: float = 0.0, test_fraction: float = 0.0,
                gap: int = LAFAN_GAP, source: str | None = None,
                force: bool = False) -> list[Path]:
    """Prepare BVH files (or folders of them, searched recursively) into store(s).

    Any joint count and channel order, 3 or 6 channels per joint, any frame rate: each file is
    read by ``bvh.load_bvh`` and resampled to ``fps``. ``units`` (m, cm, mm, inches, ...)
    overrides the loader's guess of the file's length unit.

    Splits: every sequence goes to ``split``, unless ``val_fraction``/``test_fraction`` > 0, which
    cut each file in time with :func:`temporal_split` (train | gap | val | gap | test).

    A store holds one skeleton. Files are grouped by skeleton (joint names + parents); with one
    group the store is ``out_dir``, with several each group gets ``out_dir/<name>_<k>_<J>j``.
    Within a group the first file's rest offsets are kept (a warning when others differ > 1 mm).

    Unreadable files, files with NaNs or an implausible frame rate are skipped with a warning
    naming them (summary at the end); ValueError when no file is usable. Existing stores at the
    output are rebuilt only with ``force``, and a folder this tool did not write is refused
    before any file is read (`common.check_output`). Returns the list of store paths.
    """
    check_output(Path(out_dir), force=force)
    files = collect_files(paths, ".bvh")
    if not files:
        raise ValueError(f"prepare_bvh: no .bvh files in {paths}")
    check_units(units)
    groups: dict[tuple, list[dict]] = {}
    skipped: list[tuple[str, str]] = []
    for f, disp in zip(tqdm(files, desc="bvh", unit="file", disable=None), display_names(files)):
        try:
            skel, motion = load_bvh_metres(f, units)
            R, t, src = resample_motion(f, motion, fps)
        except (ValueError, OSError, UnicodeDecodeError) as e:
            log.warning("skipping %s: %s", f, e)
            skipped.append((str(f), str(e)))
            continue
        groups.setdefault(skeleton_key(skel), []).append(
            dict(name=disp, path=f, skeleton=skel, rotmats=R, trans=t, src_fps=src))
    summarise_skips(skipped, "prepare_bvh")
    if not groups:
        raise ValueError(f"prepare_bvh: none of the {len(files)} file(s) could be read "
                         f"(first problem: {skipped[0][0]}: {skipped[0][1]})")
    extra = {"skipped_files": [p for p, _ in skipped]} if skipped else {}
    listed = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    return write_groups(groups, Path(out_dir), name=name, fps=fps,
                        source=source or f"BVH files: {', '.join(map(str, listed))}",
                        split=split, val_fraction=val_fraction, test_fraction=test_fraction,
                        gap=gap, extra=extra, force=force)


def prepare_asf(asf, amc, out_dir, *, name: str = "asf", fps: float = 30, split: str = "train",
                src_fps: float | None = None, units: str | None = None,
                val_fraction: float = 0.0, test_fraction: float = 0.0, gap: int = LAFAN_GAP,
                source: str | None = None, force: bool = False) -> Path:
    """Prepare one ASF skeleton and its AMC motions (a file, a list, or folders) into a store.

    ``src_fps`` overrides the frame rate the loader reports (AMC files do not store one; CMU
    captures are 120 fps). ``units`` overrides the length unit (as in :func:`prepare_bvh`).
    Splits as in :func:`prepare_bvh`. Bad AMC files are skipped with a warning naming them. The
    output is checked as in :func:`prepare_bvh` (``force`` to rebuild a store).
    """
    check_target(Path(out_dir), force=force)
    asf = Path(asf)
    if not asf.is_file():
        raise FileNotFoundError(f"{asf}: ASF skeleton file not found")
    amcs = collect_files(amc, ".amc")
    if not amcs:
        raise ValueError(f"prepare_asf: no .amc files in {amc}")
    check_units(units)
    items, skipped = [], []
    for f, disp in zip(tqdm(amcs, desc="amc", unit="file", disable=None), display_names(amcs)):
        try:
            skel, motion = load_asf_amc(asf, f, to_metres=True, units=units,
                                        fps=120.0 if src_fps is None else float(src_fps))
            R, t, s = resample_motion(f, motion, fps)
        except (ValueError, OSError, UnicodeDecodeError) as e:
            log.warning("skipping %s: %s", f, e)
            skipped.append((str(f), str(e)))
            continue
        items.append(dict(name=disp, path=f, skeleton=skel, rotmats=R, trans=t, src_fps=s))
    summarise_skips(skipped, "prepare_asf")
    if not items:
        raise ValueError(f"prepare_asf: none of the {len(amcs)} AMC file(s) could be read with "
                         f"{asf} (first problem: {skipped[0][0]}: {skipped[0][1]})")
    extra = {"skipped_files": [p for p, _ in skipped]} if skipped else {}
    return write_groups({"asf": items}, Path(out_dir), name=name, fps=fps,
                        source=source or f"ASF/AMC: {asf} + {len(items)} AMC file(s)", split=split,
                        val_fraction=val_fraction, test_fraction=test_fraction, gap=gap,
                        extra=extra, force=force)[0]
