"""K runs vmapped in one program: member k is the lone run of its config (seed, lr, loss weight,
noise), in its own work dir; groups that cannot share a program are refused."""
import json

import jax
import numpy as np
import pytest
from motion_fixtures import write_tiny_store

from posebert_jax import multirun
from posebert_jax.config import apply_overrides, load_config
from posebert_jax.train import load_trained, read_metrics, train_and_evaluate


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    return write_tiny_store(tmp_path_factory.mktemp("store") / "tiny")


COMMON = ["model.dropout=0.0", "train.steps=6", "train.eval_every=3", "train.log_every=2",
          "ckpt.every=3", "optim.schedule='cosine'", "optim.warmup_steps=2", "optim.decay_steps=6"]
MEMBERS = [["train.seed=0"],
           ["train.seed=1", "optim.lr=0.003", "mask.noise_std=0.1"],
           ["train.seed=2", "optim.lr=0.0005", "train.masked_weight=3.0", "mask.mask_upper=0.5"]]


def _cfg(store, extra):
    return apply_overrides(load_config("tiny"), [f"data.store={store!r}", *COMMON, *extra])


def test_member_k_matches_the_lone_run(store_path, tmp_path):
    cfgs = [_cfg(store_path, m) for m in MEMBERS]
    res = multirun.train_vmapped(cfgs, [tmp_path / f"v{k}" for k in range(3)], progress=False)
    assert [r["steps"] for r in res] == [6, 6, 6]
    finals = []
    for k, cfg in enumerate(cfgs):
        alone = train_and_evaluate(cfg, tmp_path / f"a{k}", progress=False)
        _, vp, _ = load_trained(tmp_path / f"v{k}", best=False)
        for a, b in zip(jax.tree.leaves(alone["last_params"]), jax.tree.leaves(vp)):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-4, atol=2e-6)
        lone = [r["loss"] for r in read_metrics(tmp_path / f"a{k}") if r["kind"] in ("train", "val")]
        mine = [r["loss"] for r in read_metrics(tmp_path / f"v{k}") if r["kind"] in ("train", "val")]
        np.testing.assert_allclose(mine, lone, rtol=1e-4)
        assert res[k]["best_step"] == alone["best_step"]
        finals.append(np.concatenate([np.ravel(x) for x in jax.tree.leaves(vp)]))
    # the members really are different runs
    assert not np.allclose(finals[0], finals[1]) and not np.allclose(finals[0], finals[2])
    assert json.loads((tmp_path / "v1" / "config.json").read_text())["optim"]["lr"] == 0.003


def test_a_vmapped_member_resumes_alone(store_path, tmp_path):
    cfgs = [_cfg(store_path, m + ["train.steps=3"]) for m in MEMBERS[:2]]
    multirun.train_vmapped(cfgs, [tmp_path / "v0", tmp_path / "v1"], progress=False)
    resumed = train_and_evaluate(_cfg(store_path, MEMBERS[1]), tmp_path / "v1", progress=False)
    alone = train_and_evaluate(_cfg(store_path, MEMBERS[1]), tmp_path / "a1", progress=False)
    for a, b in zip(jax.tree.leaves(alone["last_params"]), jax.tree.leaves(resumed["last_params"])):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-4, atol=2e-6)


def test_groups_that_cannot_share_a_program_are_refused(store_path):
    a = _cfg(store_path, [])
    with pytest.raises(multirun.MultiRunError, match="model.dim"):
        multirun.check_group([a, _cfg(store_path, ["model.dim=16"])])
    with pytest.raises(multirun.MultiRunError, match="train.batch_size"):
        multirun.check_group([a, _cfg(store_path, ["train.batch_size=2"])])
    multirun.check_group([a, _cfg(store_path, ["train.seed=5", "optim.lr=0.01", "mask.noise=False"])])
    assert multirun.group_key(a) == multirun.group_key(_cfg(store_path, ["augment.yaw=False"]))
