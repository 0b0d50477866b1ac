"""Study files: loading one, naming its points, and the `--set` strings and commands of a point.

A study is a Python file (see `experiments/`) with
    BASE = "lafan"                       # a preset, a config .py or a saved config.json
    FIXED = {"train.steps": 1200}        # overrides of every point (not in the dir names)
    def get_sweep(): return [{"model.depth": 1}, ...]   # the points: override dicts
 or AXES = {"model.depth": [1, 2, 4, 8]}               # ... their product
and optionally `NAME` (default: the file's stem), `PAPER` ({row label: {column: number}}, the
paper's numbers shown next to ours), `label(point) -> str` (row labels), `AXIS` (the key to plot),
`SEARCH` (an Optuna search space, see `posebert_jax.sweeps.search`) and `OBJECTIVE` (a result key
to minimise).
"""
from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import itertools
import re
import shlex
import traceback
from pathlib import Path
from typing import Any, Callable

_SAFE = re.compile(r"^[A-Za-z0-9._+\-]*$")
_MAX_NAME = 80


class StudyError(ValueError):
    """A study file that cannot be used."""


# ------------------------------------------------------------------------------- naming
def _parse_value(text: str) -> Any:
    """TEXT as `--set key=TEXT` reads it. Imported on use: building the CLI's parser imports this
    module, and the config loader pulls in numpy."""
    from posebert_jax.config.loading import _parse_value as parse
    return parse(text)


def _value_text(v: Any) -> str:
    return str(v) if not isinstance(v, float) else repr(v)


def _canonical(overrides: dict) -> str:
    # repr, not JSON: (1, 2) and [1, 2], or 1 and True, are different points
    return repr(sorted(overrides.items()))


def point_name(overrides: dict) -> str:
    """A work-dir name for a point: readable, stable, unique and filesystem-safe.

    `{"model.depth": 2, "mask.noise": False}` -> "mask.noise=False,model.depth=2" (keys sorted,
    so the order of the dict does not matter); {} -> "base". The readable form is used only when
    it parses back to exactly these overrides (each value is what `--set key=TEXT` reads) and
    is at most 80 characters of [A-Za-z0-9._+-=,]; otherwise it is cut and followed by "@" and
    a hash of the overrides, so two different points never share a name.
    """
    if not overrides:
        return "base"
    parts, exact = [], True
    for k, v in sorted(overrides.items()):
        text = _value_text(v)
        ok_key = bool(_SAFE.match(k)) and k != ""
        ok_val = bool(_SAFE.match(text)) and text != ""
        if not (ok_key and ok_val):
            exact = False
        else:
            parsed = _parse_value(text)
            if type(parsed) is not type(v) or parsed != v:
                exact = False
        parts.append(f"{re.sub(r'[^A-Za-z0-9._+-]', '_', k)}={re.sub(r'[^A-Za-z0-9._+-]', '_', text)}")
    name = ",".join(parts)
    if exact and len(name) <= _MAX_NAME:
        return name
    digest = hashlib.sha1(_canonical(overrides).encode()).hexdigest()[:10]
    return f"{name[:_MAX_NAME - 11]}@{digest}"


def override_strings(overrides: dict) -> list[str]:
    """["key=VALUE", ...] for `--set` / `apply_overrides` (strings quoted, so they parse back)."""
    return [f"{k}={_set_text(v)}" for k, v in overrides.items()]


def _set_text(v: Any) -> str:
    """The shortest text that `--set` parses back to exactly `v` (bare words stay bare)."""
    text = _value_text(v)
    parsed = _parse_value(text)
    return text if type(parsed) is type(v) and parsed == v and " " not in text else repr(v)


def default_label(point: dict) -> str:
    if not point:
        return "base"
    return ", ".join(f"{k.rsplit('.', 1)[-1]}={_value_text(v)}" for k, v in point.items())


# -------------------------------------------------------------------------------- studies
@dataclasses.dataclass
class Study:
    """One study file, loaded: the base config, the fixed overrides and the points."""
    name: str
    path: Path
    base: str
    fixed: dict
    points: list[dict]
    doc: str = ""
    paper: dict = dataclasses.field(default_factory=dict)
    axis: str | None = None
    label_fn: Callable[[dict], str] = default_label
    search: dict | None = None
    objective: str = "best_val_loss"
    split: str = "val"             # the split its points are scored on (SPLIT; never the test
                                   # split unless a study says so: choices are made on validation)

    def label(self, point: dict) -> str:
        return self.label_fn(point)

    def swept_axis(self) -> str | None:
        """The plotted key: `AXIS`, else the one key whose value varies across points."""
        if self.axis:
            return self.axis
        keys = {k for p in self.points for k in p}
        varying = [k for k in sorted(keys) if len({repr(p.get(k)) for p in self.points}) > 1]
        return varying[0] if len(varying) == 1 else None


def _line_in(path: Path, e: BaseException) -> str:
    """':LINE' of the deepest frame of `e` in the study file `path` ('' when none)."""
    if (isinstance(e, SyntaxError) and e.lineno and e.filename
            and Path(e.filename).resolve() == path.resolve()):
        return f":{e.lineno}"
    lines = [fr.lineno for fr in traceback.extract_tb(e.__traceback__)
             if Path(fr.filename).resolve() == path.resolve()]
    return f":{lines[-1]}" if lines else ""


def _split_of(path: Path, mod) -> str:
    split = getattr(mod, "SPLIT", "val")
    if not isinstance(split, str) or not split:
        raise StudyError(f"{path}: SPLIT must be a split name such as 'val', got {split!r}")
    return split


def load_study(path: str | Path) -> Study:
    """Imports a study file (see the module docstring); a malformed one is a StudyError."""
    path = Path(path)
    if not path.is_file() or path.suffix != ".py":
        raise StudyError(f"{path}: a study is an existing .py file (see experiments/)")
    spec = importlib.util.spec_from_file_location(f"_posebert_study_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(mod)
    except Exception as e:  # a broken study file: say which one
        raise StudyError(f"{path}{_line_in(path, e)}: cannot import the study "
                         f"({type(e).__name__}: {e})") from e
    if hasattr(mod, "get_sweep"):
        try:
            points = mod.get_sweep()
        except Exception as e:  # the study's own code: where it failed, not a traceback
            raise StudyError(f"{path}{_line_in(path, e)}: get_sweep() failed "
                             f"({type(e).__name__}: {e})") from e
    elif hasattr(mod, "AXES"):
        axes = dict(mod.AXES)
        points = [dict(zip(axes, vals)) for vals in itertools.product(*axes.values())]
    elif hasattr(mod, "SEARCH"):
        points = []
    else:
        raise StudyError(f"{path}: defines neither get_sweep(), AXES nor SEARCH")
    if not isinstance(points, (list, tuple)) or not all(isinstance(p, dict) for p in points):
        raise StudyError(f"{path}: get_sweep() must return a list of override dicts")
    names = [point_name(p) for p in points]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise StudyError(f"{path}: points repeated: {dup}")
    fixed = dict(getattr(mod, "FIXED", {}))
    return Study(name=getattr(mod, "NAME", path.stem), path=path, base=getattr(mod, "BASE", "lafan"),
                 fixed=fixed, points=[dict(p) for p in points], doc=(mod.__doc__ or "").strip(),
                 paper=dict(getattr(mod, "PAPER", {})), axis=getattr(mod, "AXIS", None),
                 label_fn=getattr(mod, "label", default_label),
                 search=getattr(mod, "SEARCH", None),
                 objective=getattr(mod, "OBJECTIVE", "best_val_loss"),
                 split=_split_of(path, mod))


def point_overrides(study: Study, point: dict, extra: list[str] = ()) -> list[str]:
    """The `--set` strings of one point: FIXED, then the command line's, then the point's."""
    return [*override_strings(study.fixed), *extra, *override_strings(point)]


def check_points(study: Study, extra: list[str] = ()) -> None:
    """Resolves every point's config now, so a typo fails before hours of training."""
    from posebert_jax.config.loading import apply_overrides, load_config
    base = load_config(study.base)
    for p in study.points:
        apply_overrides(base, point_overrides(study, p, extra))


def train_command(study: Study, point: dict, workdir: Path, extra: list[str] = ()) -> str:
    """One `posebert-jax train ...` command line for a point (for any cluster scheduler)."""
    args = ["posebert-jax", "train", "--config", study.base, "--workdir", str(workdir),
            "--no-progress"]
    sets = point_overrides(study, point, extra)
    if sets:
        args += ["--set", *sets]
    return shlex.join(args)
