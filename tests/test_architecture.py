"""The package's floors (README, "Architecture"): every import, lazy ones included, goes to the
module's own floor or a lower one, and no data-side module imports JAX (checked on the source
with ast, and for real in a fresh interpreter)."""
import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "posebert_jax"
README = PKG.parent / "README.md"

# floor -> modules (names relative to posebert_jax; "x.*" = every module of package x). Lower
# floors may not import higher ones. A new module must be given a floor here AND in the README.
FLOORS = {
    "0 maths": ["np_rotations", "rotations", "kinematics", "skeleton"],
    "1 data side": ["motion", "bvh", "asf", "bvh_writer", "store", "sources", "sources.*",
                    "representations", "masking", "augment", "data", "synthetic_models",
                    "body_model_io"],
    "2 model": ["layers", "model", "bigru", "body_model"],
    "3 training": ["config", "configs", "configs.*", "workdir", "checkpoint", "parallel", "train"],
    "4 evaluation, export, sweeps": ["metrics", "baselines", "evaluate", "tasks", "reports",
                                     "refine", "streaming", "export", "numpy_forward", "official",
                                     "onnx_export", "torch_twin", "bench", "sweep", "multirun",
                                     "demo"],
    "5 CLI": ["cli"],
}
# Data-side modules allowed to run JAX: none (SMPL/MANO files are read by body_model_io in NumPy).
JAX_ON_THE_DATA_SIDE: set[str] = set()
JAX_PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax", "chex")


def package_modules() -> dict[str, Path]:
    out = {}
    for f in sorted(PKG.rglob("*.py")):
        name = ".".join(f.relative_to(PKG).with_suffix("").parts)
        name = name.removesuffix(".__init__") if name != "__init__" else ""
        if name:
            out[name] = f
    return out


def floor_of(module: str) -> str | None:
    for floor, names in FLOORS.items():
        for n in names:
            if module == n or (n.endswith(".*") and module.startswith(n[:-1])):
                return floor
    return None


def imports_of(path: Path) -> tuple[set[str], set[str]]:
    """(package modules, top-level external packages) imported anywhere in the file."""
    tree = ast.parse(path.read_text(), str(path))
    mods, ext = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
            if node.module == "posebert_jax":  # from posebert_jax import data as D
                names += [f"posebert_jax.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            if n == "posebert_jax":
                continue
            if n.startswith("posebert_jax."):
                mods.add(n[len("posebert_jax."):])
            else:
                ext.add(n.split(".")[0])
    return mods, ext


MODULES = package_modules()


def test_every_module_has_a_floor():
    missing = sorted(m for m in MODULES if floor_of(m) is None)
    assert not missing, (
        f"modules with no floor in tests/test_architecture.py FLOORS (and README 'Architecture'): "
        f"{missing}; add each to the floor whose modules it may import")


def test_imports_go_down_the_floors():
    order = list(FLOORS)
    bad = []
    for mod, path in MODULES.items():
        mine = floor_of(mod)
        if mine is None:
            continue  # reported by test_every_module_has_a_floor
        for dep in sorted(imports_of(path)[0]):
            theirs = floor_of(dep)
            if theirs is not None and order.index(theirs) > order.index(mine):
                bad.append(f"{mod} (floor {mine!r}) imports {dep} (floor {theirs!r})")
    assert not bad, "imports that go up a floor:\n  " + "\n  ".join(bad)


def _data_side() -> list[str]:
    return [m for m in MODULES if floor_of(m) == "1 data side" and m not in JAX_ON_THE_DATA_SIDE]


def test_data_side_imports_no_jax_in_its_source():
    jax_modules = {m for m, p in MODULES.items()
                   if any(e in JAX_PACKAGES for e in imports_of(p)[1])}
    bad = []
    for mod in _data_side():
        mods, ext = imports_of(MODULES[mod])
        bad += [f"{mod} imports {e}" for e in sorted(ext) if e in JAX_PACKAGES]
        bad += [f"{mod} imports {d}, which imports JAX" for d in sorted(mods)
                if d in jax_modules and d not in JAX_ON_THE_DATA_SIDE]
    assert not bad, "\n".join(bad)


def test_data_side_runs_without_jax_in_a_fresh_interpreter():
    mods = sorted(_data_side()) + ["np_rotations", "skeleton"]
    code = ("import importlib, sys\n"
            f"for m in {mods!r}:\n"
            "    importlib.import_module('posebert_jax.' + m)\n"
            "bad = sorted(k for k in sys.modules if k.split('.')[0] in "
            f"{JAX_PACKAGES!r})\n"
            "print(','.join(bad))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "", f"importing the data side loaded {res.stdout.strip()}"


def _readme_floors() -> dict[str, set[str]]:
    text = README.read_text()
    m = re.search(r"^## Architecture\n(.*?)(?=^## )", text, re.S | re.M)
    assert m, "README.md has no '## Architecture' section"
    floors = {}
    for line in m.group(1).splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2 and re.match(r"^\d ", cells[0]):
            floors[cells[0]] = set(re.findall(r"`([\w.*]+)`", cells[1]))
    return floors


def test_readme_architecture_matches_the_table():
    readme = _readme_floors()
    assert list(readme) == list(FLOORS), "README floors differ from FLOORS"
    for floor, names in FLOORS.items():
        assert readme[floor] == set(names), (
            f"README floor {floor!r} lists {sorted(readme[floor])}, FLOORS has {sorted(names)}")


@pytest.mark.parametrize("name", ["prepare", "mocap_io"])
def test_old_entry_points_are_gone(name):
    assert name not in MODULES  # one entry point per job: `posebert-jax prepare`
