"""Prepared motion datasets on disk: one folder per dataset, memory-mapped for reading.

Layout of a store folder (``format_version`` 1)::

    manifest.json         {format_version: 1, name, fps, num_frames, num_sequences, num_joints,
                           splits: {split: {num_sequences, num_frames}}, rotation_format: "sixd",
                           units: "m", source, ...extra manifest keys}
    rotations.npy         (F, J, 6) float32  local rotations, 6D = R[..., :, :2].reshape(..., 6)
                                             (the layout of ``rotations.rotmat_to_sixd``)
    root_translation.npy  (F, 3)    float32  root translation in metres
    positions.npy         (F, J, 3) float32  joint positions by forward kinematics, metres
                                             (root at offsets[0] + root_translation)
    sequences.json        [{name, start, length, split, ...per-sequence metadata}]
    skeleton.json         Skeleton.to_dict() (offsets in metres)
    posebert-jax-store.json  {format: "posebert-jax-store", format_version}: the marker that says
                          this tool wrote the folder (stores written before the marker existed
                          are recognised by their manifest's format fields)

All frames of all sequences are concatenated along axis 0 (F frames in total); a sequence is the
slice ``[start, start + length)``. Reading maps the arrays (``np.load(mmap_mode="r")``) so a
40-hour AMASS store never has to fit in RAM.

This module reads stores (`MotionStore`) and says what a folder is (`store_kind`);
`posebert_jax.data.store` writes them.
"""
from __future__ import annotations

import dataclasses
import fnmatch
import json
import os
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from posebert_jax.maths.np_rotations import sixd_to_rotmat
from posebert_jax.maths.skeleton import Skeleton

__all__ = ["FORMAT_VERSION", "FORMAT_NAME", "STORE_MARKER", "STORE_FILES", "StoreError",
           "SequenceInfo", "MotionStore", "is_store", "store_kind", "work_folders"]

FORMAT_VERSION = 1
FORMAT_NAME = "posebert-jax-store"
STORE_MARKER = "posebert-jax-store.json"
# Every file write_store puts in a store folder: nothing else is ever deleted with it.
STORE_FILES = frozenset({"manifest.json", "rotations.npy", "root_translation.npy", "positions.npy",
                         "sequences.json", "skeleton.json", STORE_MARKER})


class StoreError(ValueError):
    """A store folder is missing, incomplete or inconsistent (the message names path and problem)."""


@dataclasses.dataclass(frozen=True)
class SequenceInfo:
    """One sequence of a store: frames ``[start, start + length)`` of the concatenated arrays.

    ``meta`` holds any further per-sequence fields of sequences.json (e.g. ``clip``: the source
    file a sequence was cut from, ``source_range``: its frame range in that file at the store fps).
    """
    name: str
    start: int
    length: int
    split: str
    meta: Mapping[str, Any] = dataclasses.field(default_factory=dict, compare=False)

    @property
    def clip(self) -> str:
        """Source clip this sequence comes from (``meta["clip"]``, else the sequence name)."""
        return str(self.meta.get("clip", self.name))

    @property
    def slice(self) -> slice:
        return slice(self.start, self.start + self.length)


# --------------------------------------------------------------------------------------------
# what a folder is

def _read_json_or_none(f: Path):
    try:
        with open(f) as fh:
            return json.load(fh)
    except (OSError, ValueError, UnicodeDecodeError):
        return None


def _written_by_us(path: Path) -> tuple[bool, str]:
    """(True, "") when ``path`` (a folder holding only store file names) carries this tool's marker
    or, for stores written before the marker, a manifest with this format's fields."""
    marker = _read_json_or_none(path / STORE_MARKER)
    if isinstance(marker, dict) and marker.get("format") == FORMAT_NAME:
        return True, ""
    m = _read_json_or_none(path / "manifest.json")
    if (isinstance(m, dict) and m.get("format_version") == FORMAT_VERSION
            and m.get("rotation_format") == "sixd" and m.get("units") == "m"
            and all(k in m for k in ("num_frames", "num_joints", "splits"))):
        return True, ""
    if (path / "manifest.json").exists():
        return False, "its manifest.json is not a posebert-jax store manifest"
    return False, f"it has no {STORE_MARKER} nor manifest.json"


def store_kind(path: str | os.PathLike) -> tuple[str, str]:
    """What is at ``path``, as (kind, detail):

    "absent" (nothing), "empty" (an empty folder), "store" (a store this tool wrote that opens),
    "broken" (a folder this tool wrote that does not open; detail = why) or "foreign" (anything
    else: a file, a folder with files this tool did not write, a manifest.json that is not a
    store's; detail = why). Only "empty", "store" and "broken" may ever be replaced.
    """
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return "absent", ""
    if not path.is_dir():
        return "foreign", f"{path} is not a store: it is not a folder"
    entries = sorted(p.name for p in path.iterdir())
    if not entries:
        return "empty", ""
    others = [e for e in entries if e not in STORE_FILES]
    if others:
        shown = ", ".join(others[:5]) + (f" (+{len(others) - 5} more)" if len(others) > 5 else "")
        return "foreign", f"{path} is not a store: it holds files a store does not have: {shown}"
    ours, why = _written_by_us(path)
    if not ours:
        return "foreign", f"{path} is not a store: {why}"
    try:
        MotionStore.open(path)
    except StoreError as e:
        return "broken", str(e)
    return "store", ""


def is_store(path: str | os.PathLike) -> bool:
    """True when ``path`` is a store folder this tool wrote (possibly a broken one)."""
    return store_kind(path)[0] in ("store", "broken")


def work_folders(path: Path, what: str) -> list[Path]:
    """Hidden work folders of write_store for ``path``: ``.<name>.<what>-<pid>-<tag>`` (``what``
    "tmp": a store being written, "old": the previous one moved aside during the swap)."""
    if not path.parent.is_dir():
        return []
    prefix = f".{path.name}.{what}-"
    return sorted(p for p in path.parent.iterdir() if p.name.startswith(prefix) and p.is_dir())


# --------------------------------------------------------------------------------------------
# reading

class MotionStore:
    """A prepared dataset opened for reading; arrays are read-only memory maps.

    Attributes:
      path, manifest (dict), name, fps, skeleton (Skeleton, metres),
      rotations (F, J, 6) memmap, root_translation (F, 3) memmap, positions (F, J, 3) memmap,
      sequences (list[SequenceInfo]).
    """

    def __init__(self, path: Path, manifest: dict, skeleton: Skeleton, sequences: list[SequenceInfo],
                 rotations: np.ndarray, root_translation: np.ndarray, positions: np.ndarray):
        self.path = path
        self.manifest = manifest
        self.skeleton = skeleton
        self.sequences = sequences
        self.rotations = rotations
        self.root_translation = root_translation
        self.positions = positions

    # --- opening -----------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | os.PathLike) -> "MotionStore":
        """Open and validate a store folder; raises StoreError naming the path and the problem."""
        path = Path(path)
        if not path.is_dir():
            hint = ""
            if work_folders(path, "tmp") or work_folders(path, "old"):
                hint = ("; an interrupted prepare left its work next to it: run the prepare "
                        "command again to finish it")
            raise StoreError(f"{path}: no such store folder{hint}")
        manifest = _read_json(path / "manifest.json")
        if not isinstance(manifest, dict):
            raise StoreError(f"{path / 'manifest.json'}: expected a JSON object")
        version = manifest.get("format_version")
        if version != FORMAT_VERSION:
            raise StoreError(f"{path / 'manifest.json'}: format_version {version!r} is not supported "
                             f"(this code reads version {FORMAT_VERSION}); re-run the prepare step")
        missing = [k for k in ("fps", "num_frames", "num_sequences", "num_joints", "splits")
                   if k not in manifest]
        if missing:
            raise StoreError(f"{path / 'manifest.json'}: missing keys {missing}")
        if manifest.get("rotation_format", "sixd") != "sixd":
            raise StoreError(f"{path / 'manifest.json'}: rotation_format "
                             f"{manifest['rotation_format']!r} is not supported (expected 'sixd')")
        try:
            F, J = int(manifest["num_frames"]), int(manifest["num_joints"])
            fps = float(manifest["fps"])
        except (TypeError, ValueError) as e:
            raise StoreError(f"{path / 'manifest.json'}: bad num_frames/num_joints/fps ({e})") from None
        if fps <= 0:
            raise StoreError(f"{path / 'manifest.json'}: fps must be > 0, got {fps}")
        try:
            skeleton = Skeleton.from_dict(_read_json(path / "skeleton.json"))
        except StoreError:
            raise
        except (KeyError, TypeError, ValueError) as e:
            raise StoreError(f"{path / 'skeleton.json'}: not a valid skeleton ({e})") from None
        if skeleton.num_joints != J:
            raise StoreError(f"{path}: skeleton.json has {skeleton.num_joints} joints, manifest "
                             f"num_joints is {J}")
        arrays = {}
        for key, row in (("rotations", (J, 6)), ("root_translation", (3,)), ("positions", (J, 3))):
            f = path / f"{key}.npy"
            if not f.is_file():
                raise StoreError(f"{f}: missing array file")
            try:
                a = np.load(f, mmap_mode="r")
            except (ValueError, OSError, EOFError) as e:  # truncated/garbled file
                raise StoreError(f"{f}: unreadable .npy ({e})") from None
            if a.shape != (F, *row):
                raise StoreError(f"{f}: shape {a.shape} is inconsistent with the manifest "
                                 f"(expected {(F, *row)}: num_frames={F}, num_joints={J})")
            arrays[key] = a
        raw = _read_json(path / "sequences.json")
        sequences = []
        try:
            for e in raw:
                meta = {k: v for k, v in e.items() if k not in ("name", "start", "length", "split")}
                sequences.append(SequenceInfo(str(e["name"]), int(e["start"]), int(e["length"]),
                                              str(e["split"]), meta))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise StoreError(f"{path / 'sequences.json'}: bad sequence entry ({e!r})") from None
        if len(sequences) != int(manifest["num_sequences"]):
            raise StoreError(f"{path}: sequences.json has {len(sequences)} entries, manifest "
                             f"num_sequences is {manifest['num_sequences']}")
        for s in sequences:
            if s.start < 0 or s.length <= 0 or s.start + s.length > F:
                raise StoreError(f"{path / 'sequences.json'}: sequence {s.name!r} frames "
                                 f"[{s.start}, {s.start + s.length}) outside [0, {F})")
        return cls(path, manifest, skeleton, sequences, arrays["rotations"],
                   arrays["root_translation"], arrays["positions"])

    def __reduce__(self):
        # pickling (e.g. into grain worker processes) sends the path, not the mapped arrays
        return (MotionStore.open, (str(self.path),))

    # --- properties --------------------------------------------------------------------------
    @property
    def name(self) -> str:
        return str(self.manifest.get("name", self.path.name))

    @property
    def fps(self) -> float:
        return float(self.manifest["fps"])

    @property
    def num_frames(self) -> int:
        return int(self.manifest["num_frames"])

    @property
    def num_joints(self) -> int:
        return int(self.manifest["num_joints"])

    @property
    def splits(self) -> tuple[str, ...]:
        """Split names present in the store, in first-appearance order."""
        return tuple(dict.fromkeys(s.split for s in self.sequences))

    def __len__(self) -> int:
        return len(self.sequences)

    def __repr__(self) -> str:
        return (f"MotionStore({str(self.path)!r}, name={self.name!r}, fps={self.fps:g}, "
                f"frames={self.num_frames}, joints={self.num_joints}, "
                f"splits={ {k: v['num_frames'] for k, v in self.manifest['splits'].items()} })")

    # --- selection ---------------------------------------------------------------------------
    def split_sequences(self, split: str | Sequence[str], *, clips: Sequence[str] | None = None,
                        exclude_clips: Sequence[str] = (),
                        sequence_filter: Callable[[SequenceInfo], bool] | None = None) -> list[int]:
        """Indices of the sequences of ``split`` (a name or several): the one sequence selection.

        ``clips`` / ``exclude_clips`` are fnmatch patterns matched against a sequence's source clip
        (`SequenceInfo.clip`) and its name: ``exclude_clips=["test2.bvh"]`` drops every sequence
        cut from test2.bvh (a model that never saw it), ``clips`` keeps only matching ones (None =
        all); ``sequence_filter`` is a further predicate on the SequenceInfo. Raises StoreError
        naming the store for a split not in it, or when nothing is left.
        """
        splits = [split] if isinstance(split, str) else list(split)
        missing = [s for s in splits if s not in self.splits]
        if missing:
            name = f"split {missing[0]!r}" if len(missing) == 1 else f"splits {missing}"
            raise StoreError(f"{self.path}: no {name} (splits: {list(self.splits)})")

        def matches(seq: SequenceInfo, patterns) -> bool:
            return any(fnmatch.fnmatchcase(k, p) for p in patterns for k in (seq.clip, seq.name))

        out = [i for i, s in enumerate(self.sequences)
               if s.split in splits and (clips is None or matches(s, clips))
               and not (exclude_clips and matches(s, exclude_clips))
               and (sequence_filter is None or sequence_filter(s))]
        if not out:
            raise StoreError(f"{self.path}: no sequences left in split(s) {splits} with clips="
                             f"{None if clips is None else list(clips)}, "
                             f"exclude_clips={list(exclude_clips)}")
        return out

    def check_finite(self, splits: Sequence[str] | None = None, *, chunk: int = 1 << 16) -> None:
        """Raises StoreError naming the store, the split, the sequence and its first frame holding
        a NaN or inf in any array, over the sequences of `splits` (None = all). Reads each frame
        once, `chunk` frames at a time; a split already checked on this store is not read again.
        Training calls it before any statistic: a NaN there surfaces only as "SVD did not
        converge" or a non-finite mean pose, far from the frame that caused it."""
        wanted = self.splits if splits is None else tuple(s for s in splits if s in self.splits)
        checked = self.__dict__.setdefault("_finite_splits", set())
        for s in self.sequences:
            if s.split not in wanted or s.split in checked:
                continue
            for key in ("rotations", "root_translation", "positions"):
                a = getattr(self, key)
                for lo in range(s.start, s.start + s.length, chunk):
                    rows = np.asarray(a[lo:min(lo + chunk, s.start + s.length)])
                    bad = ~np.isfinite(rows.reshape(len(rows), -1)).all(axis=1)
                    if bad.any():
                        frame = lo - s.start + int(np.argmax(bad))
                        raise StoreError(f"{self.path}: split {s.split!r}, sequence {s.name!r}: "
                                         f"{key}.npy is not finite (NaN or inf) at frame {frame} "
                                         f"of the sequence (row {s.start + frame}); re-run the "
                                         f"prepare step or drop that sequence")
        checked.update(wanted)

    def sequence_slice(self, i: int) -> slice:
        return self.sequences[i].slice

    def sequence_rotations(self, i: int) -> np.ndarray:
        """(N, J, 6) float32 6D rotations of sequence i (a read-only memmap view)."""
        return self.rotations[self.sequence_slice(i)]

    def sequence_rotmats(self, i: int) -> np.ndarray:
        """(N, J, 3, 3) float32 local rotation matrices of sequence i (Gram-Schmidt of the 6D)."""
        six = np.asarray(self.rotations[self.sequence_slice(i)], np.float64)
        return sixd_to_rotmat(six).astype(np.float32)

    def sequence_root_translation(self, i: int) -> np.ndarray:
        """(N, 3) float32 root translation of sequence i, metres (memmap view)."""
        return self.root_translation[self.sequence_slice(i)]

    def sequence_positions(self, i: int) -> np.ndarray:
        """(N, J, 3) float32 joint positions of sequence i, metres (memmap view)."""
        return self.positions[self.sequence_slice(i)]


def _read_json(f: Path):
    if not f.is_file():
        raise StoreError(f"{f}: missing file")
    try:
        with open(f) as fh:
            return json.load(fh)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise StoreError(f"{f}: corrupted JSON ({e})") from None
