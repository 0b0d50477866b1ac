"""PoseBERTConfig.extrapolate (signal.extrapolate_ends): the starting pose of frames past the last
(before the first) visible frame continues the motion's last step, damped. Checked against a
loop that sums the damping powers one by one, a hand-computed case, and every other backend
(NumPy forward, PyTorch twin, ONNX)."""
import json

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from posebert_jax.config.presets import model_preset
from posebert_jax.models.posebert import PoseBERT
from posebert_jax.models.signal import extrapolate_ends

B, T, J = 4, 12, 4


def _loop_reference(values, visible, lam):
    out = values.astype(np.float64).copy()
    for b in range(values.shape[0]):
        vis = [t for t in range(values.shape[1]) if visible[b, t]]
        if not vis:
            continue
        f, e = vis[0], vis[-1]
        for t in range(values.shape[1]):
            if t > e and e >= 1:
                out[b, t] += sum(lam ** i for i in range(1, t - e + 1)) * (values[b, e] - values[b, e - 1])
            if t < f and f <= values.shape[1] - 2:
                out[b, t] += sum(lam ** i for i in range(1, f - t + 1)) * (values[b, f] - values[b, f + 1])
    return out


def _mask():
    m = np.ones((B, T), bool)
    m[0, 8:] = False             # a missing future
    m[1, :3] = False             # a missing past
    m[1, 9:] = False
    m[2, [4, 5]] = False         # inner gap only: nothing moves
    m[3] = False                 # nothing visible: nothing moves
    return m


def test_matches_the_loop_reference_and_a_hand_case():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(B, T, 5)).astype(np.float32)
    m = _mask()
    for lam in (0.5, 0.8, 0.95):
        got = np.asarray(extrapolate_ends(jnp.asarray(x), jnp.asarray(m), lam))
        np.testing.assert_allclose(got, _loop_reference(x, m, lam), rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(got[2:], x[2:])          # inner gap, no visible frame
        np.testing.assert_array_equal(got[0, :8], x[0, :8])    # visible frames untouched
    # by hand: [?, 0, 1, 3, 3, 3] visible 1..3, lam 0.5: the end step 2 -> 3 + 0.5 * 2, 3 + 0.75 * 2;
    # the start step 0 - 1 = -1 -> 0 + 0.5 * -1
    v = np.array([[0.0, 0.0, 1.0, 3.0, 3.0, 3.0]], np.float32)[..., None]
    vis = np.array([[False, True, True, True, False, False]])
    got = np.asarray(extrapolate_ends(jnp.asarray(v), jnp.asarray(vis), 0.5))[0, :, 0]
    np.testing.assert_allclose(got, [-0.5, 0.0, 1.0, 3.0, 4.0, 4.5])
    # one visible frame, its fill held around it: no step to continue
    one = np.zeros((1, 4), bool)
    one[0, 2] = True
    held = np.full((1, 4, 1), 2.0, np.float32)
    np.testing.assert_array_equal(np.asarray(extrapolate_ends(jnp.asarray(held), jnp.asarray(one), 0.5)),
                                  held)


def _models(**kw):
    cfg = dict(init_from="input", init_fill="linear", dropout=0.0, **kw)
    return [PoseBERT(model_preset("tiny", extrapolate=lam, **cfg), rngs=nnx.Rngs(0)) for lam in (0.8, 0.0)]


@pytest.mark.parametrize("kw", [{}, dict(start_filter=3, start_filter_gate=True, visible_gate=True)])
def test_the_model_starts_from_the_extrapolated_pose(kw):
    ext, plain = _models(**kw)
    rng = np.random.default_rng(1)
    x = rng.normal(scale=0.3, size=(B, T, ext.cfg.input_dim)).astype(np.float32)
    m = jnp.asarray(_mask())
    y0 = plain.initial_pose(jnp.asarray(x), m)
    np.testing.assert_allclose(np.asarray(ext.initial_pose(jnp.asarray(x), m)),
                               np.asarray(extrapolate_ends(y0, m, 0.8)), atol=1e-6)
    a, b = ext(x, m), plain(x, m)
    assert not np.allclose(np.asarray(a["sixd"])[0, 8:], np.asarray(b["sixd"])[0, 8:])
    np.testing.assert_allclose(np.asarray(a["sixd"])[2], np.asarray(b["sixd"])[2], atol=1e-6)


def _mid_model(seed=0):
    model = _models(start_filter=3, start_filter_gate=True)[0]
    rng = np.random.default_rng(seed)
    for reg in model.regressors:   # non-trivial regressor outputs
        reg.fc2.kernel[...] = jnp.asarray(rng.normal(scale=0.3, size=reg.fc2.kernel.shape), jnp.float32)
    x = rng.normal(scale=0.3, size=(B, T, model.cfg.input_dim)).astype(np.float32)
    return model, x, _mask()[:3]


def test_numpy_forward_follows_the_extrapolation():
    from posebert_jax.inference import export as ex
    from posebert_jax.inference import numpy_forward as npf
    model, x, m = _mid_model()
    arrays, config = ex.make_export(model, window=T, representation="rotations")
    assert config["model"]["extrapolate"] == 0.8
    out = npf.numpy_forward(dict(arrays, config_json=json.dumps(config)), x[:3], m)
    np.testing.assert_allclose(out["sixd"], np.asarray(model(x[:3], m)["sixd"]), atol=2e-5)


def test_torch_twin_follows_the_extrapolation():
    pytest.importorskip("torch", reason="the PyTorch twin needs the optional 'bench' extra")
    from export_fixtures import torch_twin_outputs
    model, x, m = _mid_model(seed=2)
    theirs = torch_twin_outputs(model, x[:3], m)
    np.testing.assert_allclose(np.asarray(model(x[:3], m)["sixd"]), theirs["sixd"], atol=2e-5)


def test_onnx_graph_follows_the_extrapolation(tmp_path):
    pytest.importorskip("jax2onnx", reason="jax2onnx is the optional `onnx` extra")
    pytest.importorskip("onnxruntime", reason="onnxruntime is the optional `onnx` extra")
    from posebert_jax.inference import export as ex
    from posebert_jax.inference import onnx_export as ox
    model, x, m = _mid_model(seed=3)
    sess = ox.onnx_session(ox.export_onnx(model, tmp_path / "m.onnx"))
    got = ox.run_onnx(sess, x[:3], m.astype(np.float32))["rotmats"]
    assert ex.max_relative_error(got, np.asarray(model(x[:3], m)["rotmats"])) <= 1e-4


def test_config_checks_and_the_official_layout_refuses_it():
    from posebert_jax.inference.official import official_incompatibilities
    for bad in (1.0, -0.1, "0.5"):
        with pytest.raises(ValueError, match="extrapolate"):
            model_preset("tiny", init_from="input", extrapolate=bad)
    with pytest.raises(ValueError, match="init_from='input'"):
        model_preset("tiny", init_from="mean", extrapolate=0.8)
    cfg = model_preset("tiny", init_from="input", extrapolate=0.8)
    assert any("extrapolate" in s for s in official_incompatibilities(cfg))
