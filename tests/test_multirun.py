"""K runs vmapped in one program: member k is the lone run of its config (seed, lr, loss weight,
noise), in its own work dir; groups that cannot share a program are refused."""
import json

import jax
import numpy as np
import pytest
from motion_fixtures import write_tiny_store

from posebert_jax.training import multirun
from posebert_jax.config.loading import apply_overrides, load_config
from posebert_jax.training.train import load_trained, read_metrics, train_and_evaluate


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


def test_members_that_draw_alike_share_one_vmapped_batch_function(store_path, tmp_path):
    """Members differing only in seed and lr build their batches with one vmapped device-feed
    function (`draw_signature` equal); each still equals its lone run."""
    cfgs = [_cfg(store_path, ["train.seed=3"]), _cfg(store_path, ["train.seed=4", "optim.lr=0.002"])]
    from posebert_jax.training.device_batches import DeviceFeed
    feeds = [DeviceFeed.for_config(c, str(store_path)) for c in cfgs]
    assert feeds[0].draw_signature() == feeds[1].draw_signature()
    multirun.train_vmapped(cfgs, [tmp_path / "v0", tmp_path / "v1"], progress=False)
    for k, cfg in enumerate(cfgs):
        alone = train_and_evaluate(cfg, tmp_path / f"a{k}", progress=False)
        _, vp, _ = load_trained(tmp_path / f"v{k}", best=False)
        for a, b in zip(jax.tree.leaves(alone["last_params"]), jax.tree.leaves(vp)):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-4, atol=2e-6)


def test_chained_and_one_vmap_programs_take_the_lone_steps(store_path):
    """make_vmapped_step with all K members in one vmap, and as chains of width 2 (2 + 1 members),
    match each member's lone jitted train step, fed the same batches, for 3 steps."""
    import dataclasses

    from posebert_jax.data import pipeline as data_lib
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.train import Trainer, to_device
    from posebert_jax.data.derived import resolve_model_config
    store = MotionStore.open(store_path)
    cfgs = [_cfg(store_path, m) for m in MEMBERS]
    mc = resolve_model_config(cfgs[0], store)
    cfgs = [dataclasses.replace(c, model=mc) for c in cfgs]
    trainers = [Trainer(c, mc, store.skeleton) for c in cfgs]
    iters = [iter(data_lib.make_train_dataset(c, store)) for c in cfgs]
    host = [[next(it) for it in iters] for _ in range(3)]        # [step][member]
    hp, keys = multirun.member_hparams(cfgs), jax.numpy.stack([t.base_key for t in trainers])
    lone = []
    for k, t in enumerate(trainers):
        st = t.init_state()
        p, o = st.params, st.opt_state
        for s in range(3):
            p, o, m = t.train_step(p, o, to_device(host[s][k]), jax.numpy.asarray(s))
        lone.append((p, m))
    finals = {}
    for width in (None, 2):
        step = multirun.make_vmapped_step(trainers[0], width)
        p = multirun.stack([t.init_params for t in trainers])
        o = multirun.stack([t.tx.init(t.init_params) for t in trainers])
        for s in range(3):
            p, o, m = step(p, o, multirun.stack_host_batches(host[s]), jax.numpy.asarray(s), keys, hp)
        finals[width] = p
        for k, (lp, lm) in enumerate(lone):
            for a, b in zip(jax.tree.leaves(lp), jax.tree.leaves(multirun.unstack(p, k))):
                np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=2e-4, atol=2e-6)
            np.testing.assert_allclose(float(m["loss"][k]), float(lm["loss"]), rtol=1e-4)
    for a, b in zip(jax.tree.leaves(finals[None]), jax.tree.leaves(finals[2])):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-7)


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
