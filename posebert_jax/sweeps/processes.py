"""The sweep's child processes: started in a process group of their own, ended with the sweep
(even a `kill -9` of it), and the work dirs that a live process (an orphan of an earlier sweep, or
another sweep on the same study) still holds.

A child is told its parent's pid (`PARENT_ENV`); `die_with_parent` (called first thing in the
worker) asks Linux to send it SIGTERM when the parent dies (prctl PR_SET_PDEATHSIG) and, on any
OS, watches the parent from a thread, so that no point keeps training for a sweep that is gone.
SIGTERM lets the run save and stop; the next sweep resumes it exactly.
"""
from __future__ import annotations

import ctypes
import fcntl
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from posebert_jax.training.workdir import LOCK_NAME

PARENT_ENV = "POSEBERT_SWEEP_PARENT"
# the worker's exit status when another live process holds its work dir (EX_TEMPFAIL): the
# sweep waits for that process and tries again instead of calling the point failed
BUSY_EXIT = 75
_PR_SET_PDEATHSIG = 1
POLL_S = 5.0  # seconds between two looks at a busy work dir

_live: set[subprocess.Popen] = set()
_live_lock = threading.Lock()


def start_child(cmd: list[str], log, env: dict | None = None) -> subprocess.Popen:
    """Popen of `cmd` (output to the open file `log`) in its own process group, registered so
    that `end_children` can stop it."""
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            env={**os.environ, **(env or {}), PARENT_ENV: str(os.getpid())})
    with _live_lock:
        _live.add(proc)
    return proc


def wait_child(proc: subprocess.Popen) -> int:
    try:
        return proc.wait()
    finally:
        with _live_lock:
            _live.discard(proc)


def stop_child(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> None:
    """Sends `sig` to the child's whole process group (its data loaders too)."""
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def end_children() -> None:
    """SIGTERM to every live child's group, then wait for them (the sweep is stopping: a child in
    a group of its own gets no Ctrl-C from the terminal)."""
    with _live_lock:
        procs = list(_live)
    for p in procs:
        stop_child(p)
    for p in procs:
        wait_child(p)


def die_with_parent() -> None:
    """In a child started by `start_child`: end this process (SIGTERM) when the sweep that started
    it dies. No-op when not started by a sweep."""
    try:
        parent = int(os.environ.get(PARENT_ENV, ""))
    except ValueError:
        return
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)
        return

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os.kill(os.getpid(), signal.SIGTERM)
    threading.Thread(target=watch, name="die-with-parent", daemon=True).start()


# ------------------------------------------------------------------------- busy work dirs
def workdir_holder(workdir: Path) -> str | None:
    """None when no live process holds `workdir`'s run lock, else who does (from the lock file).
    Probes with a shared flock, never through a link, creating nothing."""
    path = Path(workdir) / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:
        return None  # no lock file (or a link: the run itself refuses that, with its message)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            text = os.pread(fd, 4096, 0).decode(errors="replace").strip()
            try:
                h = json.loads(text)
                return f"pid {h['pid']} on {h['host']} since {h['started']}"
            except (ValueError, KeyError, TypeError):
                return "another process"
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def wait_until_free(workdir: Path, say, poll_s: float | None = None) -> str | None:
    """Blocks while a live process holds `workdir`, saying once (through `say`) whom it waits for;
    returns that holder (None when the dir was free). poll_s: default POLL_S."""
    poll_s = POLL_S if poll_s is None else poll_s
    first = holder = workdir_holder(workdir)
    if holder:
        say(f"{workdir.name}: its work dir is in use by {holder} (a point still running from an "
            f"earlier sweep, or another sweep of this study): waiting for it to end")
    while holder:
        time.sleep(poll_s)
        holder = workdir_holder(workdir)
    return first
