"""PoseBERTConfig.visible_gate (heads.gate_visible, signal.channel_roughness): clean visible frames
pass through. Checked against NumPy formulas written here and against the same model without
the gate (the gate is the only difference: it draws no random numbers at init)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from posebert_jax.config.presets import model_preset
from posebert_jax.models.build import build_model
from posebert_jax.models.heads import gate_visible
from posebert_jax.models.posebert import PoseBERT
from posebert_jax.models.signal import channel_roughness
from posebert_jax.config.sections import PoseBERTConfig
from posebert_jax.maths.np_rotations import rotmat_to_sixd, rotvec_to_rotmat

B, T, J = 3, 12, 4


def _np_roughness(x, visible):
    """Loop reference: per channel, mean of squared second differences over runs of three visible
    frames; then the mean over channels of log(. + 1e-8); and the number of runs."""
    out, runs = [], []
    for b in range(x.shape[0]):
        ts = [t for t in range(1, x.shape[1] - 1) if visible[b, t - 1] and visible[b, t]
              and visible[b, t + 1]]
        runs.append(len(ts))
        if not ts:
            out.append(np.log(1e-8))
            continue
        d2 = np.stack([x[b, t + 1] - 2 * x[b, t] + x[b, t - 1] for t in ts])   # (n, C)
        out.append(np.mean(np.log(np.mean(d2 ** 2, axis=0) + 1e-8)))
    return np.array(out), np.array(runs)


def _smooth_and_noisy(seed=0, noise=0.05):
    """(B, T, J*6) 6D of a slow smooth motion, and the same with axis-angle noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)[None, :, None, None] / 30.0
    phase = rng.uniform(0, 6, size=(B, 1, J, 3))
    rv = 0.3 * np.sin(2 * np.pi * 0.5 * t + phase)                     # (B, T, J, 3)
    clean = rotmat_to_sixd(rotvec_to_rotmat(rv)).reshape(B, T, J * 6)
    noisy = rotmat_to_sixd(rotvec_to_rotmat(rv + rng.normal(scale=noise, size=rv.shape)))
    return clean.astype(np.float32), noisy.reshape(B, T, J * 6).astype(np.float32)


def _cfg(**kw):
    return model_preset("tiny", init_from="input", init_fill="linear", dropout=0.0, **kw)


def _pair(**kw):
    """(gated, ungated) models with identical parameters, regressor outputs made non-trivial."""
    models = [PoseBERT(_cfg(visible_gate=g, **kw), rngs=nnx.Rngs(0)) for g in (True, False)]
    rng = np.random.default_rng(1)
    for reg_g, reg_u in zip(models[0].regressors, models[1].regressors):
        w = jnp.asarray(rng.normal(scale=0.3, size=reg_g.fc2.kernel.shape), jnp.float32)
        reg_g.fc2.kernel[...] = w
        reg_u.fc2.kernel[...] = w
    return models


def _mask():
    m = np.ones((B, T), bool)
    m[0, [2, 3, 7]] = False
    m[1, 0] = False
    m[2, 1::2] = False            # alternate frames: no run of three visible frames
    return m


def test_channel_roughness_matches_loop_reference():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(B, T, 10)).astype(np.float32)
    m = _mask()
    r, n = channel_roughness(jnp.asarray(x), jnp.asarray(m))
    r_ref, n_ref = _np_roughness(x, m)
    np.testing.assert_allclose(np.asarray(r), r_ref, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(n), n_ref)
    assert n_ref[2] == 0 and np.isclose(np.asarray(r)[2], np.log(1e-8), rtol=1e-6)
    # masked frames' contents are never read
    x2 = x.copy()
    x2[~m] = 1e3
    np.testing.assert_array_equal(np.asarray(channel_roughness(jnp.asarray(x2), jnp.asarray(m))[0]),
                                  np.asarray(r))


def test_init_gate_shuts_on_smooth_motion_and_opens_on_noise():
    """The (slope, threshold) initialisation: a slow clean motion passes (g < 0.1), 0.05 rad
    noise opens the gate (g > 0.9)."""
    clean, noisy = _smooth_and_noisy()
    vis = jnp.ones((B, T), bool)
    s, c = np.asarray(PoseBERT(_cfg(visible_gate=True), rngs=nnx.Rngs(0)).visible_gate[...])
    for x, lo, hi in ((clean, 0.0, 0.1), (noisy, 0.9, 1.0)):
        r = np.asarray(channel_roughness(jnp.asarray(x), vis)[0])
        g = 1 / (1 + np.exp(-s * (r - c)))
        assert np.all((g >= lo) & (g <= hi)), g


@pytest.mark.parametrize("kw", [{}, dict(start_filter=3, start_filter_gate=True,
                                         noise_conditioning=True, predict_translation=True),
                                dict(regressor_at_end=True, regressor_iters=2)])
def test_gated_output_is_the_numpy_blend_of_the_ungated_one(kw):
    """out_vis = x + g (ungated - x), masked frames = ungated, every `layers` entry likewise,
    g = sigmoid(s (r - c)) per window (1 without a run of three visible frames)."""
    gated, plain = _pair(**kw)
    gated.visible_gate[...] = jnp.array([1.5, 0.0])     # a gate strictly between 0 and 1
    rng = np.random.default_rng(2)
    x = rng.normal(scale=0.3, size=(B, T, gated.cfg.input_dim)).astype(np.float32)
    m = _mask()
    a, b = gated(x, m), plain(x, m)
    x0 = np.where(m[..., None], x[..., :6 * J], 0.0)
    r, n = _np_roughness(x0, m)
    g = np.where(n > 0, 1 / (1 + np.exp(-1.5 * r)), 1.0)[:, None, None]
    assert 0.05 < g[:2].min() and g[:2].max() < 0.95        # the test exercises a real blend
    for k, axis in (("sixd", None), ("layers", 0)):
        ref = np.asarray(b[k], np.float64)
        want = np.where(m[..., None], x0 + g * (ref - x0), ref)
        np.testing.assert_allclose(np.asarray(a[k]), want, atol=1e-5, err_msg=k)
    np.testing.assert_array_equal(np.asarray(a["sixd"])[~m], np.asarray(b["sixd"])[~m])
    if "transl_params" in b:   # the gate acts on the pose only
        np.testing.assert_array_equal(np.asarray(a["transl_params"]), np.asarray(b["transl_params"]))


def test_closed_gate_returns_visible_inputs_exactly_and_open_gate_the_model():
    gated, plain = _pair()
    rng = np.random.default_rng(3)
    x = rng.normal(scale=0.3, size=(B, T, gated.cfg.input_dim)).astype(np.float32)
    m = _mask()
    ref = np.asarray(plain(x, m)["sixd"])
    gated.visible_gate[...] = jnp.array([1.0, 1e6])         # closed: g = sigmoid(-1e6) = 0
    out = np.asarray(gated(x, m)["sixd"])
    runs = _np_roughness(x[..., :6 * J], m)[1] > 0
    vis = m & runs[:, None]                                 # windows with evidence
    np.testing.assert_array_equal(out[vis], x[..., :6 * J][vis])
    np.testing.assert_array_equal(out[~m], ref[~m])         # masked frames untouched
    np.testing.assert_array_equal(out[2], ref[2])           # no run of three: the model's output
    gated.visible_gate[...] = jnp.array([1.0, -1e6])        # open: g = 1
    np.testing.assert_allclose(np.asarray(gated(x, m)["sixd"]), ref, atol=1e-6)


def test_gradients_reach_the_gate_and_the_regressor():
    gated, _ = _pair()
    graphdef, params = nnx.split(gated, nnx.Param)
    clean, noisy = _smooth_and_noisy(seed=4)
    m = _mask()

    def loss(p):
        out = nnx.merge(graphdef, p)(noisy, m)
        return jnp.sum((out["sixd"] - clean) ** 2)

    grads = jax.grad(loss)(params)
    flat = {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_leaves_with_path(grads)}
    assert all(np.all(np.isfinite(v)) for v in flat.values())
    gate = next(v for k, v in flat.items() if "visible_gate" in k)
    fc2 = next(v for k, v in flat.items() if "regressors" in k and "fc2" in k and "kernel" in k)
    assert np.all(np.abs(gate) > 0) and np.abs(fc2).max() > 0


def test_gate_visible_frames_argument_equals_the_full_result():
    rng = np.random.default_rng(5)
    start = jnp.asarray(rng.normal(size=(B, T, 6)).astype(np.float32))
    y = jnp.asarray(rng.normal(size=(B, T, 6)).astype(np.float32))
    m = jnp.asarray(_mask())
    gate = jnp.array([1.5, -1.0])
    full, full_layers = gate_visible(gate, start, m, y, [y, 2 * y])
    idx = np.array([1, 4, T - 1])
    part, part_layers = gate_visible(gate, start, m, y[:, idx], [y[:, idx], 2 * y[:, idx]], idx)
    np.testing.assert_array_equal(np.asarray(part), np.asarray(full)[:, idx])
    np.testing.assert_array_equal(np.asarray(part_layers[1]), np.asarray(full_layers[1])[:, idx])


def test_bigru_gate_closed_passes_visible_inputs():
    cfg = PoseBERTConfig(input_dim=6 * J, num_joints=J, dim=16, depth=2, num_heads=2, head_dim=8,
                         mlp_dim=32, dropout=0.0, max_len=32, arch="bigru", init_from="input",
                         visible_gate=True)
    model = build_model(cfg, nnx.Rngs(0))
    model.visible_gate[...] = jnp.array([1.0, 1e6])
    for reg in model.regressors:
        reg.fc2.kernel[...] = 0.3 * jax.random.normal(jax.random.key(0), reg.fc2.kernel.shape)
    x = np.random.default_rng(6).normal(scale=0.3, size=(B, T, 6 * J)).astype(np.float32)
    m = _mask()
    out = np.asarray(model(x, m)["sixd"])
    np.testing.assert_array_equal(out[:2][m[:2]], x[:2][m[:2]])
    assert not np.allclose(out[~m], 0.0)


def test_visible_gate_needs_input_start():
    with pytest.raises(ValueError, match="visible_gate.*init_from='input'"):
        PoseBERTConfig(visible_gate=True)


def _mid_gate_model_and_inputs(seed=7):
    """A gated model (all options on, parameters off their init) with its gate set so the test
    windows sit mid-way (0.05 < g < 0.95), and those windows: the exports must follow the blend."""
    from export_fixtures import perturbed_model
    cfg = _cfg(start_filter=3, start_filter_gate=True, noise_conditioning=True, visible_gate=True)
    model = perturbed_model(cfg, seed=seed)
    clean, noisy = _smooth_and_noisy(seed=seed, noise=0.02)
    x = np.concatenate([clean, noisy])
    m = np.concatenate([_mask(), _mask()])
    r = _np_roughness(x, m)[0]
    model.visible_gate[...] = jnp.array([0.5, float(np.median(r))])
    g = 1 / (1 + np.exp(-0.5 * (r - np.median(r))))
    assert np.sum((g > 0.05) & (g < 0.95)) >= 2
    return model, x, m


def test_numpy_forward_follows_the_gate():
    from posebert_jax.inference import export as ex
    from posebert_jax.inference import numpy_forward as npf
    import json
    model, x, m = _mid_gate_model_and_inputs()
    arrays, config = ex.make_export(model, window=T, representation="rotations")
    assert arrays["visible_gate"].shape == (2,)
    out = npf.numpy_forward(dict(arrays, config_json=json.dumps(config)), x, m)
    ref = model(x, m)
    np.testing.assert_allclose(out["sixd"], np.asarray(ref["sixd"]), atol=2e-5)


def test_torch_twin_follows_the_gate():
    pytest.importorskip("torch", reason="the PyTorch twin needs the optional 'bench' extra")
    from export_fixtures import torch_twin_outputs
    model, x, m = _mid_gate_model_and_inputs(seed=8)
    theirs = torch_twin_outputs(model, x, m)
    ours = model(x, m)
    for k in ("sixd", "layers"):
        np.testing.assert_allclose(np.asarray(ours[k]), theirs[k], atol=2e-5, err_msg=k)


def test_onnx_graph_follows_the_gate(tmp_path):
    pytest.importorskip("jax2onnx", reason="jax2onnx is the optional `onnx` extra")
    pytest.importorskip("onnxruntime", reason="onnxruntime is the optional `onnx` extra")
    from posebert_jax.inference import onnx_export as ox
    from posebert_jax.inference import export as ex
    model, x, m = _mid_gate_model_and_inputs(seed=9)
    sess = ox.onnx_session(ox.export_onnx(model, tmp_path / "m.onnx"))
    got = ox.run_onnx(sess, x, m.astype(np.float32))["rotmats"]
    assert ex.max_relative_error(got, np.asarray(model(x, m)["rotmats"])) <= 1e-4
