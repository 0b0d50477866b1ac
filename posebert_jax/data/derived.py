"""The model fields that come from the data store, not from the user
(`config.sections.DERIVED_FIELDS`): input and output sizes (`model.input_dim`,
`model.num_joints`) and the starting mean pose (`model.mean_pose`).

A config cannot say whether a size was set on purpose, so a size counts as unset when it equals
the PoseBERTConfig() default or the value of the preset the config is named after (`Config.name`):
presets carry sizes for their own store, and the tiny preset runs on any store. Any other value
must be the store's (a saved config.json holds the store's sizes, so it reloads on the same store);
a size set by hand that disagrees with the store is a ConfigError naming the store and the field.
"""
from __future__ import annotations

import dataclasses

from posebert_jax.config.errors import ConfigError
from posebert_jax.config.memory import check_fits_memory
from posebert_jax.config.presets import get_config as preset_config
from posebert_jax.config.presets import names as preset_names
from posebert_jax.config.sections import Config, PoseBERTConfig
from posebert_jax.data.pipeline import input_dim, mean_pose_from_store
from posebert_jax.data.store import MotionStore


def _unset_values(cfg: Config, field: str) -> set:
    """The values of `field` that say nothing: the dataclass default and the named preset's."""
    values = {getattr(PoseBERTConfig(), field)}
    if cfg.name in preset_names():
        values.add(getattr(preset_config(cfg.name).model, field))
    return values


def _training_splits(cfg: Config) -> tuple[str, ...]:
    """The splits a run reads: its training split(s) and its validation split."""
    train = cfg.data.train_split
    return (*((train,) if isinstance(train, str) else tuple(train)), cfg.train.eval_split)


def resolve_model_config(cfg: Config, store: MotionStore) -> PoseBERTConfig:
    """`cfg.model` with its data-dependent fields filled from `store`: input/output sizes and the
    mean pose (a given mean pose of the right size is kept). Refuses (ConfigError) a model whose
    training state cannot fit this machine's memory, and (StoreError) a store whose training or
    validation frames are not finite, naming the sequence and frame."""
    J = store.skeleton.num_joints
    derived = {"num_joints": (J, "the joints of its skeleton"),
               "input_dim": (input_dim(cfg.data, num_joints=J),
                             f"representation {cfg.data.representation!r} of {J} joints")}
    for field, (want, why) in derived.items():
        got = getattr(cfg.model, field)
        if got != want and got not in _unset_values(cfg, field):
            raise ConfigError(f"model.{field} is derived from the store {store.path}: {want} "
                              f"({why}); leave it unset, got {got!r}")
    mean = cfg.model.mean_pose
    if mean is not None and len(mean) != 6 * J:
        raise ConfigError(f"model.mean_pose must have 6*{J} = {6 * J} entries for the {J} joints "
                          f"of the store {store.path} (or be None, the store's mean pose), got "
                          f"{len(mean)}")
    m = dataclasses.replace(cfg.model, input_dim=derived["input_dim"][0], num_joints=J)
    check_fits_memory(m)  # before anything is allocated
    store.check_finite(_training_splits(cfg))  # before any statistic of the frames
    if m.mean_pose is None:  # the start (init_from="mean") or the no-visible-frame fallback
        m = dataclasses.replace(m, mean_pose=mean_pose_from_store(store, cfg.data))
    return m
