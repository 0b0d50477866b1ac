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

Writing is atomic: :func:`write_store` fills a hidden temporary sibling folder, and only once every
file is complete does it swap that folder in place of the target (old store moved aside, new one
renamed in, old one deleted). A failure at any point leaves the previous store untouched, and a
kill between the two renames is finished (or rolled back) by the next write to that path.
Only folders this tool provably wrote are ever replaced or deleted (`store_kind`): a folder with
any other file in it, or a manifest.json that is not a store's, is refused.
Sequences are streamed, so writing a large dataset does not hold it in memory either.
"""
from __future__ import annotations

import dataclasses
import fnmatch
import json
import logging
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from posebert_jax.maths.np_rotations import forward_kinematics, rotmat_to_sixd, sixd_to_rotmat
from posebert_jax.maths.skeleton import Skeleton

__all__ = ["FORMAT_VERSION", "STORE_MARKER", "StoreError", "SequenceInfo", "MotionStore",
           "write_store", "is_store", "store_kind", "check_target", "recover_interrupted_write"]

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
FORMAT_NAME = "posebert-jax-store"
STORE_MARKER = "posebert-jax-store.json"
# Every file write_store puts in a store folder: nothing else is ever deleted with it.
_STORE_FILES = frozenset({"manifest.json", "rotations.npy", "root_translation.npy", "positions.npy",
                          "sequences.json", "skeleton.json", STORE_MARKER})
_ARRAYS = ("rotations", "root_translation", "positions")
_RESERVED_SEQ_KEYS = ("name", "start", "length", "split", "rotmats", "root_translation")
_RESERVED_MANIFEST_KEYS = ("format_version", "name", "fps", "num_frames", "num_sequences",
                           "num_joints", "splits", "rotation_format", "units", "source")
# Frames per forward-kinematics call: bounds the float64 temporaries for long sequences.
_FK_CHUNK = 4096
# Fixed .npy header size so the header can be rewritten in place once the frame count is known.
_NPY_HEADER_BYTES = 128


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
# forward kinematics

def _fk_positions(rotmats: np.ndarray, skeleton: Skeleton, root_translation: np.ndarray) -> np.ndarray:
    """Positions (N, J, 3) float32 by ``np_rotations.forward_kinematics`` (the data side's FK, the
    NumPy twin of ``kinematics.forward_kinematics``), in float64 and in chunks of frames."""
    n = rotmats.shape[0]
    out = np.empty((n, skeleton.num_joints, 3), np.float32)
    offsets = np.asarray(skeleton.offsets, np.float64)
    for s in range(0, n, _FK_CHUNK):
        r = np.asarray(rotmats[s:s + _FK_CHUNK], np.float64)
        t = np.asarray(root_translation[s:s + _FK_CHUNK], np.float64)
        out[s:s + len(r)] = forward_kinematics(r, offsets, skeleton.parents, t)[1]
    return out


# --------------------------------------------------------------------------------------------
# streaming .npy writer

class _NpyAppender:
    """Append float32 rows to a .npy whose first dimension is unknown until :meth:`close`.

    The header is written with a fixed size (``_NPY_HEADER_BYTES``) and rewritten with the final
    shape on close, so the file is a valid .npy that ``np.load(mmap_mode="r")`` maps.
    """

    def __init__(self, path: Path, row_shape: tuple[int, ...]):
        self.path, self.row_shape, self.rows = path, tuple(row_shape), 0
        self._f = open(path, "wb")
        self._f.write(self._header(0))

    def _header(self, n: int) -> bytes:
        d = {"descr": "<f4", "fortran_order": False, "shape": (n, *self.row_shape)}
        text = repr(d).encode("latin1")
        pad = _NPY_HEADER_BYTES - 10 - len(text) - 1
        if pad < 0:  # pragma: no cover - only for absurd shapes
            raise ValueError(f"{self.path}: shape {d['shape']} does not fit the .npy header")
        return b"\x93NUMPY\x01\x00" + (len(text) + pad + 1).to_bytes(2, "little") + text \
            + b" " * pad + b"\n"

    def append(self, a: np.ndarray) -> None:
        a = np.ascontiguousarray(a, dtype="<f4")
        assert a.shape[1:] == self.row_shape, (a.shape, self.row_shape)
        self._f.write(a.tobytes())
        self.rows += a.shape[0]

    def close(self) -> None:
        self._f.seek(0)
        self._f.write(self._header(self.rows))
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()

    def abort(self) -> None:
        if not self._f.closed:
            self._f.close()


def _write_json(path: Path, obj) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())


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
    others = [e for e in entries if e not in _STORE_FILES]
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


def check_target(path: str | os.PathLike, *, force: bool = False) -> str:
    """Check, before any input is read, that a store may be written at ``path``; returns its kind.

    Finishes an interrupted write first (`recover_interrupted_write`). Raises StoreError for a
    "foreign" target (never replaced), and for an existing "store" or "broken" one unless
    ``force``.
    """
    path = Path(path)
    recover_interrupted_write(path)
    kind, detail = store_kind(path)
    if kind == "foreign":
        raise StoreError(f"{detail}; refusing to write a store there (nothing was changed): "
                         "choose another output folder")
    if kind in ("store", "broken") and not force:
        what = "a store" if kind == "store" else f"a broken store ({detail})"
        raise StoreError(f"{path} already holds {what}; use --force to rebuild it")
    return kind


# --------------------------------------------------------------------------------------------
# interrupted writes

def _siblings(path: Path, what: str) -> list[Path]:
    """Hidden work folders of write_store for ``path``: ``.<name>.<what>-<pid>-<tag>``."""
    if not path.parent.is_dir():
        return []
    prefix = f".{path.name}.{what}-"
    return sorted(p for p in path.parent.iterdir() if p.name.startswith(prefix) and p.is_dir())


def _pid_of(work: Path) -> int | None:
    rest = work.name.rsplit(".", 1)[-1].split("-")  # tmp-<pid>-<tag> (or tmp-<tag>: older code)
    return int(rest[1]) if len(rest) == 3 and rest[1].isdigit() else None


def _alive(pid: int | None) -> bool:
    if pid is None or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, not ours to signal
        return True
    return True


def _only_store_files(work: Path) -> bool:
    return all(p.name in _STORE_FILES and p.is_file() for p in work.iterdir())


def recover_interrupted_write(path: str | os.PathLike) -> None:
    """Finish or roll back what a killed `write_store` left next to ``path``.

    A kill between the two renames of the swap leaves ``path`` missing, the previous store at
    ``.<name>.old-*`` and the complete new one at ``.<name>.tmp-*``: the new one is renamed in
    (complete = its manifest.json, written last, is there), else the old one is put back. Then
    leftover work folders of dead processes are deleted, but only those holding nothing but
    store files (nothing this tool did not write is removed).
    """
    path = Path(path)
    tmps = [t for t in _siblings(path, "tmp") if not _alive(_pid_of(t))]
    olds = _siblings(path, "old")
    if not path.exists() and not path.is_symlink():
        done = [t for t in tmps if (t / "manifest.json").is_file() and _only_store_files(t)]
        if done:
            log.warning("%s: finishing an interrupted write (renaming %s in)", path, done[-1].name)
            os.replace(done[-1], path)
            tmps.remove(done[-1])
        elif olds:
            log.warning("%s: rolling back an interrupted write (putting %s back)", path, olds[-1].name)
            os.replace(olds[-1], path)
            olds = olds[:-1]
    for work in tmps + olds:
        if _only_store_files(work):
            log.info("removing %s, left by an interrupted write", work)
            shutil.rmtree(work, ignore_errors=True)
        else:
            log.warning("%s: left as is (it holds files a store does not have)", work)


# --------------------------------------------------------------------------------------------
# writing

def write_store(path: str | os.PathLike, *, name: str, skeleton: Skeleton, fps: float,
                sequences: Iterable[Mapping[str, Any]], source: str,
                extra_manifest: Mapping[str, Any] | Callable[[], Mapping[str, Any]] | None = None
                ) -> Path:
    """Write a store folder atomically and return its path.

    Args:
      path: target folder. If it exists it must be a store this tool wrote or an empty folder
        (`store_kind`); it is replaced only once the new store is complete.
      name: dataset name (manifest ``name``).
      skeleton: the one skeleton of every sequence, offsets in metres (``units == "m"``).
      fps: frame rate of every sequence (> 0).
      sequences: iterable (may be a generator: it is streamed) of dicts with ``name`` (unique),
        ``split``, ``rotmats`` (N, J, 3, 3) local rotations, ``root_translation`` (N, 3) metres, and
        optionally further JSON-serialisable fields kept in sequences.json (e.g. ``clip``).
      source: free text describing where the data came from.
      extra_manifest: more JSON-serialisable manifest keys (may not override the standard ones),
        or a zero-argument callable returning them, called once every sequence has been consumed
        (for metadata gathered while streaming, e.g. a list of skipped files).

    Raises:
      ValueError naming the sequence and problem for a bad sequence (shape, NaN/inf, duplicate
      name, no sequences); StoreError, before any sequence is read, when the target is not a
      store this tool wrote nor an empty folder.
    """
    path = Path(path)
    if not isinstance(skeleton, Skeleton):
        raise TypeError(f"write_store({path}): skeleton must be a Skeleton, got {type(skeleton)}")
    if skeleton.units != "m":
        raise ValueError(f"write_store({path}): skeleton offsets must be in metres, got units "
                         f"{skeleton.units!r} (convert with Skeleton.scaled)")
    fps = float(fps)
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"write_store({path}): fps must be > 0, got {fps}")
    check_target(path, force=True)  # finishes an interrupted write; refuses a foreign folder

    path.parent.mkdir(parents=True, exist_ok=True)
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp = path.parent / f".{path.name}.tmp-{tag}"
    tmp.mkdir()
    _write_json(tmp / STORE_MARKER, {"format": FORMAT_NAME, "format_version": FORMAT_VERSION})
    J = skeleton.num_joints
    writers = []
    try:
        rot_w = _NpyAppender(tmp / "rotations.npy", (J, 6))
        writers.append(rot_w)
        tr_w = _NpyAppender(tmp / "root_translation.npy", (3,))
        writers.append(tr_w)
        pos_w = _NpyAppender(tmp / "positions.npy", (J, 3))
        writers.append(pos_w)
        index: list[dict] = []
        seen: set[str] = set()
        splits: dict[str, dict[str, int]] = {}
        start = 0
        for k, seq in enumerate(sequences):
            seq_name = str(seq.get("name", ""))
            where = f"write_store({path}): sequence {k} ({seq_name!r})"
            if not seq_name:
                raise ValueError(f"{where}: missing 'name'")
            if seq_name in seen:
                raise ValueError(f"{where}: duplicate sequence name")
            seen.add(seq_name)
            split = seq.get("split")
            if not isinstance(split, str) or not split:
                raise ValueError(f"{where}: 'split' must be a non-empty string, got {split!r}")
            R = np.asarray(seq["rotmats"], dtype=np.float32)
            t = np.asarray(seq["root_translation"], dtype=np.float32)
            n = R.shape[0] if R.ndim else 0
            if R.shape != (n, J, 3, 3) or n == 0:
                raise ValueError(f"{where}: rotmats shape {R.shape}, expected (N>0, {J}, 3, 3) "
                                 f"for the {J}-joint skeleton")
            if t.shape != (n, 3):
                raise ValueError(f"{where}: root_translation shape {t.shape}, expected ({n}, 3)")
            if not (np.isfinite(R).all() and np.isfinite(t).all()):
                raise ValueError(f"{where}: contains NaN or inf values")
            pos = _fk_positions(R, skeleton, t)
            rot_w.append(rotmat_to_sixd(R))
            tr_w.append(t)
            pos_w.append(pos)
            meta = {key: v for key, v in seq.items() if key not in _RESERVED_SEQ_KEYS}
            entry = {"name": seq_name, "start": start, "length": n, "split": split, **meta}
            json.dumps(entry)  # fail here, naming nothing half-written, if meta is not JSON
            index.append(entry)
            sp = splits.setdefault(split, {"num_sequences": 0, "num_frames": 0})
            sp["num_sequences"] += 1
            sp["num_frames"] += n
            start += n
        if not index:
            raise ValueError(f"write_store({path}): no sequences to write")
        extra = dict((extra_manifest() if callable(extra_manifest) else extra_manifest) or {})
        clash = sorted(set(extra) & set(_RESERVED_MANIFEST_KEYS))
        if clash:
            raise ValueError(f"write_store({path}): extra_manifest may not set {clash}")
        json.dumps(extra)
        for w in writers:
            w.close()
        manifest = {"format_version": FORMAT_VERSION, "name": str(name), "fps": fps,
                    "num_frames": start, "num_sequences": len(index), "num_joints": J,
                    "splits": splits, "rotation_format": "sixd", "units": "m",
                    "source": str(source), **extra}
        _write_json(tmp / "sequences.json", index)
        _write_json(tmp / "skeleton.json", skeleton.to_dict())
        _write_json(tmp / "manifest.json", manifest)  # last: its presence marks a complete store
        _swap_in(tmp, path, tag)
    except BaseException:
        for w in writers:
            w.abort()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote store %s: %d sequences, %d frames, %s", path, len(index), start,
             {s: v["num_frames"] for s, v in splits.items()})
    return path


def _swap_in(tmp: Path, path: Path, tag: str) -> None:
    """Put the complete folder ``tmp`` at ``path``; the old store is deleted only after success."""
    if not path.exists():
        os.replace(tmp, path)
        return
    old = path.parent / f".{path.name}.old-{tag}"
    os.replace(path, old)
    try:
        os.replace(tmp, path)
    except BaseException:
        os.replace(old, path)  # put the previous store back
        raise
    shutil.rmtree(old, ignore_errors=True)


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
            if _siblings(path, "tmp") or _siblings(path, "old"):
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
