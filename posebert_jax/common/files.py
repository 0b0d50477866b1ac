"""The one way this package writes a file: atomically, durably, never through a link.

    atomic_write(path, b"...")                  # bytes or str
    atomic_write(path, lambda tmp: np.savez(tmp, ...))   # or a writer of a temporary path
    write_json(path, obj); read_json(path)

A temporary file next to `path` is written, fsynced, renamed over `path` and the folder fsynced,
so a reader or a kill sees the old file or the new one, never a torn one. A `path` that is a
symbolic link is replaced by a regular file (the link's target is never written), so a linked
file in a shared folder cannot redirect the write.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

__all__ = ["atomic_write", "write_json", "read_json", "fsync_dir", "flatten"]

_UMASK = os.umask(0)
os.umask(_UMASK)


def fsync_dir(path: str | os.PathLike) -> None:
    """fsync a folder, so a rename inside it survives a power cut."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike, data: bytes | str | Callable[[str], Any], *,
                 overwrite: bool = True) -> Path:
    """Writes `data` (bytes, text, or a function called with a temporary path to write) to
    `path` in one rename. overwrite=False refuses an existing `path` (FileExistsError) and
    checks again right before the rename. On any failure nothing is left behind."""
    path = Path(path)
    if not overwrite and (path.exists() or path.is_symlink()):
        raise FileExistsError(f"{path}: already exists")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp's 0600 -> what open() would have given
        if callable(data):
            os.close(fd)
            fd = -1
            data(tmp)
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        else:
            with os.fdopen(fd, "wb") as f:
                fd = -1
                f.write(data.encode() if isinstance(data, str) else data)
                f.flush()
                os.fsync(f.fileno())
        if not overwrite and (path.exists() or path.is_symlink()):
            raise FileExistsError(f"{path}: already exists")
        os.replace(tmp, path)
    except BaseException:
        if fd >= 0:
            os.close(fd)
        Path(tmp).unlink(missing_ok=True)  # ours, never published
        raise
    fsync_dir(path.parent)
    return path


def write_json(path: str | os.PathLike, obj, *, indent: int = 2) -> Path:
    return atomic_write(path, json.dumps(obj, indent=indent) + "\n")


def read_json(path: str | os.PathLike):
    """json.load whose errors name the file (a ValueError subclass, like JSONDecodeError)."""
    path = Path(path)
    try:
        return json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e


def flatten(tree: dict, prefix: str = "", sep: str = ".") -> dict:
    """{"a": {"b": 1}} -> {"a.b": 1}: nested dicts to dotted keys (lists stay values)."""
    out = {}
    for k, v in tree.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + sep, sep))
        else:
            out[key] = v
    return out
