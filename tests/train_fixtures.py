"""Shared by the training tests: the tiny config on a generated store, and one compiled
Trainer per config (compiling, not training, is what a tiny run costs)."""
from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from motion_fixtures import write_tiny_store

import posebert_jax.training.train as train_mod
from posebert_jax.config.loading import apply_overrides, load_config, to_dict


def tiny_cfg(store_path, *extra):
    return apply_overrides(load_config("tiny"), [f"data.store={store_path!r}", *extra])


def same_arrays(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y))
                                      for x, y in zip(la, lb))


TIMING_KEYS = ("steps_per_s", "loop_ms", "step_ms", "loop_over_step")


def rows(history):
    """Train / val rows without their timing ("run" rows describe each (re)start's devices)."""
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in history
            if r["kind"] in ("train", "val")]


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    return write_tiny_store(tmp_path_factory.mktemp("store") / "tiny")


@pytest.fixture(scope="module")
def trainer_cache():
    """A Trainer factory that compiles once per config, for monkeypatching train.Trainer."""
    cache, real = {}, train_mod.Trainer

    def make(cfg, model_cfg, skeleton=None):
        key = json.dumps(to_dict(cfg), sort_keys=True)
        if key not in cache:
            cache[key] = real(cfg, model_cfg, skeleton)
        return cache[key]
    return make


@pytest.fixture
def shared_trainer(trainer_cache, monkeypatch):
    monkeypatch.setattr(train_mod, "Trainer", trainer_cache)
