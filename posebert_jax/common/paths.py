"""Where the cache (sdists, extracted clips) and prepared stores live by default.

Tiny and import-light on purpose: config presets import it to name their default store.
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["default_cache_dir", "default_data_dir"]


def default_cache_dir() -> Path:
    """``$POSEBERT_JAX_CACHE`` or ``~/.cache/posebert-jax``."""
    env = os.environ.get("POSEBERT_JAX_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "posebert-jax"


def default_data_dir(name: str) -> Path:
    """Where a prepared store goes when no --out is given: <cache>/data/<name>."""
    return default_cache_dir() / "data" / name
