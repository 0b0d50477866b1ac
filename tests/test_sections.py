"""config/sections.py: every section validates in one style, its annotations are its type checks,
and every refusal reads 'section.field <problem>, got <value>'."""
import dataclasses
import typing

import numpy as np
import pytest

from posebert_jax.config.presets import model_preset
from posebert_jax.config.sections import (AXES, DERIVED_FIELDS, REPRESENTATIONS, AugmentConfig,
                                          CkptConfig, Config, DataConfig, MaskConfig, OptimConfig,
                                          PoseBERTConfig, TrainConfig)

SECTIONS = {"model": PoseBERTConfig, "data": DataConfig, "mask": MaskConfig,
            "augment": AugmentConfig, "optim": OptimConfig, "train": TrainConfig,
            "ckpt": CkptConfig}


def tiny(**kw):
    return model_preset("tiny", **kw)


@pytest.mark.parametrize("kw, match", [
    (dict(dim=0), r"model\.dim must be > 0, got 0$"),
    (dict(depth=-1), r"model\.depth must be > 0, got -1$"),
    (dict(dropout=1.0), r"model\.dropout must be in \[0, 1\), got 1\.0$"),
    (dict(pos_encoding="rope"), r"model\.pos_encoding must be one of \('learned', 'sine', 'none'\), got 'rope'$"),
    (dict(init_from="zeros"), r"model\.init_from must be one of \('mean', 'input'\), got 'zeros'$"),
    (dict(init_from="input", input_dim=10), r"model\.input_dim must be >= 6\*num_joints=24 .*, got 10$"),
    (dict(mean_pose=(1.0,) * 5), r"model\.mean_pose must have 24 entries, got 5$"),
    (dict(mean_pose=(float("nan"),) * 24), r"model\.mean_pose must be finite, got nan at entry 0$"),
    (dict(mean_pose="abc"), r"model\.mean_pose must be a sequence of numbers, got str$"),
    (dict(dtype="int8"), r"model\.dtype must be one of \('float32', 'bfloat16', 'float16'\), got 'int8'$"),
    (dict(num_heads=2.5), r"model\.num_heads must be an integer, got 2\.5$"),
    (dict(share_regressor="yes"), r"model\.share_regressor must be true or false, got 'yes'$"),
    (dict(visible_gate=1), r"model\.visible_gate must be true or false, got 1$"),
    (dict(mean_transl=(0.0, 1.0)), r"model\.mean_transl must have 3 entries, got 2$"),
    (dict(pos_encoding="sine", dim=33), r"model\.dim must be even for pos_encoding='sine', got 33$"),
    (dict(start_filter=4), r"model\.start_filter must be 0 or an odd number of taps, got 4$"),
    (dict(extrapolate="0.5"), r"model\.extrapolate must be a finite number, got '0\.5'$"),
    (dict(extrapolate=0.5), r"model\.extrapolate .*needs init_from='input', got init_from='mean'$"),
    (dict(visible_gate=True), r"model\.visible_gate .*needs init_from='input', got init_from='mean'$"),
    (dict(arch="lstm"), r"model\.arch must be one of \('posebert', 'bigru'\), got 'lstm'$"),
])
def test_config_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        tiny(**kw)


@pytest.mark.parametrize("cls, kw, match", [
    (DataConfig, dict(representation="quaternions"), r"data\.representation must be one of \('rotations', 'keypoints3d', 'keypoints3d\+2d'\)"),
    (DataConfig, dict(window=0), r"data\.window must be > 0, got 0$"),
    (DataConfig, dict(stride=0), r"data\.stride must be > 0, got 0$"),
    (DataConfig, dict(frame_step=0), r"data\.frame_step must be > 0, got 0$"),
    (DataConfig, dict(camera="yes"), r"data\.camera must be true or false or None, got 'yes'$"),
    (DataConfig, dict(focal=float("inf")), r"data\.focal must be a finite number, got inf$"),
    (MaskConfig, dict(mask_lower=0.5, mask_upper=0.2), r"mask\.mask_lower must be <= mask\.mask_upper=0\.2, got 0\.5$"),
    (MaskConfig, dict(mask_upper=1.5), r"mask\.mask_upper must be in \[0, 1\], got 1\.5$"),
    (MaskConfig, dict(transition_min=0), r"mask\.transition_min must be > 0, got 0$"),
    (MaskConfig, dict(transition_context=0), r"mask\.transition_context must be > 0, got 0$"),
    (MaskConfig, dict(transition_min=9, transition_max=8), r"mask\.transition_min must be <= mask\.transition_max=8, got 9$"),
    (MaskConfig, dict(block_min=0), r"mask\.block_min must be > 0, got 0$"),
    (MaskConfig, dict(block_min=9, block_max=8), r"mask\.block_min must be <= mask\.block_max=8, got 9$"),
    (MaskConfig, dict(tail_prob=1.5), r"mask\.tail_prob must be in \[0, 1\], got 1\.5$"),
    (MaskConfig, dict(noise_std=-0.1), r"mask\.noise_std must be >= 0, got -0\.1$"),
    (MaskConfig, dict(noise_std=0.05, noise_std_min=0.1), r"mask\.noise_std_min must be <= mask\.noise_std=0\.05, got 0\.1$"),
    (AugmentConfig, dict(up_axis="w"), r"augment\.up_axis must be one of \('x', 'y', 'z'\) or None, got 'w'$"),
    (AugmentConfig, dict(speed_min=0.0), r"augment\.speed_min must be > 0, got 0\.0$"),
    (AugmentConfig, dict(speed_min=3.0), r"augment\.speed_min must be <= augment\.speed_max=2\.0, got 3\.0$"),
    (AugmentConfig, dict(min_depth=3.0), r"augment\.min_depth must be <= augment\.depth_min=2\.0, got 3\.0$"),
    (AugmentConfig, dict(depth_max=1.0), r"augment\.depth_min must be <= augment\.depth_max=1\.0, got 2\.0$"),
    (AugmentConfig, dict(mirror_prob=-0.1), r"augment\.mirror_prob must be in \[0, 1\], got -0\.1$"),
    (OptimConfig, dict(lr=0.0), r"optim\.lr must be > 0, got 0\.0$"),
    (OptimConfig, dict(lr=float("nan")), r"optim\.lr must be a finite number, got nan$"),
    (OptimConfig, dict(schedule="linear"), r"optim\.schedule must be one of \('constant', 'cosine'\), got 'linear'$"),
    (OptimConfig, dict(clip_norm=0.0), r"optim\.clip_norm must be > 0, got 0\.0$"),
    (OptimConfig, dict(warmup_steps=-1), r"optim\.warmup_steps must be >= 0, got -1$"),
    (TrainConfig, dict(steps=0), r"train\.steps must be > 0, got 0$"),
    (TrainConfig, dict(steps=10.0), r"train\.steps must be an integer, got 10\.0$"),
    (TrainConfig, dict(precision="fp16"), r"train\.precision must be one of \('fp32', 'bf16', 'auto'\), got 'fp16'$"),
    (TrainConfig, dict(devices=-1), r"train\.devices must be >= 0, got -1$"),
    (TrainConfig, dict(eval_split=1), r"train\.eval_split must be a string, got 1$"),
    (CkptConfig, dict(keep=0), r"ckpt\.keep must be > 0, got 0$"),
    (Config, dict(model=DataConfig()), r"config\.model must be a PoseBERTConfig, got DataConfig"),
    (Config, dict(data=DataConfig(window=2000)), r"data\.window must be <= model\.max_len=1024 .*, got 2000$"),
])
def test_every_section_refuses_in_the_same_words(cls, kw, match):
    with pytest.raises(ValueError, match=match):
        cls(**kw)


def test_enumerations_are_literal_annotations():
    """Every field with a fixed set of values is a Literal (the one place its values are listed)."""
    choices = {}
    for section, cls in SECTIONS.items():
        for name, tp in typing.get_type_hints(cls).items():
            arms = typing.get_args(tp) if typing.get_origin(tp) is not typing.Literal else (tp,)
            lits = [a for a in arms if typing.get_origin(a) is typing.Literal]
            if lits:
                choices[f"{section}.{name}"] = typing.get_args(lits[0])
    assert choices == {
        "model.pos_encoding": ("learned", "sine", "none"), "model.init_from": ("mean", "input"),
        "model.init_fill": ("nearest", "linear"), "model.dtype": ("float32", "bfloat16", "float16"),
        "model.arch": ("posebert", "bigru"), "data.representation": REPRESENTATIONS,
        "augment.up_axis": tuple(AXES), "optim.schedule": ("constant", "cosine"),
        "train.precision": ("fp32", "bf16", "auto"), "data.feed": ("auto", "device", "host"),
        "ckpt.background": ("auto", "on", "off")}
    assert REPRESENTATIONS == ("rotations", "keypoints3d", "keypoints3d+2d")
    assert AXES == {"x": 0, "y": 1, "z": 2}


def test_section_names_match_the_config_keys():
    assert {f.name: f.type for f in dataclasses.fields(Config) if f.name != "name"}.keys() == SECTIONS.keys()
    for section, cls in SECTIONS.items():
        assert cls.section_name == section
        assert "section_name" not in {f.name for f in dataclasses.fields(cls)}  # a ClassVar


def test_numpy_scalars_and_ints_for_floats_are_accepted():
    m = MaskConfig(mask_upper=np.float32(0.5), noise_std=0, block_max=np.int64(9))
    assert m.block_max == 9 and m.noise_std == 0
    assert tiny(dim=np.int64(16), share_regressor=np.bool_(True)).dim == 16
    assert OptimConfig(lr=1).lr == 1 and AugmentConfig(up_axis=None).up_axis is None


def test_derived_fields_are_marked():
    names = {f.name for f in dataclasses.fields(PoseBERTConfig)}
    assert DERIVED_FIELDS == ("input_dim", "num_joints", "mean_pose") and set(DERIVED_FIELDS) <= names
    for field in DERIVED_FIELDS:
        assert field in PoseBERTConfig.__doc__.split("Set by the user:")[0]


def test_round_trip_keeps_hashable_tuples():
    cfg = tiny(mean_pose=list(np.arange(24.0)))
    assert isinstance(cfg.mean_pose, tuple) and hash(cfg)
    d = cfg.to_dict()
    assert PoseBERTConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match=r"model has unknown keys \['dimm'\]"):
        PoseBERTConfig.from_dict({**d, "dimm": 3})
