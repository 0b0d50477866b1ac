"""Loading one run's configuration (the sections are `config.sections`): a preset, a config
file or a saved config.json, then `--set key=value` overrides.

    cfg = load_config("lafan")                                  # a preset name ...
    cfg = load_config("my_exp.py")                              # ... a file with get_config()
    cfg = load_config("runs/x/config.json")                     # ... or a saved resolved config
    cfg = apply_overrides(cfg, ["optim.lr=3e-4", "model.depth=2"])

Sections: model (PoseBERTConfig), data, mask, augment, optim, train, ckpt. An unknown section or
key is a `ConfigError` that lists the valid ones; values are parsed as Python literals and checked
against the field's type.
"""
from __future__ import annotations

import ast
import dataclasses
import importlib.util
import json
import traceback
import types
import typing
from pathlib import Path
from typing import Any

from posebert_jax.common.files import write_json
from posebert_jax.config.errors import ConfigError
from posebert_jax.config.presets import get_config as preset_config
from posebert_jax.config.presets import names as preset_names
from posebert_jax.config.sections import Config


# ----------------------------------------------------------------------- dict <-> dataclass
def to_dict(cfg) -> dict:
    """JSON-ready nested dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=list))


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _describe(tp: Any) -> str:
    """What a value of annotation `tp` must be, in the words of the error messages."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(tp))
    if origin is typing.Literal:
        return f"one of {typing.get_args(tp)}"
    if origin in (tuple, list):
        return "a sequence"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string",
            type(None): "None"}.get(tp, getattr(tp, "__name__", str(tp)))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Checks and converts one value to the annotated type `tp` (or raises ConfigError naming the
    dotted `key`): JSON and `--set` give lists for tuples and ints for floats."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError:
                pass
        raise ConfigError(f"{key} must be {_describe(tp)}, got {value!r}")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{key} must be one of {typing.get_args(tp)}, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (tuple, list)):
            raise ConfigError(f"{key} must be a sequence, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{key} must have {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, key) for v, a in zip(value, args))
        inner = args[0] if args else Any
        seq = [_coerce(v, inner, key) for v in value]
        return tuple(seq) if origin is tuple else seq
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key} must be a mapping for {tp.__name__}, got {value!r}")
        return _build(tp, value, key)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key} must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise ConfigError(f"{key} must be an integer, got {value!r}")
        return int(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} must be a string, got {value!r}")
        return value
    return value


def _build(cls, d: dict, prefix: str):
    """Dataclass `cls` from a nested dict whose keys sit under the dotted `prefix` ("" for the
    whole Config); the sections' own ValueErrors pass through (they name section.field)."""
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = set(d) - set(names)
    if unknown:
        raise ConfigError(f"{prefix or 'config'} has unknown key(s) {sorted(unknown)}; valid "
                          f"keys: {sorted(names)}")
    return cls(**{k: _coerce(v, hints[k], f"{prefix}.{k}" if prefix else k) for k, v in d.items()})


def from_dict(cls, d: dict, where: str = "config"):
    """Builds dataclass `cls` (Config or one section) from a nested dict; unknown keys, values of
    the wrong type and values a section refuses are a ConfigError that starts with `where` (the
    file it came from)."""
    prefix = "" if cls is Config else cls.section_name
    try:
        return _build(cls, d, prefix)
    except (TypeError, ValueError) as e:  # ConfigError included: one prefix, the source
        raise ConfigError(f"{where}: {e}") from e
    except RecursionError:  # a value nested past the interpreter's limit (even its repr fails)
        raise ConfigError(f"{where}: nested too deeply to be a configuration") from None


# ------------------------------------------------------------------------------- overrides
def _parse_value(text: str) -> Any:
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text  # a bare word is a string


def set_value(cfg, dotted: str, value: Any, where: str = ""):
    """Returns a copy of the dataclass tree `cfg` with `dotted` (e.g. "optim.lr") set; `where`
    is the dotted path of `cfg` itself ("" for the whole Config)."""
    head, _, rest = dotted.partition(".")
    key = f"{where}.{head}" if where else head
    full = f"{where}.{dotted}" if where else dotted
    names = [f.name for f in dataclasses.fields(cfg)]
    if head not in names:
        raise ConfigError(f"unknown config key {key}; valid keys here: {names}")
    current = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"{key} is a value, not a section: cannot set {dotted!r}")
        new = set_value(current, rest, value, key)
    else:
        if dataclasses.is_dataclass(current):
            raise ConfigError(f"{key} is a section; set one of its keys, e.g. {head}.<key>=...")
        new = _coerce(value, _hints(type(cfg))[head], key)
    try:
        return dataclasses.replace(cfg, **{head: new})
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:  # the check may name another field than the one set
        said = str(e)
        raise ConfigError(said if said.startswith(f"{full} ") else
                          f"{said} (setting {full}={value!r})") from e


def apply_overrides(cfg: Config, overrides: list[str] | tuple[str, ...]) -> Config:
    """Applies "section.key=value" strings in order (later ones win)."""
    for item in overrides or ():
        key, eq, text = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"override {item!r} is not of the form section.key=value")
        path = key.strip()
        if path.startswith("config."):  # accept the ml_collections --config.x=y spelling too
            path = path[len("config."):]
        cfg = set_value(cfg, path, _parse_value(text.strip()))
    return cfg


# ---------------------------------------------------------------------------------- loading
def load_config(spec: str) -> Config:
    """A preset name, a Python file defining get_config(), or a saved config .json."""
    if spec in preset_names():
        return preset_config(spec)
    path = Path(spec)
    if not path.exists():
        raise ConfigError(f"config {spec!r} is neither a preset ({', '.join(preset_names())}) "
                          f"nor an existing file")
    if path.suffix == ".json":
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path}: not valid JSON ({e})") from e
        except RecursionError:
            raise ConfigError(f"{path}: JSON nested too deeply to be a configuration") from None
        return from_dict(Config, d, where=str(path))
    if path.suffix == ".py":
        try:
            spec_ = importlib.util.spec_from_file_location(f"_posebert_cfg_{path.stem}", path)
            mod = importlib.util.module_from_spec(spec_)
            spec_.loader.exec_module(mod)
            if not hasattr(mod, "get_config"):
                raise ConfigError(f"{path}: defines no get_config()")
            cfg = mod.get_config()
        except ConfigError as e:
            if str(e).startswith(str(path)):
                raise
            raise ConfigError(f"{path}: {e}") from e
        except RecursionError:  # the traceback (and the message) would be as deep
            raise ConfigError(f"{path}: get_config() recursed or nested too deeply "
                              f"(RecursionError)") from None
        except Exception as e:  # the user's code: report where it failed, not a traceback
            raise ConfigError(f"{path}{_where_in(path, e)}: {type(e).__name__}: {e}") from e
        if not isinstance(cfg, Config):
            raise ConfigError(f"{path}: get_config() returned {type(cfg).__name__}, not Config")
        return cfg
    raise ConfigError(f"{path}: a config file must be .py (with get_config()) or .json")


def _where_in(path: Path, e: BaseException) -> str:
    """':LINE' of the deepest frame of `e` in file `path` ('' when none)."""
    if isinstance(e, SyntaxError) and e.lineno:
        return f":{e.lineno}"
    lines = [fr.lineno for fr in traceback.extract_tb(e.__traceback__)
             if Path(fr.filename).resolve() == path.resolve()]
    return f":{lines[-1]}" if lines else ""


def save_config(cfg: Config, path: str | Path) -> None:
    """Writes the resolved config as JSON, atomically (a kill leaves the old file or the new)."""
    write_json(path, to_dict(cfg))
