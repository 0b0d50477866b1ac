"""The files of a training work dir besides checkpoints: the lock, atomic writes, metrics.jsonl.

    workdir/train.lock      held (flock) by the one `train` process using the work dir
    workdir/config.json     the resolved config of the run (written atomically)
    workdir/metrics.jsonl   one JSON object per line: {"step", "kind": "train"|"val", ...}

A run writes only inside its own work dir: a lock or metrics file that is a symbolic link (a
`cp -rs` copy of another run, or a link planted in a shared runs folder) is refused, never
followed, and so is a linked checkpoints/ or best/ folder (`refuse_linked_run_files`); the files
written atomically (config.json, the store fingerprint) replace a link by a file of their own.

Every rewrite goes through `atomic_write` (temporary file + fsync + os.replace), so a kill leaves
either the old or the new file, never a truncated one; appends are flushed and fsynced per row,
and a row torn by a kill (the file's last line, with no newline) is dropped on resume.
"""
from __future__ import annotations

import datetime
import errno
import fcntl
import json
import logging
import os
import socket
import stat
import sys
from pathlib import Path

from posebert_jax.common.files import atomic_write

log = logging.getLogger(__name__)

LOCK_NAME = "train.lock"
METRICS_NAME = "metrics.jsonl"


class WorkdirBusy(RuntimeError):
    """Another live process holds the work dir's lock."""


class LinkedRunFile(WorkdirBusy):
    """A file or folder the run would write is a link (or not a regular file): writing it would
    change something outside the work dir. A WorkdirBusy, so callers refusing a busy work dir
    refuse this one too."""


# What a run appends to or writes inside (its own files); config.json and the fingerprint are
# written atomically (a link there is replaced, its target never written), so they are not here.
_APPENDED = (LOCK_NAME, METRICS_NAME)
_FOLDERS = ("checkpoints", "best", "tb")


def refuse_linked_run_files(workdir: str | Path) -> None:
    """Raises LinkedRunFile naming every file or folder of the run in `workdir` that is a
    symbolic link (or, for the lock and metrics, not a regular file), before anything is written."""
    workdir = Path(workdir)
    bad = []
    for name in _APPENDED:
        p = workdir / name
        if p.is_symlink() or (p.exists() and not p.is_file()):
            bad.append(p)
    for name in _FOLDERS:
        d = workdir / name
        if d.is_symlink():
            bad.append(d)
        elif d.is_dir():
            bad += sorted(p for p in d.iterdir() if p.is_symlink())
    if bad:
        raise LinkedRunFile(
            f"{', '.join(map(str, bad))}: {'is' if len(bad) == 1 else 'are'} a symbolic link or "
            f"not a regular file; a run writes only its own files (a `cp -rs` copy shares them "
            f"with the original run): replace {'it' if len(bad) == 1 else 'them'} by a copy "
            f"(`cp -r`) or train in a new work dir (nothing was changed)")


def _open_own(path: Path, flags: int) -> int:
    """os.open that never follows a link and refuses anything but a regular file with one name
    (a hard link to another file is not this run's file either)."""
    try:
        fd = os.open(path, flags | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except OSError as e:
        if e.errno in (errno.ELOOP, errno.EISDIR, errno.ENXIO):
            raise LinkedRunFile(f"{path}: a symbolic link or not a regular file: a run writes "
                                f"only its own files; remove it or train in a new work dir") from None
        raise
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
        os.close(fd)
        what = "not a regular file" if not stat.S_ISREG(st.st_mode) else \
            f"a file with {st.st_nlink} names (a hard link)"
        raise LinkedRunFile(f"{path}: {what}: a run writes only its own files; remove it or "
                            f"train in a new work dir")
    return fd


# --------------------------------------------------------------------------------------- lock
class WorkdirLock:
    """An exclusive `flock` on workdir/train.lock, released by the kernel when the holder dies,
    so a lock left by a killed run is simply taken over. The file names the holder (pid, host,
    start time, command) for the message a second run gets."""

    def __init__(self, workdir: str | Path):
        self.path = Path(workdir) / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> "WorkdirLock":
        # never through a link: truncating a planted link would empty the file it points to
        fd = _open_own(self.path, os.O_RDWR | os.O_CREAT)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip()
            os.close(fd)
            try:
                h = json.loads(holder)
                who = f"pid {h['pid']} on {h['host']} since {h['started']} ({h['command']})"
            except (ValueError, KeyError, TypeError):
                who = "another process"
            raise WorkdirBusy(f"{self.path.parent} is in use by {who}: wait for it to finish or "
                              f"use another --workdir") from None
        previous = os.pread(fd, 4096, 0).decode(errors="replace").strip()
        if previous:
            log.info("%s: taking over the lock of a run that is no longer alive (%s)", self.path,
                     previous.replace("\n", " "))
        me = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "command": " ".join(sys.argv)[:300]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(me) + "\n").encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)  # an empty lock file = nobody was running
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


# ------------------------------------------------------------------------------------ metrics
def _parse_rows(path: Path, *, torn_ok: bool) -> list[dict]:
    data = path.read_bytes()
    lines = data.decode(errors="replace").split("\n")
    rows = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            if torn_ok and i == len(lines) and not data.endswith(b"\n"):
                log.warning("%s: dropping the last line, torn by an interrupted write", path)
                continue
            raise ValueError(f"{path}:{i}: not a JSON line ({e})") from e
    return rows


def read_metrics(workdir: str | Path) -> list[dict]:
    """The rows of workdir/metrics.jsonl ([] when there is none); a bad line names file:line."""
    path = Path(workdir) / METRICS_NAME
    return _parse_rows(path, torn_ok=True) if path.exists() else []


def truncate_metrics(workdir: str | Path, step: int) -> None:
    """Keeps the rows of steps <= `step` (a resumed run logs the later ones again), atomically."""
    path = Path(workdir) / METRICS_NAME
    if not path.exists():
        return
    rows = _parse_rows(path, torn_ok=True)
    kept = [r for r in rows if r["step"] <= step]
    data = path.read_bytes()
    if len(kept) != len(rows) or (data and not data.endswith(b"\n")):  # or a torn last line
        atomic_write(path, "".join(json.dumps(r) + "\n" for r in kept).encode())


class MetricsLog:
    """Appends JSON lines to workdir/metrics.jsonl (and TensorBoard when tensorboardX exists)."""

    def __init__(self, workdir: str | Path):
        self.path = Path(workdir) / METRICS_NAME
        self._f = os.fdopen(_open_own(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT), "a")
        self._tb = None
        try:  # optional
            from tensorboardX import SummaryWriter
            self._tb = SummaryWriter(str(Path(workdir) / "tb"))
        except Exception:
            pass

    def write(self, step: int, kind: str, metrics: dict) -> None:
        self._f.write(json.dumps({"step": step, "kind": kind, **metrics}) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())
        if self._tb is not None:
            for k, v in metrics.items():
                if isinstance(v, (int, float)):  # numbers only (a "run" record holds the mesh)
                    self._tb.add_scalar(f"{kind}/{k}", v, step)

    def close(self) -> None:
        self._f.close()
        if self._tb is not None:
            self._tb.close()
