"""The bi-GRU baseline: GRU maths against NumPy, the model contract, training, the arch switch."""
import io
import re
from contextlib import redirect_stdout

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from motion_fixtures import write_tiny_store

from posebert_jax.models.bigru import BiGRU, BiGRULayer
from posebert_jax.config.loading import apply_overrides, load_config
from posebert_jax.models.build import build_model, count_params
from posebert_jax.models.posebert import PoseBERT
from posebert_jax.config.sections import PoseBERTConfig
from posebert_jax.data.store import MotionStore
from posebert_jax.training.train import Trainer, train_and_evaluate
from posebert_jax.data.derived import resolve_model_config


def _sig(x):
    return 1.0 / (1.0 + np.exp(-x))


def _numpy_gru(x, W_i, b_i, W_h, b_h):
    """One direction, PyTorch's GRU equations, a plain loop over time. x (B, T, D)."""
    B, T, _ = x.shape
    H = W_h.shape[0]
    h = np.zeros((B, H))
    out = []
    for t in range(T):
        gi = x[:, t] @ W_i + b_i
        gh = h @ W_h + b_h
        r = _sig(gi[:, :H] + gh[:, :H])
        z = _sig(gi[:, H:2 * H] + gh[:, H:2 * H])
        n = np.tanh(gi[:, 2 * H:] + r * gh[:, 2 * H:])
        h = (1 - z) * n + z * h
        out.append(h)
    return np.stack(out, 1)


def test_bigru_layer_matches_numpy_reference():
    D, H = 5, 3
    layer = BiGRULayer(D, H, dtype=jnp.float32, rngs=nnx.Rngs(0))
    layer.b_h[...] = jax.random.normal(jax.random.key(1), (2, 3 * H))  # nonzero biases too
    x = np.random.default_rng(0).normal(size=(2, 7, D)).astype(np.float32)
    got = np.asarray(layer(jnp.asarray(x)))
    W = np.asarray(layer.w_in.kernel[...], np.float64)
    b = np.asarray(layer.w_in.bias[...], np.float64)
    Wh, bh = np.asarray(layer.w_h[...], np.float64), np.asarray(layer.b_h[...], np.float64)
    fwd = _numpy_gru(x, W[:, :3 * H], b[:3 * H], Wh[0], bh[0])
    bwd = _numpy_gru(x[:, ::-1], W[:, 3 * H:], b[3 * H:], Wh[1], bh[1])[:, ::-1]
    np.testing.assert_allclose(got, np.concatenate([fwd, bwd], -1), atol=1e-5)


def _tiny_cfg(**kw):
    return PoseBERTConfig(input_dim=24, num_joints=4, dim=16, depth=2, num_heads=2, head_dim=8,
                          mlp_dim=32, dropout=0.0, max_len=32, arch="bigru", **kw)


@pytest.mark.parametrize("kw", [{}, {"init_from": "input", "init_fill": "linear",
                                     "start_filter": 3, "start_filter_gate": True,
                                     "noise_conditioning": True, "predict_translation": True}])
def test_masked_frames_never_leak(kw):
    cfg = _tiny_cfg(**kw)
    model = build_model(cfg, nnx.Rngs(0))
    assert isinstance(model, BiGRU)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 10, 24)).astype(np.float32)
    mask = np.ones((2, 10), np.float32)
    mask[0, 3:6] = 0
    mask[1, 0] = 0
    x_nan = x.copy()
    x_nan[mask == 0] = np.nan
    x_other = x.copy()
    x_other[mask == 0] = 1e3
    a = model(jnp.asarray(x_nan), jnp.asarray(mask))
    b = model(jnp.asarray(x_other), jnp.asarray(mask))
    for k in a:
        assert np.all(np.isfinite(np.asarray(a[k]))), k
        np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), atol=1e-6, err_msg=k)
    assert a["sixd"].shape == (2, 10, 24) and a["rotmats"].shape == (2, 10, 4, 3, 3)
    assert a["layers"].shape == (2, 2, 10, 24)
    # The output does depend on the visible frames (it is a sequence model, both directions).
    x2 = x.copy()
    x2[0, 8] += 1.0
    c = model(jnp.asarray(x2), jnp.asarray(mask))
    assert not np.allclose(np.asarray(c["sixd"][0, 1]), np.asarray(a["sixd"][0, 1]))


def test_arch_switch_and_config_round_trip():
    cfg = _tiny_cfg()
    assert PoseBERTConfig.from_dict(cfg.to_dict()) == cfg
    assert isinstance(build_model(PoseBERTConfig(input_dim=24, num_joints=4, dim=16, depth=1,
                                                 num_heads=2, head_dim=8, mlp_dim=32),
                                  nnx.Rngs(0)), PoseBERT)
    with pytest.raises(ValueError, match="arch"):
        PoseBERTConfig(arch="lstm")


def test_info_prints_the_bigru_param_count():
    from posebert_jax.cli import main
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(["info", "--config", "tiny", "--set", "model.arch='bigru'"]) == 0
    text = buf.getvalue()
    assert "bi-GRU" in text
    printed = int(re.search(r"parameters: ([\d,]+)", text).group(1).replace(",", ""))
    cfg = apply_overrides(load_config("tiny"), ["model.arch='bigru'"]).model
    assert printed == count_params(nnx.eval_shape(lambda: BiGRU(cfg, rngs=nnx.Rngs(0))))


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    return write_tiny_store(tmp_path_factory.mktemp("store") / "tiny")


def test_bigru_trains_with_the_same_pipeline(store_path, tmp_path):
    cfg = apply_overrides(load_config("tiny"), [f"data.store={store_path!r}", "model.arch='bigru'",
                                                "model.dropout=0.0"])
    store = MotionStore.open(store_path)
    trainer = Trainer(cfg, resolve_model_config(cfg, store))
    assert isinstance(trainer.model(trainer.init_params), BiGRU)
    from posebert_jax.data import pipeline as data_lib
    ds = data_lib.make_train_dataset(cfg, store, "train", batch_size=8, seed=0)
    batch = {k: jnp.asarray(v) for k, v in next(iter(ds)).items()}
    state = trainer.init_state()
    params, opt = state.params, state.opt_state
    first = float(trainer.eval_step(params, batch)["loss"])
    for s in range(40):
        params, opt, _ = trainer.train_step(params, opt, batch, jnp.asarray(s))
    last = float(trainer.eval_step(params, batch)["loss"])
    assert np.isfinite(last) and last < 0.7 * first
    # The whole loop (checkpoints, load_trained) works for it too.
    res = train_and_evaluate(apply_overrides(cfg, ["train.steps=4", "train.eval_every=0"]),
                             tmp_path / "run", store=store, progress=False)
    from posebert_jax.training.train import load_trained
    tr, p, c = load_trained(tmp_path / "run")
    assert c.model.arch == "bigru" and isinstance(tr.model(p), BiGRU)
    assert res["steps"] == 4
