"""The persistent compilation cache: shared safely by concurrent processes, off when asked, and
switched on by every compiling `posebert-jax` sub-command before anything runs."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

import posebert_jax.cli as cli
import posebert_jax.common.heap as heap
import posebert_jax.training.compile_cache as compile_cache

# One process: enable the cache, compile a small program, report its result and the cache's
# hit / miss events (JAX's own monitoring names).
CHILD = r"""
import json, sys
import jax, jax.numpy as jnp
from posebert_jax.training.compile_cache import enable_compile_cache
events = []
jax.monitoring.register_event_listener(lambda name, **kw: events.append(name))
folder = enable_compile_cache(min_compile_secs=0.0)

@jax.jit
def program(x):
    for _ in range(6):
        x = jnp.tanh(x @ x.T + 1.0) * 0.5
    return x.sum(axis=0)

out = program(jnp.arange(64 * 64, dtype=jnp.float32).reshape(64, 64) / 4096.0)
print(json.dumps({"folder": None if folder is None else str(folder),
                  "out": [float(v) for v in out],
                  "hits": events.count("/jax/compilation_cache/cache_hits"),
                  "misses": events.count("/jax/compilation_cache/cache_misses")}))
"""


def _env(**extra):
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("JAX_COMPILATION_CACHE") and not k.startswith("JAX_PERSISTENT_CACHE")
           and k != compile_cache.ENV}
    env.update(JAX_PLATFORMS="cpu", **extra)
    return env


def _start(env):
    return subprocess.Popen([sys.executable, "-c", CHILD], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _result(proc):
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_two_processes_compile_into_one_folder_then_a_third_hits(tmp_path):
    folder = tmp_path / "xla"
    env = _env(POSEBERT_JAX_COMPILE_CACHE=str(folder))
    first, second = _start(env), _start(env)  # at once: both may miss and write the same entry
    a, b = _result(first), _result(second)
    assert a["folder"] == b["folder"] == str(folder)
    assert a["out"] == b["out"]
    assert any(p.name.endswith("-cache") for p in folder.iterdir())
    c = _result(_start(env))
    assert c["hits"] >= 1 and c["misses"] == 0
    assert c["out"] == a["out"]


def test_off_leaves_the_folder_untouched(tmp_path):
    env = _env(POSEBERT_JAX_CACHE=str(tmp_path / "cache"), POSEBERT_JAX_COMPILE_CACHE="0")
    r = _result(_start(env))
    assert r["folder"] is None and r["hits"] == 0
    assert not (tmp_path / "cache").exists()


def test_default_folder_is_under_the_project_cache_dir(tmp_path):
    r = _result(_start(_env(POSEBERT_JAX_CACHE=str(tmp_path))))
    assert r["folder"] == str(tmp_path / "xla")
    assert any((tmp_path / "xla").iterdir())


def test_enabling_exports_the_cache_to_child_processes(tmp_path, monkeypatch):
    """Sweep workers are started by the runner with this environment: they share the cache."""
    for k in list(os.environ):
        if k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE")):
            monkeypatch.delenv(k)
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "xla"))
    import jax
    before = {n: getattr(jax.config, n) for n in ("jax_compilation_cache_dir",
                                             "jax_persistent_cache_min_compile_time_secs",
                                             "jax_persistent_cache_min_entry_size_bytes",
                                             "jax_compilation_cache_max_size")}
    try:
        assert compile_cache.enable_compile_cache() == tmp_path / "xla"
        code = ("import jax; c = jax.config; print(c.jax_compilation_cache_dir, "
                "c.jax_compilation_cache_max_size > 0)")
        out = subprocess.run([sys.executable, "-c", code], env={**os.environ}, text=True,
                             capture_output=True, check=True).stdout.split()
        assert out == [str(tmp_path / "xla"), "True"]
    finally:
        for name, value in before.items():
            jax.config.update(name, value)
            monkeypatch.delenv(name.upper(), raising=False)


def test_bad_size_limit_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "xla"))
    monkeypatch.setenv(compile_cache.MAX_GB_ENV, "lots")
    with pytest.raises(ValueError, match="POSEBERT_JAX_COMPILE_CACHE_MAX_GB"):
        compile_cache.enable_compile_cache()


ARGV = {"train": ["train", "--config", "tiny", "--workdir", "w"],
        "evaluate": ["evaluate", "--workdir", "w"],
        "refine": ["refine", "--model", "m", "--input", "i.npz", "--out", "o.npz"],
        "demo": ["demo"], "sweep": ["sweep", "s.py"], "export": ["export", "w", "--out", "o.npz"],
        "data": ["data"], "info": ["info"], "bench": ["bench"],
        "prepare": ["prepare", "bvh", "x.bvh", "--out", "o"],
        "import_official": ["import-official", "f.pt", "--out", "o.npz"]}


@pytest.mark.parametrize("command", sorted(ARGV))
def test_main_sets_cache_and_heap_before_the_command_runs(command, monkeypatch):
    calls = []
    monkeypatch.setattr(compile_cache, "enable_compile_cache", lambda *a, **k: calls.append("cache"))
    monkeypatch.setattr(heap, "keep_freed_heap", lambda: calls.append("heap"))
    monkeypatch.setenv("POSEBERT_JAX_KEEP_HEAP", "0")  # what the sweep exports, kept unchanged
    seen = []
    monkeypatch.setattr(cli, f"cmd_{command}", lambda args: seen.append(list(calls)) or 0)
    assert cli.main(ARGV[command]) == 0
    expected = ((["heap"] if command in ("train", "demo", "sweep", "bench") else [])
                + (["cache"] if command not in ("prepare", "import_official") else []))
    assert seen == [expected]


def test_suite_runs_the_optimised_modules_on_optimised_programs_only(tmp_path):
    """tests/conftest.py in a small suite of its own: the OPTIMISED module runs first, compiles a
    shared jitted function with the optimisations on; a plain module then sees the flag off and
    that function's in-memory executables gone, and the next plain module the flag still off."""
    import shutil
    from pathlib import Path
    suite = tmp_path / "tests"
    suite.mkdir()
    shutil.copy(Path(__file__).parent / "conftest.py", suite / "conftest.py")
    (suite / "shared.py").write_text("import jax\ntwice = jax.jit(lambda x: 2 * x + 1)\n")
    plain = ("import jax, jax.numpy as jnp\nfrom shared import twice\n"
             "def test_plain():\n"
             "    assert jax.config.read('jax_disable_most_optimizations') is True\n"
             "    assert twice._cache_size() == 0\n"
             "    twice(jnp.ones(3))\n    assert twice._cache_size() == 1\n")
    (suite / "test_a.py").write_text(plain)
    (suite / "test_z.py").write_text(plain.replace("== 0", ">= 0").replace("== 1", ">= 1"))
    (suite / "test_layers.py").write_text(
        "import jax, jax.numpy as jnp\nfrom shared import twice\n"
        "def test_optimised():\n"
        "    assert jax.config.read('jax_disable_most_optimizations') is False\n"
        "    twice(jnp.ones(3))\n    assert twice._cache_size() == 1\n")
    r = subprocess.run([sys.executable, "-m", "pytest", "-n", "0",
                        "-o", "addopts=", "-v", str(suite)], cwd=tmp_path, env=_env(),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    order = [line.split("::")[0].rsplit("/", 1)[-1] for line in r.stdout.splitlines()
             if "PASSED" in line]
    assert order == ["test_layers.py", "test_a.py", "test_z.py"]
