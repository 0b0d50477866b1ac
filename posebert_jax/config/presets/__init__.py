"""The preset registry: every module here with a `get_config()` is a preset named after the file.

    posebert-jax train --config NAME --workdir DIR [--set key=value ...]

    from posebert_jax.config.presets import get_config, model_preset, names
    names()                       # ("lafan", "mano", "smpl", "tiny", ...)
    get_config("lafan")           # the full Config
    model_preset("tiny", depth=1) # just its PoseBERTConfig, with overrides

Adding a preset is adding one file here (it may build on another preset's get_config()).
The package itself imports only `config.errors` (a leaf), so any module may read the names;
a preset's own module loads when it is asked for.
"""
from __future__ import annotations

import dataclasses
import importlib
import pkgutil

from posebert_jax.config.errors import ConfigError


def names() -> tuple[str, ...]:
    """The preset names: the modules of this package (files starting with _ are helpers)."""
    return tuple(sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_")))


def get_config(name: str):
    """The `Config` of preset `name` (a `ConfigError` lists the known ones)."""
    if name not in names():
        raise ConfigError(f"unknown preset {name!r}; known presets: {', '.join(names())}")
    return importlib.import_module(f"{__name__}.{name}").get_config()


def model_preset(name: str, **overrides):
    """The `PoseBERTConfig` of preset `name`, with `overrides` applied (validation re-runs)."""
    model = get_config(name).model
    return dataclasses.replace(model, **overrides) if overrides else model
