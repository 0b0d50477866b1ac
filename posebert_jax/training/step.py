"""The pure train step and its parts: the loss, the optimizer, one step of training.

    params, opt_state, metrics = train_step(graphdef, tx, loss, params, opt_state, batch, step,
                                            base_key)

Every function here is a pure function of its arguments: the model's graph (`nnx.split`) is
merged with the parameters inside the step, so params and optimizer state are plain pytrees
(what Orbax saves, what `jax.vmap` stacks for K runs, what a mesh shards). The lone runner jits
`train_step` with its graph, optimizer, loss settings and key bound (`Trainer.train_step`); the
vmapped runner (`multirun`) vmaps the same function with a per-member key, learning-rate scale
and loss weights. The dropout key of step s is `fold_in(base_key, s)`, so a resumed run draws
exactly the keys it would have drawn.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import nnx

from posebert_jax.config.sections import Config


def pose_loss(out: dict, batch: dict, *, masked_weight: float = 1.0,
              translation_weight: float = 1.0, position_weight: float = 0.0,
              joint_positions=None) -> tuple[jax.Array, dict]:
    """Paper loss: sum over frames of ||R - R_gt||^2 (+ ||gamma - gamma_gt||^2), mean over batch.

    Frames of padding (valid = 0) weigh nothing; masked frames weigh `masked_weight`.
    With `position_weight` > 0, adds that times the sum over frames of sum_j ||p_j - p_j,gt||^2
    (metres^2) of the joint positions `joint_positions(rotmats)` (forward kinematics, root at the
    origin): the rotation loss weighs every joint alike, while MPJPE is dominated by the root and
    the joints near it, whose rotation errors move everything below them.
    """
    valid = batch["valid"]
    w = valid * (1.0 + (masked_weight - 1.0) * (1.0 - batch["mask"]))            # (B, T)
    sq = jnp.sum((out["rotmats"] - batch["target_rotmats"]) ** 2, axis=(-3, -2, -1))  # (B, T)
    pose = jnp.mean(jnp.sum(w * sq, axis=-1))
    metrics = {"loss_pose": pose}
    total = pose
    if position_weight:
        if joint_positions is None:
            raise ValueError("train.position_weight > 0 needs the skeleton for forward kinematics")
        psq = jnp.sum((joint_positions(out["rotmats"]) - joint_positions(batch["target_rotmats"])) ** 2,
                      axis=(-2, -1))
        positions = jnp.mean(jnp.sum(w * psq, axis=-1))
        metrics["loss_positions"] = positions
        total = total + position_weight * positions
    if "transl_params" in out and "target_transl" in batch:
        tsq = jnp.sum((out["transl_params"] - batch["target_transl"]) ** 2, axis=-1)
        transl = jnp.mean(jnp.sum(w * tsq, axis=-1))
        metrics["loss_transl"] = transl
        total = total + translation_weight * transl
    metrics["loss"] = total
    return total, metrics


@dataclasses.dataclass(frozen=True)
class LossSettings:
    """The settings of `pose_loss`. The two weights may be traced arrays (one per vmapped
    member); `position_weight` must be a Python number (it decides whether FK runs at all)."""

    masked_weight: Any = 1.0
    translation_weight: Any = 1.0
    position_weight: float = 0.0
    joint_positions: Callable | None = None  # rotmats -> joint positions, root at the origin

    @classmethod
    def from_config(cls, cfg: Config, joint_positions: Callable | None = None) -> "LossSettings":
        t = cfg.train
        return cls(t.masked_weight, t.translation_weight, t.position_weight, joint_positions)

    def __call__(self, out: dict, batch: dict) -> tuple[jax.Array, dict]:
        return pose_loss(out, batch, masked_weight=self.masked_weight,
                         translation_weight=self.translation_weight,
                         position_weight=self.position_weight,
                         joint_positions=self.joint_positions)


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    o = cfg.optim
    if o.schedule == "cosine":
        lr = optax.warmup_cosine_decay_schedule(
            init_value=0.0 if o.warmup_steps else o.lr, peak_value=o.lr,
            warmup_steps=o.warmup_steps,
            decay_steps=max(o.decay_steps or cfg.train.steps, o.warmup_steps + 1),
            end_value=o.lr * o.final_lr_ratio)
    elif o.schedule == "constant":
        lr = (optax.linear_schedule(0.0, o.lr, o.warmup_steps) if o.warmup_steps else o.lr)
        if o.warmup_steps:
            lr = optax.join_schedules([lr, optax.constant_schedule(o.lr)], [o.warmup_steps])
    adam = (optax.adamw(lr, b1=o.b1, b2=o.b2, weight_decay=o.weight_decay) if o.weight_decay
            else optax.adam(lr, b1=o.b1, b2=o.b2))
    return optax.chain(optax.clip_by_global_norm(o.clip_norm), adam) if o.clip_norm else adam


@dataclasses.dataclass
class TrainState:
    params: Any
    opt_state: Any
    step: int


def _model_mask(batch: dict):
    """What the model sees: frames that are both unmasked and real (not padding)."""
    return batch["mask"] * batch["valid"]


def train_step(graphdef: nnx.GraphDef, tx: optax.GradientTransformation, loss: LossSettings,
               params, opt_state, batch: dict, step, base_key) -> tuple[Any, Any, dict]:
    """One optimizer step on `batch`: (params, opt_state, metrics), metrics = the loss terms
    and the gradient's global norm. `step` is a scalar int array (dropout key
    `fold_in(base_key, step)`)."""
    key = jax.random.fold_in(base_key, step)

    def loss_fn(p):
        out = nnx.merge(graphdef, p)(batch["inputs"], _model_mask(batch), dropout_key=key)
        return loss(out, batch)

    (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    params = optax.apply_updates(params, updates)
    metrics["grad_norm"] = optax.tree.norm(grads)
    return params, opt_state, metrics


def eval_step(graphdef: nnx.GraphDef, loss: LossSettings, params, batch: dict) -> dict:
    """The loss terms on `batch`, without dropout."""
    out = nnx.merge(graphdef, params)(batch["inputs"], _model_mask(batch))
    return loss(out, batch)[1]


def predict(graphdef: nnx.GraphDef, params, inputs, mask) -> dict:
    """The model's outputs without the per-layer ones."""
    out = nnx.merge(graphdef, params)(inputs, mask)
    return {k: v for k, v in out.items() if not k.startswith("layers")}
