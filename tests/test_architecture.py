"""The package's floors (README, "Architecture"): one subpackage per floor; every import, lazy
ones included, goes to the module's own floor or a lower one; no import circle anywhere; no data-side
module imports JAX (checked on the source with ast, and for real in a fresh interpreter)."""
import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "posebert_jax"
README = PKG.parent / "README.md"

# Bottom to top: each floor is one subpackage of posebert_jax (the entry points are the top-level
# modules). A module may import its own floor and lower ones. A new subpackage must be given a
# floor here AND in the README's table.
FLOORS = ["common", "config", "maths", "formats", "data", "models", "training", "evaluation",
          "inference", "sweeps", "bench", "entry points"]
ENTRY_POINTS = {"cli", "demo"}
# Floors (and single modules) that run without JAX: the data side, so `prepare`, the readers and
# grain's worker processes never load it.
NO_JAX_FLOORS = {"common", "config", "formats", "data"}
NO_JAX_MODULES = {"maths", "maths.np_rotations", "maths.skeleton"}
JAX_PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax", "chex")
MAX_LINES = 600


def package_modules() -> dict[str, Path]:
    """'sub.module' (relative to posebert_jax; a package by its own name) -> file."""
    out = {}
    for f in sorted(PKG.rglob("*.py")):
        name = ".".join(f.relative_to(PKG).with_suffix("").parts)
        name = name.removesuffix(".__init__") if name != "__init__" else ""
        if name:
            out[name] = f
    return out


MODULES = package_modules()


def floor_of(module: str) -> str | None:
    if module in ENTRY_POINTS:
        return "entry points"
    head = module.split(".")[0]
    return head if head in FLOORS[:-1] else None


def _resolve(name: str) -> str | None:
    """posebert_jax.<name> -> the package module it loads (a name imported from a package may be
    a submodule or an attribute of the package)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def imports_of(path: Path) -> tuple[set[str], set[str]]:
    """(package modules, top-level external packages) imported anywhere in the file."""
    tree = ast.parse(path.read_text(), str(path))
    mods, ext = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            # from posebert_jax.data import pipeline: the submodule (not the package) when it is one
            subs = [f"{node.module}.{a.name}" for a in node.names]
            subs = [s for s in subs if s.removeprefix("posebert_jax.") in MODULES]
            names = subs if subs and len(subs) == len(node.names) else [node.module] + subs
        else:
            continue
        for n in names:
            if n == "posebert_jax":
                continue
            if n.startswith("posebert_jax."):
                dep = _resolve(n[len("posebert_jax."):])
                if dep:
                    mods.add(dep)
            else:
                ext.add(n.split(".")[0])
    return mods, ext


GRAPH = {m: imports_of(p)[0] - {m} for m, p in MODULES.items()}


def test_every_module_is_in_a_floor():
    top = sorted(m for m in MODULES if "." not in m and m not in ENTRY_POINTS
                 and m not in FLOORS)
    assert not top, (f"top-level modules outside the floors: {top}; put each in the subpackage of "
                     f"its floor (tests/test_architecture.py FLOORS, README 'Architecture')")
    missing = sorted(m for m in MODULES if floor_of(m) is None)
    assert not missing, f"modules with no floor: {missing}"


def test_imports_go_down_the_floors():
    bad = []
    for mod, deps in GRAPH.items():
        mine = FLOORS.index(floor_of(mod))
        for dep in sorted(deps):
            theirs = FLOORS.index(floor_of(dep))
            if theirs > mine:
                bad.append(f"{mod} (floor {FLOORS[mine]!r}) imports {dep} (floor {FLOORS[theirs]!r})")
    assert not bad, "imports that go up a floor:\n  " + "\n  ".join(bad)


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
            elif w not in index:
                index[w] = low[w] = counter[0]
                counter[0] += 1
                stack.append(w)
                on.add(w)
                work.append((w, iter(sorted(graph.get(w, ())))))
            elif w in on:
                low[v] = min(low[v], index[w])
    return out


def test_the_cycle_finder_finds_cycles():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert import_cycles(g) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    """Lazy imports (inside functions) included: a circle is a circle wherever the import sits."""
    cycles = import_cycles(GRAPH)
    assert not cycles, "import circles:\n  " + "\n  ".join(" <-> ".join(c) for c in cycles)


def test_no_module_over_the_size_limit():
    long = {m: n for m, p in MODULES.items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines (split them by concept): {long}"


def _no_jax(module: str) -> bool:
    return module.split(".")[0] in NO_JAX_FLOORS or module in NO_JAX_MODULES


def test_data_side_imports_no_jax_in_its_source():
    bad = []
    for mod in sorted(m for m in MODULES if _no_jax(m)):
        mods, ext = imports_of(MODULES[mod])
        bad += [f"{mod} imports {e}" for e in sorted(ext) if e in JAX_PACKAGES]
        bad += [f"{mod} imports {d}, which may import JAX" for d in sorted(mods) if not _no_jax(d)]
    assert not bad, "\n".join(bad)


def test_data_side_runs_without_jax_in_a_fresh_interpreter():
    mods = sorted(m for m in MODULES if _no_jax(m))
    code = ("import importlib, sys\n"
            f"for m in {mods!r}:\n"
            "    importlib.import_module('posebert_jax.' + m)\n"
            "bad = sorted(k for k in sys.modules if k.split('.')[0] in "
            f"{JAX_PACKAGES!r})\n"
            "print(','.join(bad))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "", f"importing the data side loaded {res.stdout.strip()[:200]}"


def _readme_floors() -> dict[str, tuple[str, set[str]]]:
    """README 'Architecture' table: package -> (floor number, modules listed)."""
    text = README.read_text()
    m = re.search(r"^## Architecture\n(.*?)(?=^## )", text, re.S | re.M)
    assert m, "README.md has no '## Architecture' section"
    floors = {}
    for line in m.group(1).splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and re.match(r"^\d+$", cells[0]):
            pkg = re.findall(r"`([\w.]+)/?`", cells[1])
            floors[pkg[0] if pkg else cells[1]] = (cells[0], set(re.findall(r"`([\w.]+)`", cells[2])))
    return floors


def test_readme_architecture_matches_the_packages():
    readme = _readme_floors()
    assert list(readme) == FLOORS[:-1] + ["posebert_jax"], (
        f"README floors {list(readme)} differ from FLOORS {FLOORS}")
    for i, floor in enumerate(FLOORS[:-1]):
        actual = {m.split(".", 1)[1] for m in MODULES if m.startswith(floor + ".")
                  and m.count(".") == 1}
        number, listed = readme[floor]
        assert number == str(i), f"README gives {floor} floor {number}, FLOORS {i}"
        assert listed == actual, (f"README lists {sorted(listed)} in {floor}/, the package holds "
                                  f"{sorted(actual)}")
    assert readme["posebert_jax"][1] == ENTRY_POINTS


@pytest.mark.parametrize("name", ["prepare", "mocap_io"])
def test_old_entry_points_are_gone(name):
    assert name not in MODULES  # one entry point per job: `posebert-jax prepare`
