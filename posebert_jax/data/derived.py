"""The model fields that come from the data store, not from the user: input and output sizes
(`model.input_dim`, `model.num_joints`) and the starting mean pose (`model.mean_pose`)."""
from __future__ import annotations

import dataclasses

from posebert_jax.config.sections import Config, PoseBERTConfig
from posebert_jax.data.pipeline import input_dim, mean_pose_from_store
from posebert_jax.data.store import MotionStore


def resolve_model_config(cfg: Config, store: MotionStore) -> PoseBERTConfig:
    """Fills the data-dependent model fields: input/output sizes and the mean pose."""
    J = store.skeleton.num_joints
    dim = input_dim(cfg.data, num_joints=J)
    m = dataclasses.replace(cfg.model, input_dim=dim, num_joints=J)
    if m.mean_pose is None:  # the start (init_from="mean") or the no-visible-frame fallback
        m = dataclasses.replace(m, mean_pose=mean_pose_from_store(store, cfg.data))
    return m
