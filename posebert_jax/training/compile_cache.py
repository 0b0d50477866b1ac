"""A persistent XLA compilation cache, on by default for every entry point.

Compiling the `lafan` step takes 12-17 s on a 2-core CPU and every process paid it again (each
`train`, `evaluate`, sweep point and test worker). JAX can keep compiled programs on disk, keyed
by the program, the compile options (which carry XLA's flags, `jax_disable_most_optimizations`
included), the devices and the jax / jaxlib version, so a second process that compiles the same
program reads it instead; an entry that does not match is simply a miss.

Concurrent processes: JAX writes an entry with a plain `write_bytes`, so without a lock a reader
can see half an entry and two writers can interleave. Giving the cache a size limit makes JAX
take a `filelock` lock around every read and write (and evict the least recently used entries
beyond the limit); without the `filelock` package the cache stays off rather than unsafe.

    POSEBERT_JAX_COMPILE_CACHE=0            turns it off
    POSEBERT_JAX_COMPILE_CACHE=/some/dir    puts it elsewhere (default <cache>/xla, the project's
                                            cache dir: $POSEBERT_JAX_CACHE or ~/.cache/posebert-jax)
    POSEBERT_JAX_COMPILE_CACHE_MAX_GB=4     the size limit (default 4 GB)
"""
from __future__ import annotations

import importlib.util
import logging
import os
from pathlib import Path

from posebert_jax.common.paths import default_cache_dir

log = logging.getLogger(__name__)
ENV = "POSEBERT_JAX_COMPILE_CACHE"
MAX_GB_ENV = "POSEBERT_JAX_COMPILE_CACHE_MAX_GB"


def cache_dir() -> Path | None:
    """Where the cache lives, or None when POSEBERT_JAX_COMPILE_CACHE=0 turns it off."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() in ("0", "off", "false", "no"):
        return None
    return Path(value).expanduser() if value and value != "1" else default_cache_dir() / "xla"


def _max_bytes() -> int:
    value = os.environ.get(MAX_GB_ENV, "4")
    try:
        gb = float(value)
    except ValueError:
        raise ValueError(f"{MAX_GB_ENV}={value!r}: expected a number of GB, e.g. 4") from None
    if gb <= 0:
        raise ValueError(f"{MAX_GB_ENV}={value!r}: must be > 0 (POSEBERT_JAX_COMPILE_CACHE=0 "
                         f"turns the cache off)")
    return int(gb * 1e9)


def enable_compile_cache(min_compile_secs: float = 0.0, *, export_env: bool = True) -> Path | None:
    """Points JAX's persistent compilation cache at `cache_dir()` (idempotent; call it before the
    first compile). Programs that compile faster than `min_compile_secs` are not stored; by
    default every one is, so a warm process compiles nothing (model init alone runs ~50 small
    programs, each far cheaper to read than to compile). export_env: also set the JAX_* variables in os.environ, so processes
    this one starts (sweep workers) use the same cache from their first compile.
    Returns the folder, or None when the cache is off or cannot be used."""
    folder = cache_dir()
    if folder is None:
        return None
    max_bytes = _max_bytes()
    if importlib.util.find_spec("filelock") is None:  # JAX's lock around cache reads and writes
        log.warning("compilation cache off: the `filelock` package is not installed "
                    "(pip install filelock), and without it processes sharing %s could read "
                    "half-written entries", folder)
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a read-only home: run without the cache, say why once
        log.warning("compilation cache off: cannot create %s (%s)", folder, e)
        return None
    import jax
    settings = {"jax_compilation_cache_dir": str(folder),
                "jax_persistent_cache_min_compile_time_secs": float(min_compile_secs),
                "jax_persistent_cache_min_entry_size_bytes": 0,
                "jax_compilation_cache_max_size": max_bytes}
    for name, value in settings.items():
        jax.config.update(name, value)
        if export_env:
            os.environ[name.upper()] = str(value)
    return folder
