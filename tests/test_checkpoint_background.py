"""Checkpoints written by a background thread (`ckpt.background`, issue 17's loop goal): `save`
returns before the folder is on disk, the folder written is the state at the time of the call
even when its buffers are donated right after, errors come back at the next save or `wait`,
nothing is written after an error, and the folders equal those of a synchronous save."""
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import posebert_jax.training.checkpoint as ckpt_mod
from posebert_jax.training.checkpoint import RunCheckpointer, verify


def _state(seed=0):
    rng = np.random.default_rng(seed)
    return {"params": {"w": jnp.asarray(rng.standard_normal((8, 4), dtype=np.float32)),
                       "b": jnp.asarray(rng.standard_normal(4, dtype=np.float32))},
            "step": jnp.asarray(seed, jnp.int32)}


def _save(ck, step, state, best=False):
    return ck.save(step, state, run={"loop": {"step": step}}, config={"name": "t"}, best=best)


def _same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_save_returns_before_the_write_and_wait_lands_it(tmp_path, monkeypatch):
    release, started = threading.Event(), threading.Event()
    real = ckpt_mod._write_state

    def slow(path, tree):
        started.set()
        assert release.wait(30)
        real(path, tree)
    monkeypatch.setattr(ckpt_mod, "_write_state", slow)
    ck = RunCheckpointer(tmp_path, background=True)
    state = _state(1)
    folder = _save(ck, 4, state)
    assert started.wait(30) and ck.pending() == 1
    assert not folder.exists()  # still being written: not under its step name yet
    release.set()
    ck.wait()
    verify(folder)
    assert ck.pending() == 0 and ck.steps() == [4]
    assert _same(ck.restore(state).state, state)


def test_the_folder_holds_the_state_of_the_call_even_when_its_buffers_are_donated(tmp_path,
                                                                                 monkeypatch):
    release = threading.Event()
    real = ckpt_mod._write_state
    monkeypatch.setattr(ckpt_mod, "_write_state", lambda p, t: (release.wait(30), real(p, t)))
    ck = RunCheckpointer(tmp_path, background=True)
    state = _state(2)
    expected = jax.tree.map(np.array, state)
    _save(ck, 4, state)
    step = jax.jit(lambda s: jax.tree.map(lambda x: x + 1, s), donate_argnums=0)
    state = step(state)  # the saved buffers are donated and overwritten
    release.set()
    ck.wait()
    assert _same(ck.restore(_state(0)).state, expected)


def test_background_and_synchronous_saves_write_the_same_checkpoint(tmp_path):
    state = _state(3)
    sync, bg = RunCheckpointer(tmp_path / "a"), RunCheckpointer(tmp_path / "b", background=True)
    for ck in (sync, bg):
        _save(ck, 4, state, best=True)
        _save(ck, 4, state)
        ck.prune(best_step=4)
    bg.wait()
    for best in (False, True):
        a, b = sync.restore(_state(0), best=best), bg.restore(_state(0), best=best)
        assert _same(a.state, b.state) and a.run == b.run and a.config == b.config


def test_an_error_comes_back_at_the_next_save_and_nothing_is_written_after_it(tmp_path,
                                                                            monkeypatch):
    ck = RunCheckpointer(tmp_path, keep=1, background=True)
    _save(ck, 4, _state(4))
    ck.wait()

    def full(path, tree):
        raise OSError(28, "No space left on device", str(path))
    monkeypatch.setattr(ckpt_mod, "_write_state", full)
    _save(ck, 8, _state(5))
    ck.prune(best_step=None)  # queued after the failing save: must not run
    with pytest.raises(OSError, match="No space left"):
        _save(ck, 12, _state(6))
    assert ck.steps() == [4]  # the failed save committed nothing, the prune did not run
    verify(ck.folder(4))
    monkeypatch.undo()
    _save(ck, 12, _state(6))  # the error was reported once; the writer goes on
    ck.wait()
    assert ck.steps() == [4, 12]


def test_wait_raises_a_queued_error_and_restore_waits_first(tmp_path, monkeypatch):
    ck = RunCheckpointer(tmp_path, background=True)
    monkeypatch.setattr(ckpt_mod, "_write_manifest", lambda folder, step: 1 / 0)
    _save(ck, 4, _state(7))
    with pytest.raises(ZeroDivisionError):
        ck.restore(_state(0))  # waits for the queued save, whose error comes first
    assert ck.steps() == []


def test_one_steps_writes_in_flight_at_most(tmp_path, monkeypatch):
    """A save of a later step waits for the one before: host copies do not pile up when saves
    take longer than the steps between them."""
    release = threading.Event()
    real = ckpt_mod._write_state
    monkeypatch.setattr(ckpt_mod, "_write_state", lambda p, t: (release.wait(30), real(p, t)))
    ck = RunCheckpointer(tmp_path, background=True)
    _save(ck, 4, _state(8), best=True)
    _save(ck, 4, _state(8))  # the same step: queued behind it without waiting
    assert ck.pending() == 2
    threading.Timer(0.2, release.set).start()
    _save(ck, 8, _state(9))  # waits until step 4's writes are done
    assert ck.steps() == [4] and ck.steps(best=True) == [4]
    ck.wait()
    assert ck.steps() == [4, 8]
