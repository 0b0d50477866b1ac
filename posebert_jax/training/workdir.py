"""The files of a training work dir besides checkpoints: the lock, atomic writes, metrics.jsonl.

    workdir/train.lock      held (flock) by the one `train` process using the work dir
    workdir/config.json     the resolved config of the run (written atomically)
    workdir/metrics.jsonl   one JSON object per line: {"step", "kind": "train"|"val", ...}

Every rewrite goes through `atomic_write` (temporary file + fsync + os.replace), so a kill leaves
either the old or the new file, never a truncated one; appends are flushed and fsynced per row,
and a row torn by a kill (the file's last line, with no newline) is dropped on resume.
"""
from __future__ import annotations

import datetime
import fcntl
import json
import logging
import os
import socket
import sys
from pathlib import Path

from posebert_jax.common.files import atomic_write

log = logging.getLogger(__name__)

LOCK_NAME = "train.lock"
METRICS_NAME = "metrics.jsonl"


class WorkdirBusy(RuntimeError):
    """Another live process holds the work dir's lock."""


# --------------------------------------------------------------------------------------- lock
class WorkdirLock:
    """An exclusive `flock` on workdir/train.lock, released by the kernel when the holder dies,
    so a lock left by a killed run is simply taken over. The file names the holder (pid, host,
    start time, command) for the message a second run gets."""

    def __init__(self, workdir: str | Path):
        self.path = Path(workdir) / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> "WorkdirLock":
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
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
        self._f = self.path.open("a")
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
