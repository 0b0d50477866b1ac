"""posebert-jax: PoseBERT (Baradel et al., TPAMI 2022) in JAX / Flax NNX."""

__version__ = "0.1.0"


def _keep_freed_heap() -> bool:
    """glibc only, before JAX starts its threads: one malloc arena, no mmap, no trimming.

    XLA:CPU allocates each step's temporaries (~100 MB for the `smpl` step) in one block; glibc
    serves a block that large from a fresh mmap and unmaps it when the step ends, so every step
    page-faults all of it in again (24,800 faults, ~45 ms a step on a 2-core VM: ~13% of the
    step). With these settings the freed block stays in the heap and the next step reuses it.
    Set POSEBERT_JAX_KEEP_HEAP=0 to leave malloc alone. Without effect if JAX's CPU backend
    already runs when this package is imported (its threads keep their arenas)."""
    import os
    import sys
    if os.environ.get("POSEBERT_JAX_KEEP_HEAP", "1") == "0" or not sys.platform.startswith("linux"):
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
    return bool(libc.mallopt(m_arena_max, 1) and libc.mallopt(m_mmap_max, 0)
                and libc.mallopt(m_trim_threshold, 2 ** 31 - 1))


KEEP_HEAP = _keep_freed_heap()
