"""The optimizer against an independent NumPy Adam (issue 19, tests with teeth): several steps
with global-norm clipping active on some of them and a warm-up + cosine schedule, through
`make_optimizer` alone and through the jitted train step of a real model."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from train_fixtures import store_path, tiny_cfg  # noqa: F401

from posebert_jax.config.loading import apply_overrides, load_config
from posebert_jax.training.step import make_optimizer, pose_loss

EPS = 1e-8  # optax.adam's default, added to sqrt(v_hat)


def np_lr(t, o, steps):
    """The documented schedule: linear warm-up from 0, cosine decay to lr * final_lr_ratio at
    decay_steps (0: train.steps), constant after."""
    if o.schedule == "constant":
        return o.lr * min(t / o.warmup_steps, 1.0) if o.warmup_steps else o.lr
    if t < o.warmup_steps:
        return o.lr * t / o.warmup_steps
    horizon = max(o.decay_steps or steps, o.warmup_steps + 1)
    frac = min((t - o.warmup_steps) / (horizon - o.warmup_steps), 1.0)
    end = o.lr * o.final_lr_ratio
    return end + (o.lr - end) * 0.5 * (1 + np.cos(np.pi * frac))


class NumpyAdam:
    """Adam(W) with global-norm clipping, in float64, written from the paper's equations."""

    def __init__(self, params, o, steps, clip=True):
        self.o, self.steps, self.clip = o, steps, clip
        self.m = [np.zeros_like(p, np.float64) for p in params]
        self.v = [np.zeros_like(p, np.float64) for p in params]
        self.t = 0

    def step(self, params, grads):
        o = self.o
        g = [np.asarray(x, np.float64) for x in grads]
        norm = np.sqrt(sum(np.sum(x ** 2) for x in g))
        if self.clip and o.clip_norm and norm > o.clip_norm:
            g = [x * (o.clip_norm / norm) for x in g]
        lr = np_lr(self.t, o, self.steps)
        self.t += 1
        out = []
        for i, (p, x) in enumerate(zip(params, g)):
            self.m[i] = o.b1 * self.m[i] + (1 - o.b1) * x
            self.v[i] = o.b2 * self.v[i] + (1 - o.b2) * x ** 2
            mhat, vhat = self.m[i] / (1 - o.b1 ** self.t), self.v[i] / (1 - o.b2 ** self.t)
            u = mhat / (np.sqrt(vhat) + EPS) + o.weight_decay * np.asarray(p, np.float64)
            out.append(np.asarray(p, np.float64) - lr * u)
        return out, norm


SCHEDULE = ["optim.schedule='cosine'", "optim.warmup_steps=3", "optim.decay_steps=10",
            "optim.final_lr_ratio=0.1", "optim.clip_norm=1.0", "optim.lr=0.05", "train.steps=14"]


@pytest.mark.parametrize("extra", [[], ["optim.weight_decay=0.1"]], ids=["adam", "adamw"])
def test_make_optimizer_matches_numpy_adam_over_the_schedule(extra):
    cfg = apply_overrides(load_config("tiny"), SCHEDULE + extra)
    rng = np.random.default_rng(0)
    params = {"a": rng.normal(size=(5, 3)).astype(np.float32), "b": rng.normal(size=7).astype(np.float32)}
    # gradient norms from 0.03 to 30 (clip 1.0): clipped and unclipped steps, scale changes
    scales = [3.0, 0.1, 30.0, 0.03, 1.0, 10.0, 0.3, 5.0, 0.05, 2.0, 0.5, 20.0, 0.2, 1.5]
    grads = [{k: (s * rng.normal(size=v.shape) / np.sqrt(22)).astype(np.float32)
              for k, v in params.items()} for s in scales]
    tx = make_optimizer(cfg)
    p, state = jax.tree.map(jnp.asarray, params), tx.init(params)
    ref = NumpyAdam(jax.tree.leaves(params), cfg.optim, cfg.train.steps)
    plain = NumpyAdam(jax.tree.leaves(params), cfg.optim, cfg.train.steps, clip=False)
    r, q, clipped = jax.tree.leaves(params), jax.tree.leaves(params), 0
    for g in grads:
        u, state = tx.update(jax.tree.map(jnp.asarray, g), state, p)
        p = jax.tree.map(lambda a, b: a + b, p, u)
        r, norm = ref.step(r, jax.tree.leaves(g))
        q, _ = plain.step(q, jax.tree.leaves(g))
        clipped += norm > 1.0
        for a, b in zip(jax.tree.leaves(p), r):
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-5, atol=1e-6)
    assert 4 <= clipped <= 10  # both kinds of step were taken
    # The comparison can fail: without the clipping the same gradients land elsewhere.
    gap = max(np.abs(a - b).max() for a, b in zip(r, q))
    assert gap > 1e-3


def test_train_step_is_numpy_adam_on_the_model_gradients(store_path):  # noqa: F811
    """Five jitted steps of a real model == NumPy Adam fed the model's own gradients (jax.grad
    of the loss, without the optimizer), under clipping and the warm-up + cosine schedule."""
    from posebert_jax.data import pipeline as data_lib
    from posebert_jax.data.derived import resolve_model_config
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.train import Trainer, to_device
    cfg = tiny_cfg(store_path, "model.dropout=0.0", *SCHEDULE[:-1], "optim.clip_norm=100.0",
                   "optim.lr=0.01", "train.steps=6", "optim.decay_steps=4", "optim.warmup_steps=2")
    store = MotionStore.open(store_path)
    trainer = Trainer(cfg, resolve_model_config(cfg, store))
    it = iter(data_lib.make_train_dataset(cfg, store))
    batches = [to_device(next(it)) for _ in range(5)]
    state = trainer.init_state()
    params, opt = state.params, state.opt_state
    treedef = jax.tree.structure(params)
    ref_leaves = [np.asarray(x) for x in jax.tree.leaves(params)]
    ref = NumpyAdam(ref_leaves, cfg.optim, cfg.train.steps)
    plain, plain_leaves = NumpyAdam(ref_leaves, cfg.optim, cfg.train.steps, clip=False), ref_leaves

    @jax.jit
    def grads_of(p, batch):
        def loss(p):
            out = nnx.merge(trainer.graphdef, p)(batch["inputs"], batch["mask"] * batch["valid"])
            return pose_loss(out, batch, masked_weight=cfg.train.masked_weight,
                             translation_weight=cfg.train.translation_weight)[0]
        return jax.grad(loss)(p)
    norms = []
    for s, batch in enumerate(batches):
        g = grads_of(jax.tree.unflatten(treedef, [jnp.asarray(x, jnp.float32) for x in ref_leaves]),
                     batch)
        ref_leaves, norm = ref.step(ref_leaves, [np.asarray(x) for x in jax.tree.leaves(g)])
        plain_leaves, _ = plain.step(plain_leaves, [np.asarray(x) for x in jax.tree.leaves(g)])
        norms.append(norm)
        params, opt, m = trainer.train_step(params, opt, batch, jnp.asarray(s))
        assert float(m["grad_norm"]) == pytest.approx(norm, rel=1e-4)
        for a, b in zip(jax.tree.leaves(params), ref_leaves):
            # float32 gradients near 0, where Adam's m / sqrt(v) is sensitive: 0.1% of lr
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-4, atol=1e-5)
    assert min(norms) < 100 < max(norms)  # clipped and unclipped steps
    gap = max(np.abs(np.asarray(a) - b).max() for a, b in zip(jax.tree.leaves(params), plain_leaves))
    assert gap > 1e-3  # a step without the clipping would be caught
