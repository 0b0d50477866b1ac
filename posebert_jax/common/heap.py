"""Keep freed heap memory in the process (glibc), for the training and benchmark entry points.

XLA:CPU allocates each step's temporaries (~100 MB for the `smpl` step) as one block; glibc
serves a block that large from a fresh mmap and unmaps it when the step ends, so every step
page-faults all of it in again (24,800 faults, ~45 ms of a ~330 ms step on a 2-core VM). With
one arena, no mmap and no trimming the freed block stays in the heap and the next step reuses it.
The cost: memory freed by the process is not returned to the OS until it exits. So this is a
per-process choice: `posebert-jax train / demo / sweep / bench` make it (POSEBERT_JAX_KEEP_HEAP=0
opts out); importing the library never changes the allocator (POSEBERT_JAX_KEEP_HEAP=1 makes a
library user's process opt in at import).
"""
from __future__ import annotations

import os
import sys

_applied = False


def keep_freed_heap() -> bool:
    """Applies the setting (once; glibc on Linux only; POSEBERT_JAX_KEEP_HEAP=0 refuses it).
    Call it before JAX runs its first computation: threads that already hold an arena keep it.
    Returns whether the setting is in force."""
    global _applied
    if _applied:
        return True
    if os.environ.get("POSEBERT_JAX_KEEP_HEAP", "") == "0" or not sys.platform.startswith("linux"):
        return False
    import ctypes
    import platform
    if platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_max, m_arena_max = -1, -4, -8
    _applied = bool(libc.mallopt(m_arena_max, 1) and libc.mallopt(m_mmap_max, 0)
                    and libc.mallopt(m_trim_threshold, 2 ** 31 - 1))
    return _applied


def heap_kept() -> bool:
    return _applied
