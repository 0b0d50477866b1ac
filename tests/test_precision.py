"""train.precision: what the trainer computes with, and bf16 mixed precision's accuracy."""
import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from posebert_jax.training import precision, train
from posebert_jax.config.presets import model_preset
from posebert_jax.models.posebert import PoseBERT


def test_auto_never_picks_bf16_without_hardware_or_a_faster_probe(monkeypatch):
    m = model_preset("tiny")
    monkeypatch.setattr(precision, "bf16_hardware", lambda: None)
    monkeypatch.setattr(precision, "bf16_is_faster", lambda *a: True)
    assert precision.resolve_precision("auto", m, 256).dtype == "float32"
    monkeypatch.setattr(precision, "bf16_hardware", lambda: "amx_bf16")
    assert precision.resolve_precision("auto", m, 256).dtype == "bfloat16"
    monkeypatch.setattr(precision, "bf16_is_faster", lambda *a: False)
    assert precision.resolve_precision("auto", m, 256).dtype == "float32"
    assert precision.resolve_precision("bf16", m, 256).dtype == "bfloat16"
    assert precision.resolve_precision("fp32", m, 256) == m


def test_trainer_computes_in_the_resolved_dtype_with_f32_master_weights():
    from posebert_jax.config.loading import apply_overrides, load_config
    cfg = apply_overrides(load_config("tiny"), ["train.precision=bf16"])
    tr = train.Trainer(cfg, cfg.model)
    assert tr.model_cfg.dtype == "bfloat16"
    st = tr.init_state()
    import jax
    assert {leaf.dtype for leaf in jax.tree.leaves(st.params)} == {jnp.dtype("float32")}


def test_bf16_forward_is_close_to_fp32_on_the_same_weights():
    cfg = model_preset("lafan")
    m32 = PoseBERT(cfg, rngs=nnx.Rngs(0))
    m16 = PoseBERT(dataclasses.replace(cfg, dtype="bfloat16"), rngs=nnx.Rngs(0))
    nnx.update(m16, nnx.state(m32, nnx.Param))
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(0, 0.5, (2, 16, cfg.input_dim)), jnp.float32)
    mask = jnp.asarray(rng.random((2, 16)) > 0.2)
    a, b = m32(x, mask), m16(x, mask)
    assert b["rotmats"].dtype == jnp.float32
    err = np.abs(np.asarray(a["sixd"]) - np.asarray(b["sixd"])).max()
    assert 0 < err < 3e-2, err  # bf16 differs (a real bf16 path), by bf16's ~3 digits only
