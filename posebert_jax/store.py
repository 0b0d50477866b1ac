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

All frames of all sequences are concatenated along axis 0 (F frames in total); a sequence is the
slice ``[start, start + length)``. Reading maps the arrays (``np.load(mmap_mode="r")``) so a
40-hour AMASS store never has to fit in RAM.

Writing is atomic: :func:`write_store` fills a hidden temporary sibling folder, and only once every
file is complete does it swap that folder in place of the target (old store moved aside, new one
renamed in, old one deleted). A failure at any point leaves the previous store untouched.
Sequences are streamed, so writing a large dataset does not hold it in memory either.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from posebert_jax.np_rotations import rotmat_to_sixd, sixd_to_rotmat
from posebert_jax.skeleton import Skeleton

__all__ = ["FORMAT_VERSION", "StoreError", "SequenceInfo", "MotionStore", "write_store",
           "is_store"]

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
_ARRAYS = ("rotations", "root_translation", "positions")
_RESERVED_SEQ_KEYS = ("name", "start", "length", "split", "rotmats", "root_translation")
_RESERVED_MANIFEST_KEYS = ("format_version", "name", "fps", "num_frames", "num_sequences",
                           "num_joints", "splits", "rotation_format", "units", "source")
# Frames per forward-kinematics call: bounds memory for long sequences and, with padding of the
# last chunk, keeps one array shape per skeleton (one jit compilation, if FK is jitted).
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
    """Positions (N, J, 3) float32 via ``kinematics.forward_kinematics``, chunked.

    The shared FK, so stored positions follow exactly the project's convention. Imported here, not
    at module level: kinematics imports JAX, and readers of a store (grain workers) must not.
    """
    from posebert_jax.kinematics import forward_kinematics
    n = rotmats.shape[0]
    out = np.empty((n, skeleton.num_joints, 3), np.float32)
    offsets = np.asarray(skeleton.offsets, np.float32)
    for s in range(0, n, _FK_CHUNK):
        r = rotmats[s:s + _FK_CHUNK]
        t = root_translation[s:s + _FK_CHUNK]
        m = r.shape[0]
        # pad to a power of two (<= _FK_CHUNK): a handful of shapes per skeleton, so a jitted
        # FK compiles a few times per store, not once per sequence length
        size = min(_FK_CHUNK, 1 << max(6, (m - 1).bit_length()))
        if m < size:
            r = np.concatenate([r, np.broadcast_to(np.eye(3, dtype=r.dtype),
                                                   (size - m, *r.shape[1:]))])
            t = np.concatenate([t, np.zeros((size - m, 3), t.dtype)])
        _, pos = forward_kinematics(r, offsets, tuple(skeleton.parents), t)
        out[s:s + m] = np.asarray(pos)[:m]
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


def is_store(path: str | os.PathLike) -> bool:
    """True when ``path`` is a folder holding a manifest.json (a store, possibly a broken one)."""
    return (Path(path) / "manifest.json").is_file()


# --------------------------------------------------------------------------------------------
# writing

def write_store(path: str | os.PathLike, *, name: str, skeleton: Skeleton, fps: float,
                sequences: Iterable[Mapping[str, Any]], source: str,
                extra_manifest: Mapping[str, Any] | Callable[[], Mapping[str, Any]] | None = None
                ) -> Path:
    """Write a store folder atomically and return its path.

    Args:
      path: target folder. If it exists it must be a store (manifest.json) or an empty folder;
        it is replaced only once the new store is complete.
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
      name, no sequences); StoreError when the target is an unrelated non-empty folder.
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
    if path.exists() and not (path.is_dir() and (is_store(path) or not any(path.iterdir()))):
        raise StoreError(f"{path}: exists and is not a store (no manifest.json) nor an empty "
                         "folder; refusing to replace it")

    path.parent.mkdir(parents=True, exist_ok=True)
    tag = uuid.uuid4().hex[:8]
    tmp = path.parent / f".{path.name}.tmp-{tag}"
    tmp.mkdir()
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
            raise StoreError(f"{path}: no such store folder")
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
    def split_sequences(self, split: str, *, exclude_clips: Iterable[str] = (),
                        clips: Iterable[str] | None = None) -> list[int]:
        """Indices of the sequences of ``split``.

        ``exclude_clips`` drops sequences cut from those source clips (``SequenceInfo.clip``), e.g.
        ``store.split_sequences("train", exclude_clips=["test2.bvh"])`` for a model that never saw
        test2.bvh; ``clips`` keeps only those clips. Raises StoreError for a split not in the store.
        """
        if split not in self.splits:
            raise StoreError(f"{self.path}: no split {split!r} (splits: {list(self.splits)})")
        excl = set(exclude_clips)
        keep = None if clips is None else set(clips)
        return [i for i, s in enumerate(self.sequences)
                if s.split == split and s.clip not in excl and (keep is None or s.clip in keep)]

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
