"""`PersistentJit`: the train step's traced program saved by one process and loaded by the
next (no tracing), with results bit-identical to the plain jit, params and optimizer state
still donated, and every failure a fallback to the plain jit."""
import json
import logging
import os
import subprocess
import sys
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from train_fixtures import store_path, tiny_cfg  # noqa: F401 (a fixture)

import posebert_jax.training.exported as exported_mod
from posebert_jax.data import pipeline as data_lib
from posebert_jax.data.derived import resolve_model_config
from posebert_jax.data.store import MotionStore
from posebert_jax.training.exported import PersistentJit
from posebert_jax.training.step import train_step
from posebert_jax.training.train import Trainer, to_device


@pytest.fixture(scope="module")
def setup(store_path):  # noqa: F811
    cfg = tiny_cfg(store_path)
    store = MotionStore.open(store_path)
    trainer = Trainer(cfg, resolve_model_config(cfg, store), store.skeleton)
    it = iter(data_lib.make_train_dataset(cfg, store, num_workers=0))
    return trainer, [to_device(next(it)) for _ in range(3)]


class Counted:
    """The step with a count of its traces (a Python call of the function is a trace)."""

    def __init__(self, trainer):
        self.traces = 0
        self.step = partial(train_step, trainer.graphdef, trainer.tx, trainer.loss,
                            base_key=trainer.base_key)

    def __call__(self, *args):
        self.traces += 1
        return self.step(*args)


def _steps(trainer, step_fn, batches):
    """Three steps from the initial state; the first step's inputs kept to check donation."""
    state = trainer.init_state()
    params, opt, metrics, first_inputs = state.params, state.opt_state, [], None
    for s, batch in enumerate(batches):
        inputs = (params, opt)
        params, opt, m = step_fn(params, opt, batch, jnp.asarray(s))
        first_inputs = first_inputs or inputs
        metrics.append(m)
    return (params, opt, metrics), first_inputs


def _equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    assert jax.tree.structure(a) == jax.tree.structure(b) and len(la) > 20
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _persistent(trainer, folder, static="tiny"):
    fn = Counted(trainer)
    return PersistentJit(fn, static=static, donate_argnums=(0, 1), name="train_step",
                         folder=folder), fn


@pytest.fixture(params=[True, False], ids=["optimised", "unoptimised"])
def xla_optimised(request):
    """Training runs optimised programs, the suite mostly unoptimised ones: equal under both
    (jit's in-memory caches do not key on the flag, hence the clears)."""
    before = jax.config.read("jax_disable_most_optimizations")
    jax.clear_caches()
    jax.config.update("jax_disable_most_optimizations", not request.param)
    yield request.param
    jax.clear_caches()
    jax.config.update("jax_disable_most_optimizations", before)


def test_saved_then_loaded_without_tracing_and_equal_to_plain_jit(setup, tmp_path,
                                                                  xla_optimised):
    trainer, batches = setup
    want, plain_inputs = _steps(trainer, trainer.train_step, batches)
    first, fn = _persistent(trainer, tmp_path / "exp")
    got, inputs = _steps(trainer, first, batches)
    assert list(first.sources.values()) == ["exported"] and fn.traces == 1
    _equal(got, want)
    # donated like the plain jit's: the first step's params and optimizer state are gone
    assert all(x.is_deleted() for x in jax.tree.leaves(inputs))
    assert all(x.is_deleted() for x in jax.tree.leaves(plain_inputs))
    assert len(list((tmp_path / "exp").glob("train_step-*.exported"))) == 1

    second, fn2 = _persistent(trainer, tmp_path / "exp")  # what the next process does
    again, inputs = _steps(trainer, second, batches)
    assert list(second.sources.values()) == ["loaded"] and fn2.traces == 0
    _equal(again, want)
    assert all(x.is_deleted() for x in jax.tree.leaves(inputs))


def test_the_entry_name_follows_config_shapes_and_source(setup, tmp_path, monkeypatch):
    trainer, batches = setup
    step, _ = _persistent(trainer, tmp_path, static="tiny")
    _steps(trainer, step, batches[:1])
    other, fn = _persistent(trainer, tmp_path, static="tiny, lr 1e-3")  # another config
    _steps(trainer, other, batches[:1])
    assert list(other.sources.values()) == ["exported"] and fn.traces == 1
    half = [{k: v[: v.shape[0] // 2] for k, v in b.items()} for b in batches[:1]]  # other shapes
    _steps(trainer, other, half)
    assert sorted(other.sources.values()) == ["exported", "exported"]
    monkeypatch.setattr(exported_mod, "_source_hash", lambda: "edited")  # an edited module
    edited, fn = _persistent(trainer, tmp_path, static="tiny")
    _steps(trainer, edited, batches[:1])
    assert list(edited.sources.values()) == ["exported"] and fn.traces == 1
    assert len(list(tmp_path.glob("*.exported"))) == 4


def test_a_damaged_entry_is_exported_again(setup, tmp_path, caplog):
    trainer, batches = setup
    want, _ = _steps(trainer, trainer.train_step, batches)
    step, _ = _persistent(trainer, tmp_path)
    _steps(trainer, step, batches)
    (entry,) = tmp_path.glob("*.exported")
    entry.write_bytes(entry.read_bytes()[:100])  # a torn or foreign file
    again, fn = _persistent(trainer, tmp_path)
    with caplog.at_level(logging.WARNING, logger=exported_mod.__name__):
        got, _ = _steps(trainer, again, batches)
    assert "unreadable persisted program" in caplog.text and str(entry) in caplog.text
    assert list(again.sources.values()) == ["exported"] and fn.traces == 1
    _equal(got, want)
    assert entry.stat().st_size > 1000


def test_a_program_export_refuses_falls_back_to_plain_jit(tmp_path, caplog):
    def with_callback(x, y):  # host callbacks cannot be serialised
        return jax.pure_callback(lambda v: np.asarray(v) * 2, jax.ShapeDtypeStruct(x.shape, x.dtype), x) + y
    step = PersistentJit(with_callback, static="cb", folder=tmp_path)
    x = jnp.arange(4.0)
    with caplog.at_level(logging.WARNING, logger=exported_mod.__name__):
        out = step(x, x)
    np.testing.assert_array_equal(np.asarray(out), 3 * np.arange(4.0))
    assert list(step.sources.values()) == ["jit"] and "tracing it as usual" in caplog.text
    assert not list(tmp_path.glob("*.exported"))
    np.testing.assert_array_equal(np.asarray(step(x, x)), 3 * np.arange(4.0))


def test_off_with_the_compilation_cache(tmp_path):
    """POSEBERT_JAX_COMPILE_CACHE=0: plain jit, nothing written; on: beside the XLA cache."""
    code = ("import json, jax, jax.numpy as jnp\n"
            "from posebert_jax.training.compile_cache import enable_compile_cache\n"
            "from posebert_jax.training.exported import PersistentJit, exported_dir\n"
            "enable_compile_cache()\n"
            "f = PersistentJit(lambda x: x * 2 + 1, static='f', donate_argnums=(0,), name='f')\n"
            "out = f(jnp.arange(3.0))\n"
            "print(json.dumps([str(exported_dir()), list(f.sources.values()), out.tolist()]))\n")
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE"))}
    env.update(JAX_PLATFORMS="cpu", POSEBERT_JAX_CACHE=str(tmp_path / "cache"))
    for value, folder, source in (("0", "None", "jit"),
                                  (str(tmp_path / "x"), str(tmp_path / "x-exported"),
                                   "exported")):
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env={**env, "POSEBERT_JAX_COMPILE_CACHE": value}, timeout=120)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout.splitlines()[-1]) == [folder, [source], [1.0, 3.0, 5.0]]
    assert not (tmp_path / "cache").exists()
    assert len(list((tmp_path / "x-exported").glob("f-*.exported"))) == 1


def test_old_entries_are_pruned(tmp_path, monkeypatch):
    """Beyond MAX_ENTRIES the least recently used go (a load refreshes an entry's time)."""
    monkeypatch.setattr(exported_mod, "MAX_ENTRIES", 2)
    x = jnp.arange(3.0)
    made = []
    for k in range(4):
        before = set(tmp_path.glob("*.exported"))
        PersistentJit(lambda v: v + 1, static=f"config {k}", name="f", folder=tmp_path)(x)
        (new,) = set(tmp_path.glob("*.exported")) - before
        os.utime(new, (1000 + k, 1000 + k))
        made.append(new)
        if k == 1:  # the first one used again: now more recent than the second
            PersistentJit(lambda v: v + 1, static="config 0", name="f", folder=tmp_path)(x)
    assert set(tmp_path.glob("*.exported")) == {made[3], made[0]}


def test_persisted_values_are_kept_loaded_and_pruned_apart_from_programs(tmp_path, monkeypatch):
    """persisted_tree: computed once, then loaded (equal, as device arrays); beyond
    MAX_VALUE_ENTRIES the least recently used values go, and the prune never touches a program
    entry or any other file in the folder."""
    monkeypatch.setattr(exported_mod, "MAX_VALUE_ENTRIES", 2)
    PersistentJit(lambda v: v + 1, static="prog", name="f", folder=tmp_path)(jnp.arange(3.0))
    (program,) = tmp_path.glob("*.exported")
    other = tmp_path / "notes.values.txt"
    other.write_text("not ours")
    calls = []

    def compute(k):
        calls.append(k)
        return {"a": jnp.full((2,), float(k)), "b": (jnp.arange(k + 1),)}
    made = []
    for k in range(3):
        before = set(tmp_path.glob("*.values"))
        got = exported_mod.persisted_tree("v", k, lambda: compute(k), folder=tmp_path)
        (new,) = set(tmp_path.glob("*.values")) - before
        os.utime(new, (1000 + k, 1000 + k))
        made.append(new)
        again = exported_mod.persisted_tree("v", k, lambda: compute(k), folder=tmp_path)
        assert calls == list(range(k + 1))  # the second call loaded it
        assert jax.tree.structure(again) == jax.tree.structure(got)
        for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(got)):
            assert isinstance(a, jax.Array)
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        os.utime(new, (1000 + k, 1000 + k))  # the load refreshed it; keep the order by k
    assert set(tmp_path.glob("*.values")) == {made[1], made[2]}
    assert program.exists() and other.read_text() == "not ours"


def test_inside_a_trace_it_is_the_plain_jit(tmp_path, caplog):
    f = PersistentJit(lambda x: x * 2, static="f", name="f", folder=tmp_path)
    with caplog.at_level(logging.WARNING, logger=exported_mod.__name__):
        out = jax.jit(lambda x: f(x) + 1)(jnp.arange(3.0))
        vmapped = jax.vmap(f)(jnp.arange(6.0).reshape(2, 3))
    assert out.tolist() == [1.0, 3.0, 5.0] and vmapped.tolist() == [[0, 2, 4], [6, 8, 10]]
    assert set(f.sources.values()) <= {"jit"} and not caplog.text
    assert not list(tmp_path.glob("*.exported"))


def test_an_entry_that_does_not_fit_its_call_falls_back(tmp_path, caplog):
    """A loadable entry whose program does not take these arguments (a hash collision, a
    hand-copied file): the first call fails before running anything and the plain jit runs."""
    x = jnp.arange(4.0)
    PersistentJit(lambda a, b: a + b, static="two", name="f", folder=tmp_path)(x, x)
    (entry,) = tmp_path.glob("*.exported")
    one = PersistentJit(lambda a: a * 2, static="one", name="f", folder=tmp_path,
                        donate_argnums=(0,))
    key = (jax.tree.structure((x,)), exported_mod._signature([x]))
    entry.rename(tmp_path / f"f-{one._entry_hash(key)}.exported")
    with caplog.at_level(logging.WARNING, logger=exported_mod.__name__):
        out = one(jnp.arange(4.0))
    assert out.tolist() == [0.0, 2.0, 4.0, 6.0] and "tracing it as usual" in caplog.text
    assert list(one.sources.values()) == ["jit"]
    assert one(jnp.arange(4.0)).tolist() == [0.0, 2.0, 4.0, 6.0]
