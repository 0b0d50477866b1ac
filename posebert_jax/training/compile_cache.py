"""A persistent XLA compilation cache, on by default for every entry point.

Compiling the `lafan` step takes 12-17 s on a 2-core CPU and every process paid it again (each
`train`, `evaluate`, sweep point and test worker). JAX can keep compiled programs on disk, keyed
by the program, the compile options, the flags and the jax / jaxlib version, so a second process
that compiles the same program reads it instead. JAX writes each entry whole under a unique name
and renames it into place, so concurrent processes share one folder safely; an entry that does not
match (another jaxlib, other flags) is simply a miss.

    POSEBERT_JAX_COMPILE_CACHE=0            turns it off
    POSEBERT_JAX_COMPILE_CACHE=/some/dir    puts it elsewhere (default <cache>/xla, the project's
                                            cache dir: $POSEBERT_JAX_CACHE or ~/.cache/posebert-jax)
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

from posebert_jax.common.paths import default_cache_dir

log = logging.getLogger(__name__)
ENV = "POSEBERT_JAX_COMPILE_CACHE"


def cache_dir() -> Path | None:
    """Where the cache lives, or None when POSEBERT_JAX_COMPILE_CACHE=0 turns it off."""
    value = os.environ.get(ENV, "")
    if value.strip().lower() in ("0", "off", "false", "no"):
        return None
    return Path(value).expanduser() if value.strip() and value.strip() != "1" else default_cache_dir() / "xla"


def enable_compile_cache(min_compile_secs: float = 0.5) -> Path | None:
    """Points JAX's persistent compilation cache at `cache_dir()` (idempotent). Programs that
    compile faster than `min_compile_secs` are not stored: reading them back would not pay.
    Returns the folder, or None when the cache is off or its folder cannot be made."""
    import jax
    folder = cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:  # a read-only home: train without the cache, say why once
        log.warning("compilation cache off: cannot create %s (%s)", folder, e)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_secs))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
