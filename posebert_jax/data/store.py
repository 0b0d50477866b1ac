"""Writing prepared motion stores (the folder layout: `posebert_jax.data.store_reader`).

Writing is atomic: :func:`write_store` fills a hidden temporary sibling folder, and only once every
file is complete does it swap that folder in place of the target (old store moved aside, new one
renamed in, old one deleted). A failure at any point leaves the previous store untouched, and a
kill between the two renames is finished (or rolled back) by the next write to that path.
Only folders this tool provably wrote are ever replaced or deleted (`store_kind`): a folder with
any other file in it, or a manifest.json that is not a store's, is refused.
Sequences are streamed, so writing a large dataset does not hold it in memory either.

The reader's names (`MotionStore`, `StoreError`, `store_kind`, ...) are offered here too, so
`posebert_jax.data.store` is the one import for a store, read or written.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from posebert_jax.common.files import atomic_write
from posebert_jax.data.store_reader import (FORMAT_NAME, FORMAT_VERSION, STORE_FILES, STORE_MARKER,
                                            MotionStore, SequenceInfo, StoreError, is_store,
                                            store_kind, work_folders)
from posebert_jax.maths.np_rotations import forward_kinematics, rotmat_to_sixd
from posebert_jax.maths.skeleton import Skeleton

__all__ = ["FORMAT_VERSION", "STORE_MARKER", "StoreError", "SequenceInfo", "MotionStore",
           "write_store", "is_store", "store_kind", "check_target", "recover_interrupted_write"]

log = logging.getLogger(__name__)

_RESERVED_SEQ_KEYS = ("name", "start", "length", "split", "rotmats", "root_translation")
_RESERVED_MANIFEST_KEYS = ("format_version", "name", "fps", "num_frames", "num_sequences",
                           "num_joints", "splits", "rotation_format", "units", "source")
# Frames per forward-kinematics call: bounds the float64 temporaries for long sequences.
_FK_CHUNK = 4096
# Fixed .npy header size so the header can be rewritten in place once the frame count is known.
_NPY_HEADER_BYTES = 128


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


# --------------------------------------------------------------------------------------------
# the target folder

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

def _pid_of(work: Path) -> int | None:
    rest = work.name.rsplit(".", 1)[-1].split("-")  # tmp-<pid>-<tag>; no pid in it: None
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
    return all(p.name in STORE_FILES and p.is_file() for p in work.iterdir())


def recover_interrupted_write(path: str | os.PathLike) -> None:
    """Finish or roll back what a killed `write_store` left next to ``path``.

    A kill between the two renames of the swap leaves ``path`` missing, the previous store at
    ``.<name>.old-*`` and the complete new one at ``.<name>.tmp-*``: the new one is renamed in
    (complete = its manifest.json, written last, is there), else the old one is put back. Then
    leftover work folders of dead processes are deleted, but only those holding nothing but
    store files (nothing this tool did not write is removed).
    """
    path = Path(path)
    tmps = [t for t in work_folders(path, "tmp") if not _alive(_pid_of(t))]
    olds = work_folders(path, "old")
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
    atomic_write(tmp / STORE_MARKER,
                 json.dumps({"format": FORMAT_NAME, "format_version": FORMAT_VERSION}, indent=1))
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
        atomic_write(tmp / "sequences.json", json.dumps(index, indent=1))
        atomic_write(tmp / "skeleton.json", json.dumps(skeleton.to_dict(), indent=1))
        # last: its presence marks a complete store
        atomic_write(tmp / "manifest.json", json.dumps(manifest, indent=1))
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

