"""Config: presets, overrides, unknown keys, type checks, file round trips."""
import json

import pytest

from posebert_jax.config import (PRESETS, Config, ConfigError, apply_overrides, from_dict,
                                 load_config, save_config, to_dict)


@pytest.mark.parametrize("name", PRESETS)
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
    ("optim.lrr=1", "unknown config key"),
    ("nosuch.x=1", "unknown config key"),
    ("train.steps=abc", "expected an integer"),
    ("model.dropout=2.0", "dropout"),
    ("optim=1", "is a section"),
    ("train.steps", "section.key=value"),
    ("train.steps=0", "steps must be > 0"),
    ("ckpt.every=0", "every must be > 0"),
    ("optim.schedule='linear'", "schedule"),
])
def test_bad_overrides_are_errors(bad, match):
    with pytest.raises(ConfigError, match=match):
        apply_overrides(load_config("tiny"), [bad])


def test_unknown_keys_in_a_file_are_errors(tmp_path):
    d = to_dict(load_config("tiny"))
    d["optim"]["momentum"] = 0.9
    (tmp_path / "c.json").write_text(json.dumps(d))
    with pytest.raises(ConfigError, match="momentum"):
        load_config(str(tmp_path / "c.json"))
    with pytest.raises(ConfigError, match="neither a preset"):
        load_config("no_such_preset")


def test_python_config_file(tmp_path):
    (tmp_path / "exp.py").write_text(
        "from posebert_jax.config import load_config, apply_overrides\n"
        "def get_config():\n    return apply_overrides(load_config('tiny'), ['train.steps=3'])\n")
    assert load_config(str(tmp_path / "exp.py")).train.steps == 3
    assert from_dict(Config, to_dict(load_config("tiny"))) == load_config("tiny")
