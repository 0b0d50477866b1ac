"""Config: presets, overrides, unknown keys, type checks, file round trips."""
import json
import re

import pytest

from posebert_jax.config.loading import ConfigError, apply_overrides, from_dict, load_config, save_config, to_dict
from posebert_jax.config.presets import names as preset_names
from posebert_jax.config.sections import Config


@pytest.mark.parametrize("name", preset_names())
def test_presets_load_and_round_trip_through_json(name, tmp_path):
    cfg = load_config(name)
    assert isinstance(cfg, Config) and cfg.name == name
    save_config(cfg, tmp_path / "c.json")
    assert load_config(str(tmp_path / "c.json")) == cfg


def test_overrides_set_nested_values_with_types():
    cfg = apply_overrides(load_config("lafan"), [
        "optim.lr=3e-4", "model.depth=2", "train.steps=200", "augment.mirror=false",
        "data.exclude_clips=('test2.bvh',)", "optim.clip_norm=None", "config.train.seed=7"])
    assert cfg.optim.lr == 3e-4 and cfg.model.depth == 2 and cfg.train.steps == 200
    assert cfg.augment.mirror is False and cfg.data.exclude_clips == ("test2.bvh",)
    assert cfg.optim.clip_norm is None and cfg.train.seed == 7
    assert apply_overrides(cfg, ["optim.lr=1"]).optim.lr == 1.0  # int -> float


@pytest.mark.parametrize("bad, match", [
    ("optim.lrr=1", "unknown config key optim.lrr"),
    ("nosuch.x=1", "unknown config key nosuch"),
    ("train.steps=abc", "train.steps must be an integer, got 'abc'"),
    ("model.dropout=2.0", r"model.dropout must be in \[0, 1\), got 2.0"),
    ("optim=1", "is a section"),
    ("train.steps", "section.key=value"),
    ("train.steps=0", "train.steps must be > 0, got 0"),
    ("ckpt.every=0", "ckpt.every must be > 0, got 0"),
    ("optim.schedule='linear'", r"optim.schedule must be one of \('constant', 'cosine'\), got 'linear'"),
    ("augment.up_axis='w'", r"augment.up_axis must be one of \('x', 'y', 'z'\) or None"),
    ("data.window=100", r"data.window must be <= model.max_len=64 .*, got 100$"),
    ("mask.mask_lower=0.3", r"mask.mask_lower must be <= mask.mask_upper=0.25, got 0.3$"),
])
def test_bad_overrides_are_errors(bad, match):
    with pytest.raises(ConfigError, match=match):
        apply_overrides(load_config("tiny"), [bad])


def test_unknown_keys_in_a_file_are_errors(tmp_path):
    d = to_dict(load_config("tiny"))
    d["optim"]["momentum"] = 0.9
    (tmp_path / "c.json").write_text(json.dumps(d))
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(tmp_path / 'c.json'))}: optim has unknown key\(s\) \['momentum'\]"):
        load_config(str(tmp_path / "c.json"))
    d = to_dict(load_config("tiny"))
    d["model"]["depth"] = 0
    (tmp_path / "c.json").write_text(json.dumps(d))
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(tmp_path / 'c.json'))}: model.depth must be > 0, got 0$"):
        load_config(str(tmp_path / "c.json"))
    with pytest.raises(ConfigError, match="neither a preset"):
        load_config("no_such_preset")


def test_python_config_file(tmp_path):
    (tmp_path / "exp.py").write_text(
        "from posebert_jax.config.loading import load_config, apply_overrides\n"
        "def get_config():\n    return apply_overrides(load_config('tiny'), ['train.steps=3'])\n")
    assert load_config(str(tmp_path / "exp.py")).train.steps == 3
    assert from_dict(Config, to_dict(load_config("tiny"))) == load_config("tiny")


def test_the_preset_registry_is_the_configs_package():
    from pathlib import Path

    import posebert_jax.config.presets as configs
    files = sorted(p.stem for p in Path(configs.__file__).parent.glob("*.py") if not p.stem.startswith("_"))
    assert list(configs.names()) == files
    assert configs.model_preset("tiny") == load_config("tiny").model
    assert configs.model_preset("tiny", depth=1).depth == 1
    with pytest.raises(ConfigError, match="known presets: .*lafan.*tiny"):
        configs.model_preset("nope")


def test_every_float_must_be_finite_whatever_builds_the_config():
    import dataclasses
    cfg = load_config("tiny")
    for bad in (float("nan"), float("inf")):  # what a Python config can build directly
        with pytest.raises(ValueError, match=r"optim\.lr must be a finite number"):
            dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, lr=bad))
    with pytest.raises(ValueError, match=r"augment\.depth_max must be a finite number"):
        dataclasses.replace(cfg, augment=dataclasses.replace(cfg.augment, depth_max=float("inf")))
    for text in ("1e999", "-1e999"):  # what --set can spell
        with pytest.raises(ConfigError, match="finite|>= 0"):
            apply_overrides(cfg, [f"train.translation_weight={text}"])
    with pytest.raises(ConfigError, match="optim.lr must be a number, got 'nan'"):
        apply_overrides(cfg, ["optim.lr=nan"])  # a bare word is a string, not a float


def test_python_config_errors_name_file_and_line(tmp_path):
    (tmp_path / "bad.py").write_text("def get_config():\n    x = {}\n    return x['model']\n")
    with pytest.raises(ConfigError, match=r"bad.py:3: KeyError"):
        load_config(str(tmp_path / "bad.py"))
    (tmp_path / "syn.py").write_text("def get_config()\n    return 1\n")
    with pytest.raises(ConfigError, match=r"syn.py:1: SyntaxError"):
        load_config(str(tmp_path / "syn.py"))
    (tmp_path / "none.py").write_text("x = 1\n")
    with pytest.raises(ConfigError, match="defines no get_config"):
        load_config(str(tmp_path / "none.py"))


def test_the_config_package_re_exports_the_public_names():
    import posebert_jax.config as config
    from posebert_jax.config import errors, loading, sections
    for name in ("Config", "PoseBERTConfig", "DataConfig", "MaskConfig", "AugmentConfig",
                 "OptimConfig", "TrainConfig", "CkptConfig"):
        assert getattr(config, name) is getattr(sections, name)
    for name in ("load_config", "apply_overrides", "to_dict", "save_config"):
        assert getattr(config, name) is getattr(loading, name)
    assert config.ConfigError is errors.ConfigError
    assert not hasattr(loading, "PRESETS")  # the registry is config.presets.names()
