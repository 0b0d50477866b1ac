"""One run's configuration: frozen dataclasses in sections, presets, `--set key=value` overrides.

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
import math
import traceback
import types
import typing
from pathlib import Path
from typing import Any

from posebert_jax.data.augment import AugmentConfig
from posebert_jax.config.presets import get_config as preset_config
from posebert_jax.config.presets import names as preset_names
from posebert_jax.data.pipeline import DataConfig
from posebert_jax.data.masking import MaskConfig
from posebert_jax.models.posebert import PoseBERTConfig


class ConfigError(ValueError):
    """A configuration, override or config file that cannot be used."""


def _check_positive(section, *names):
    for n in names:
        if getattr(section, n) <= 0:
            raise ValueError(f"{n} must be > 0, got {getattr(section, n)!r}")


def _check_non_negative(section, *names):
    for n in names:
        if getattr(section, n) < 0:
            raise ValueError(f"{n} must be >= 0, got {getattr(section, n)!r}")


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-3                # Adam learning rate (the paper's)
    b1: float = 0.9
    b2: float = 0.999
    weight_decay: float = 0.0       # > 0 switches Adam to AdamW
    schedule: str = "constant"      # "constant" | "cosine" (decays to lr * final_lr_ratio)
    warmup_steps: int = 0
    decay_steps: int = 0            # cosine horizon; 0 = train.steps
    final_lr_ratio: float = 0.05
    clip_norm: float | None = None  # global-norm gradient clipping; None = off

    def __post_init__(self):
        _check_positive(self, "lr")
        _check_non_negative(self, "warmup_steps", "decay_steps", "weight_decay")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"optim.schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if self.clip_norm is not None and self.clip_norm <= 0:
            raise ValueError(f"optim.clip_norm must be > 0 or None, got {self.clip_norm}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 2000
    batch_size: int = 32
    seed: int = 0                   # drives init, dropout and the data order
    masked_weight: float = 1.0      # loss weight of masked frames (visible frames weigh 1)
    translation_weight: float = 1.0
    position_weight: float = 0.0    # > 0 adds a joint-position loss (FK, metres^2); 0 = the paper
    log_every: int = 50
    eval_every: int = 250           # validation every N steps (0 = never)
    eval_split: str = "val"
    early_stop_patience: int = 0    # stop after this many evals without improvement (0 = never)
    time_limit_s: float = 0.0       # stop after this many seconds of training (0 = no limit)
    num_workers: int = 0            # grain worker processes for the data pipeline
    devices: int = 0                # data-parallel devices (0 = all of every process); see parallel.py
    precision: str = "fp32"         # "fp32" | "bf16" (bf16 matmuls, f32 master weights) | "auto"
                                    # (bf16 only with bf16 hardware and a probe that finds it faster)

    def __post_init__(self):
        _check_positive(self, "steps", "batch_size", "log_every")
        if self.precision not in ("fp32", "bf16", "auto"):
            raise ValueError(f"precision must be 'fp32', 'bf16' or 'auto', got {self.precision!r}")
        _check_non_negative(self, "eval_every", "early_stop_patience", "time_limit_s",
                            "num_workers", "position_weight", "translation_weight", "masked_weight",
                            "devices")


@dataclasses.dataclass(frozen=True)
class CkptConfig:
    every: int = 1000               # save every N steps (and always at the end)
    keep: int = 3                   # keep the last k
    keep_best: bool = True          # also keep the best by validation loss in best/
    resume: bool = True             # continue from the latest checkpoint in the work dir

    def __post_init__(self):
        _check_positive(self, "every", "keep")


@dataclasses.dataclass(frozen=True)
class Config:
    model: PoseBERTConfig = dataclasses.field(default_factory=PoseBERTConfig)  # smpl sizes
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    mask: MaskConfig = dataclasses.field(default_factory=MaskConfig)
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    ckpt: CkptConfig = dataclasses.field(default_factory=CkptConfig)
    name: str = "custom"

    def __post_init__(self):
        _check_finite(self, "")
        m = self.model
        if getattr(m, "pos_encoding", None) == "learned" and self.data.window > m.max_len:
            raise ValueError(f"data.window={self.data.window} is longer than model.max_len="
                             f"{m.max_len}, the rows of the learned positional encoding")


def _check_finite(node, where: str) -> None:
    """Every float of every section (tuples included) must be finite: an inf or NaN learning
    rate, weight or probability would train on garbage without a word."""
    if dataclasses.is_dataclass(node):
        for f in dataclasses.fields(node):
            _check_finite(getattr(node, f.name), f"{where}.{f.name}" if where else f.name)
    elif isinstance(node, (tuple, list)):
        for i, v in enumerate(node):
            _check_finite(v, f"{where}[{i}]")
    elif isinstance(node, float) and not math.isfinite(node):
        raise ValueError(f"{where} must be a finite number, got {node!r}")


# The registry is the configs/ package (one file per preset); this is its list at import time.
PRESETS = preset_names()


# ----------------------------------------------------------------------- dict <-> dataclass
def to_dict(cfg) -> dict:
    """JSON-ready nested dict (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=list))


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Checks and converts one value to the annotated type `tp` (or raises ConfigError)."""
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
                return _coerce(value, a, where)
            except ConfigError:
                pass
        raise ConfigError(f"{where}: {value!r} does not fit {tp}")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{where}: {value!r} is not one of {typing.get_args(tp)}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (tuple, list)):
            raise ConfigError(f"{where}: expected a sequence, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            return tuple(_coerce(v, a, where) for v, a in zip(value, args))
        inner = args[0] if args else Any
        seq = [_coerce(v, inner, where) for v in value]
        return tuple(seq) if origin is tuple else seq
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {value!r}")
        return from_dict(tp, value, where)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return int(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


def from_dict(cls, d: dict, where: str = "config"):
    """Builds dataclass `cls` from a nested dict; unknown keys are an error."""
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; valid keys: {sorted(names)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in d.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from e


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


def set_value(cfg, dotted: str, value: Any, where: str = "config"):
    """Returns a copy of the dataclass tree `cfg` with `dotted` (e.g. "optim.lr") set."""
    head, _, rest = dotted.partition(".")
    names = [f.name for f in dataclasses.fields(cfg)]
    if head not in names:
        raise ConfigError(f"unknown config key {where}.{head!s}; valid keys here: {names}")
    current = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"{where}.{head} is a value, not a section: cannot set {dotted!r}")
        new = set_value(current, rest, value, f"{where}.{head}")
    else:
        if dataclasses.is_dataclass(current):
            raise ConfigError(f"{where}.{head} is a section; set one of its keys, e.g. {head}.<key>=...")
        new = _coerce(value, _hints(type(cfg))[head], f"{where}.{head}")
    try:
        return dataclasses.replace(cfg, **{head: new})
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}.{dotted}={value!r}: {e}") from e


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
        return from_dict(Config, d, where=str(path))
    if path.suffix == ".py":
        try:
            spec_ = importlib.util.spec_from_file_location(f"_posebert_cfg_{path.stem}", path)
            mod = importlib.util.module_from_spec(spec_)
            spec_.loader.exec_module(mod)
            if not hasattr(mod, "get_config"):
                raise ConfigError(f"{path}: defines no get_config()")
            cfg = mod.get_config()
        except ConfigError:
            raise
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
    from posebert_jax.training.workdir import write_json
    write_json(path, to_dict(cfg))
