"""config/loading.py and config/memory.py: a config nested past the interpreter's limit and a model
too big for the machine are ConfigErrors naming the file or the key, before anything is built."""
import dataclasses
import json

import pytest

from posebert_jax.config.errors import ConfigError
from posebert_jax.config.loading import apply_overrides, load_config
from posebert_jax.config.memory import check_fits_memory, parameter_count, training_bytes
from posebert_jax.config.sections import PoseBERTConfig

DEEP = 100_000


def test_a_json_config_nested_100000_deep_names_the_file(tmp_path):
    f = tmp_path / "deep.json"
    f.write_text('{"model": ' * 1 + "[" * DEEP + "]" * DEEP + "}")
    with pytest.raises(ConfigError, match=r"deep\.json: .*nested too deeply"):
        load_config(str(f))


def test_a_py_config_whose_dicts_nest_100000_deep_names_the_file(tmp_path):
    f = tmp_path / "deep_cfg.py"
    f.write_text(
        "from posebert_jax.config.loading import from_dict\n"
        "from posebert_jax.config.sections import Config\n"
        "def get_config():\n"
        "    d = {}\n"
        "    for _ in range(%d):\n"
        "        d = {'x': d}\n"
        "    return from_dict(Config, {'model': {'dim': d}})\n" % DEEP)
    with pytest.raises(ConfigError, match=r"deep_cfg\.py: .*nested too deeply"):
        load_config(str(f))


SMALL = dict(input_dim=30, num_joints=5, dim=16, depth=2, num_heads=2, head_dim=4, mlp_dim=24,
             max_len=32)


@pytest.mark.parametrize("extra", [
    {}, {"share_regressor": False}, {"pos_encoding": "sine"}, {"pos_encoding": "none"},
    {"arch": "bigru"}, {"regressor_at_end": True, "share_regressor": False, "regressor_iters": 2},
    {"init_from": "input", "start_filter": 3, "start_filter_gate": True,
     "noise_conditioning": True, "visible_gate": True, "predict_translation": True},
    {"share_regressor": False, "predict_translation": True}])
def test_parameter_count_is_the_built_models(extra):
    jax = pytest.importorskip("jax")
    from flax import nnx

    from posebert_jax.models.build import build_model
    cfg = PoseBERTConfig(**SMALL, **extra)
    model = build_model(cfg, nnx.Rngs(0))
    real = sum(x.size for x in jax.tree_util.tree_leaves(nnx.state(model, nnx.Param)))
    assert parameter_count(cfg) == real


def test_parameter_count_of_the_smpl_preset_is_the_papers():
    assert parameter_count(PoseBERTConfig()) == 7_316_112


def test_dim_10_to_the_12_is_refused_naming_the_key_and_size():
    cfg = apply_overrides(load_config("tiny"), ["model.dim=1000000000000"])
    with pytest.raises(ConfigError, match=r"model\.dim=1000000000000 gives .* parameters: "
                                          r"[0-9.e+]+ GiB .* more than"):
        check_fits_memory(cfg.model)


@pytest.mark.parametrize("field", ["mlp_dim", "max_len", "depth"])
def test_the_key_named_is_the_one_that_made_it_big(field):
    m = dataclasses.replace(PoseBERTConfig(**SMALL), **{field: 10 ** 9})
    with pytest.raises(ConfigError, match=rf"model\.{field}="):
        check_fits_memory(m, available=training_bytes(m) - 1)
    check_fits_memory(m, available=training_bytes(m))  # exactly enough passes


def test_resolving_on_a_store_refuses_before_building(tmp_path):
    from test_derived import _chain_store

    from posebert_jax.data.derived import resolve_model_config
    store = _chain_store(tmp_path / "s", 4)
    cfg = apply_overrides(load_config("tiny"), [f"data.store={str(store.path)!r}",
                                                "model.dim=1000000000000"])
    with pytest.raises(ConfigError, match=r"model\.dim="):
        resolve_model_config(cfg, store)


def test_json_config_at_normal_depth_still_loads(tmp_path):
    f = tmp_path / "ok.json"
    f.write_text(json.dumps({"model": {"dim": 32}}))
    assert load_config(str(f)).model.dim == 32
