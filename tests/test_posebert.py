"""Tests for posebert_jax/models/posebert.py against independent references (NumPy forward, hand counts)."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from posebert_jax.config.presets import model_preset as preset
from posebert_jax.config.presets import names as preset_names
from posebert_jax.models.build import count_params
from posebert_jax.models.posebert import PoseBERT
from posebert_jax.models.signal import fill_nearest_visible
from posebert_jax.config.sections import PoseBERTConfig

B, T = 2, 8


def tiny(**kw):
    return preset("tiny", **kw)


def make(cfg, seed=0):
    return PoseBERT(cfg, rngs=nnx.Rngs(seed))


def rand_inputs(cfg, seed=0, b=B, t=T):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(b, t, cfg.input_dim)).astype(np.float32)
    m = np.ones((b, t), np.float32)
    m[0, [2, 3, 7]] = 0.0
    m[1, [0]] = 0.0
    return x, m


def randomise_regressor_outputs(model, scale=0.3, seed=1):
    """The last regressor layers start ~0; give them real weights so outputs depend on x."""
    rng = np.random.default_rng(seed)
    for reg in list(model.regressors) + list(getattr(model, "transl_regressors", [])):
        k = reg.fc2.kernel
        k[...] = jnp.asarray(rng.normal(scale=scale, size=k.shape), jnp.float32)


# ---------------------------------------------------------------------------------------------
# Independent NumPy references
# ---------------------------------------------------------------------------------------------

def np_gram_schmidt(sixd):
    m = sixd.reshape(*sixd.shape[:-1], 3, 2).astype(np.float64)
    a, b = m[..., 0], m[..., 1]
    c1 = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - (c1 * b).sum(-1, keepdims=True) * c1
    c2 = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.stack([c1, c2, np.cross(c1, c2)], axis=-1)


def np_layernorm(x, p, eps=1e-5):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def np_gelu(x):
    from scipy.special import erf
    return 0.5 * x * (1.0 + erf(x / np.sqrt(2.0)))


def np_forward(params, cfg, x, mask):
    """Eval-mode PoseBERT written from the paper + official layout, float64, per-sequence loops."""
    P = jax.tree.map(lambda a: np.asarray(a, np.float64), nnx.to_pure_dict(params))
    lin = lambda p, v: v @ p["kernel"] + (p["bias"] if "bias" in p else 0.0)  # noqa: E731
    H, Dh, J = cfg.num_heads, cfg.head_dim, cfg.num_joints
    outs = []
    for b in range(x.shape[0]):
        vis = mask[b] > 0.5
        e = np.where(vis[:, None], lin(P["embed"], x[b]), P["mask_token"][None])
        h = e + P["pos_embedding"][0, : x.shape[1]]
        y = np.tile(np.tile([1.0, 0, 0, 1.0, 0, 0], J), (x.shape[1], 1))
        for l in range(cfg.depth):
            blk = P["blocks"][l]
            z = np_layernorm(h, blk["attn_norm"])
            qkv = z @ blk["attn"]["to_qkv"]["kernel"]          # [q | k | v], each (head, dim)
            q, k, v = np.split(qkv, 3, axis=-1)
            heads = []
            for i in range(H):
                sl = slice(i * Dh, (i + 1) * Dh)
                s = q[:, sl] @ k[:, sl].T / math.sqrt(Dh)
                s[:, ~vis] = -np.inf                            # masked frames as keys
                a = np.exp(s - s.max(-1, keepdims=True))
                heads.append((a / a.sum(-1, keepdims=True)) @ v[:, sl])
            h = h + lin(blk["attn"]["to_out"], np.concatenate(heads, -1))
            z = np_layernorm(h, blk["ff_norm"])
            h = h + lin(blk["ff"]["fc2"], np_gelu(lin(blk["ff"]["fc1"], z)))
            reg = P["regressors"][0 if cfg.share_regressor else l]
            zin = np.concatenate([np_layernorm(h, reg["norm"]), y], -1)
            y = y + lin(reg["fc2"], np_gelu(lin(reg["fc1"], zin)))
        outs.append(y)
    return np.stack(outs)


def hand_param_count(cfg):
    D, inner, out = cfg.dim, cfg.num_heads * cfg.head_dim, 6 * cfg.num_joints
    ln = 2 * D
    block = ln + D * 3 * inner + (inner * D + D) + ln + (D * cfg.mlp_dim + cfg.mlp_dim) + (
        cfg.mlp_dim * D + D)
    reg = lambda o: ln + ((D + o) * cfg.mlp_dim + cfg.mlp_dim) + (cfg.mlp_dim * o + o)  # noqa
    n_reg = 1 if cfg.share_regressor or cfg.regressor_at_end else cfg.depth
    pe = cfg.max_len * D if cfg.pos_encoding == "learned" else 0
    total = (cfg.input_dim * D + D) + D + pe + cfg.depth * block + n_reg * reg(out)
    if cfg.predict_translation:
        total += n_reg * reg(3)
    if cfg.start_filter:
        total += cfg.start_filter + (2 if cfg.start_filter_gate else 0)  # taps (+ gate a, b)
    if cfg.noise_conditioning:
        total += 2 * D  # Linear(1, D)
    if cfg.visible_gate:
        total += 2  # slope and threshold of the gate
    return total


# ---------------------------------------------------------------------------------------------
# Shapes and parameter counts
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", preset_names())
def test_preset_shapes_abstract(name):
    cfg = preset(name)
    x = jax.ShapeDtypeStruct((3, 16, cfg.input_dim), jnp.float32)
    m = jax.ShapeDtypeStruct((3, 16), jnp.float32)
    out = jax.eval_shape(lambda x, m: make(cfg)(x, m), x, m)  # no compute, no real init
    J = cfg.num_joints
    assert out["sixd"].shape == (3, 16, 6 * J)
    assert out["rotmats"].shape == (3, 16, J, 3, 3)
    assert out["layers"].shape == (cfg.depth, 3, 16, 6 * J)
    abstract = nnx.eval_shape(lambda: make(cfg))
    assert count_params(abstract) == hand_param_count(cfg)


def test_smpl_param_count_matches_paper():
    # By hand: emb 144*512+512; mask 512; PE 1024*512; 4 x (LN 1024 + qkv 512*1536 +
    # out 512*512+512 + LN 1024 + FF 2*(512*512+512)); regressor LN 1024 + 656*512+512 + 512*144+144
    expected = (74_240 + 512 + 524_288 + 4 * (1024 + 786_432 + 262_656 + 1024 + 525_312)
                + (1024 + 336_384 + 73_872))
    n = count_params(nnx.eval_shape(lambda: make(preset("smpl"))))
    assert n == expected == 7_316_112
    assert abs(n - 7.3e6) / 7.3e6 < 0.01


@pytest.mark.parametrize("kw", [dict(share_regressor=False), dict(regressor_at_end=True),
                                dict(pos_encoding="sine"), dict(predict_translation=True),
                                dict(predict_translation=True, share_regressor=False),
                                dict(init_from="input", visible_gate=True)])
def test_variant_param_counts(kw):
    cfg = tiny(**kw)
    assert count_params(make(cfg)) == hand_param_count(cfg)


def test_state_holds_only_params():
    model = make(tiny())
    _, state = nnx.split(model)
    assert len(jax.tree.leaves(state)) == len(jax.tree.leaves(nnx.state(model, nnx.Param)))


# ---------------------------------------------------------------------------------------------
# Forward pass against the NumPy reference
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("share", [True, False])
def test_forward_matches_numpy_reference(share):
    cfg = tiny(share_regressor=share)
    model = make(cfg)
    randomise_regressor_outputs(model)
    x, m = rand_inputs(cfg)
    out = model(x, m)
    ref = np_forward(nnx.state(model, nnx.Param), cfg, x.astype(np.float64), m)
    np.testing.assert_allclose(np.asarray(out["sixd"]), ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out["rotmats"]), np_gram_schmidt(ref.reshape(B, T, 4, 6)),
                               atol=1e-4)
    np.testing.assert_array_equal(np.asarray(out["layers"][-1]), np.asarray(out["sixd"]))


# ---------------------------------------------------------------------------------------------
# Masking
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("init_from, extra", [
    ("mean", {}), ("input", {}), ("input", dict(init_fill="linear", start_filter=5)),
    ("input", dict(init_fill="linear", start_filter=5, start_filter_gate=True,
                   noise_conditioning=True))])
def test_masked_frame_content_never_reaches_outputs(init_from, extra):
    cfg = tiny(init_from=init_from, predict_translation=True, **extra)
    model = make(cfg)
    randomise_regressor_outputs(model)
    x, m = rand_inputs(cfg)
    x2 = x.copy()
    x2[m == 0] = 1e3 * np.random.default_rng(5).normal(size=x2[m == 0].shape)
    x3 = x.copy()
    x3[0, 2] = np.nan
    x3[0, 3] = np.inf
    key = jax.random.key(3)
    for kwargs in ({}, {"dropout_key": key}):
        ref = model(x, m, **kwargs)
        for xx in (x2, x3):
            out = model(xx, m, **kwargs)
            for k in ref:
                np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(ref[k]), err_msg=k)
    # ... while a visible frame's content does matter.
    x4 = x.copy()
    x4[0, 4] += 1.0
    assert not np.allclose(np.asarray(model(x4, m)["sixd"]), np.asarray(model(x, m)["sixd"]))


def test_grads_finite_with_nan_in_masked_frames():
    cfg = tiny(init_from="input")
    model = make(cfg)
    graphdef, params = nnx.split(model)
    x, m = rand_inputs(cfg)
    x[m == 0] = np.nan
    loss = lambda p: jnp.sum(nnx.merge(graphdef, p)(x, m)["rotmats"] ** 2)  # noqa: E731
    grads = jax.grad(loss)(params)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))


def test_all_frames_masked_is_finite():
    for cfg in (tiny(), tiny(init_from="input", mean_pose=tuple(np.linspace(0.1, 1, 24)))):
        model = make(cfg)
        x, _ = rand_inputs(cfg)
        m = np.zeros((B, T), np.float32)
        out = model(x, m, dropout_key=jax.random.key(0))
        assert all(np.all(np.isfinite(np.asarray(v))) for v in out.values())
        graphdef, params = nnx.split(model)
        grads = jax.grad(lambda p: jnp.sum(nnx.merge(graphdef, p)(x, m)["sixd"]))(params)
        assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))


def test_bool_and_float_masks_agree():
    cfg = tiny()
    model = make(cfg)
    x, m = rand_inputs(cfg)
    np.testing.assert_array_equal(np.asarray(model(x, m)["sixd"]),
                                  np.asarray(model(x, m > 0.5)["sixd"]))


# ---------------------------------------------------------------------------------------------
# Starting point of the regression
# ---------------------------------------------------------------------------------------------

def zero_regressors(model):
    for reg in list(model.regressors) + list(getattr(model, "transl_regressors", [])):
        reg.fc2.kernel[...] = jnp.zeros_like(reg.fc2.kernel[...])
        reg.fc2.bias[...] = jnp.zeros_like(reg.fc2.bias[...])


@pytest.mark.parametrize("kw", [dict(), dict(share_regressor=False), dict(regressor_at_end=True),
                                dict(regressor_iters=2)])
def test_mean_pose_returned_when_regressors_zeroed(kw):
    rng = np.random.default_rng(0)
    mean = rng.normal(size=24)
    mean_t = (0.1, -0.2, 0.3)
    cfg = tiny(mean_pose=tuple(mean), mean_transl=mean_t, predict_translation=True, **kw)
    model = make(cfg)
    zero_regressors(model)
    x, m = rand_inputs(cfg)
    out = model(x, m, dropout_key=jax.random.key(1))
    np.testing.assert_allclose(np.asarray(out["sixd"]), np.broadcast_to(mean, (B, T, 24)),
                               rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(out["rotmats"]),
                               np.broadcast_to(np_gram_schmidt(mean.reshape(4, 6)),
                                               (B, T, 4, 3, 3)), atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["transl_params"]),
                               np.broadcast_to(mean_t, (B, T, 3)), atol=1e-6)


def test_default_start_is_identity_rotation():
    model = make(tiny())
    zero_regressors(model)
    x, m = rand_inputs(tiny())
    R = np.asarray(model(x, m)["rotmats"])
    np.testing.assert_allclose(R, np.broadcast_to(np.eye(3), R.shape), atol=1e-6)


def test_init_from_input_fills_masked_from_nearest_visible():
    cfg = tiny(init_from="input", input_dim=30)  # extra 6 features after the 4 joints' 6D
    model = make(cfg)
    zero_regressors(model)
    x, m = rand_inputs(cfg)
    x[1] = 0.0
    m[1] = 0.0  # no visible frame at all -> identity fallback
    out = np.asarray(model(x, m)["sixd"])
    # fill_nearest_visible itself is checked against a loop reference in test_signal.py
    ref = fill_nearest_visible(x[..., :24], m > 0.5, np.tile([1.0, 0, 0, 1.0, 0, 0], 4))
    np.testing.assert_allclose(out, ref, atol=1e-6)


def test_start_filter_starts_near_identity_and_learns():
    cfg = tiny(init_from="input", start_filter=5)
    model = make(cfg)
    w = np.asarray(jax.nn.softmax(model.start_filter_logits[...]))
    assert w.argmax() == 2 and w[2] > 0.9 and np.isclose(w.sum(), 1.0)
    x, m = rand_inputs(cfg)

    def loss(model):
        return jnp.sum(model(x, m)["sixd"] ** 2)

    grads = nnx.grad(loss)(model)
    assert np.any(np.asarray(grads.start_filter_logits[...]) != 0)


# ---------------------------------------------------------------------------------------------
# Outputs, dropout, jit
# ---------------------------------------------------------------------------------------------

def test_rotmats_orthonormal():
    cfg = tiny()
    model = make(cfg)
    randomise_regressor_outputs(model, scale=1.0)
    x, m = rand_inputs(cfg)
    R = np.asarray(model(x, m)["rotmats"], np.float64)
    assert np.abs(R[..., 0, 0] - 1).max() > 0.1  # far from identity: a real test
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)


def test_dropout_key_semantics():
    cfg = tiny(dropout=0.3)
    model = make(cfg)
    randomise_regressor_outputs(model)
    x, m = rand_inputs(cfg)
    a, b = model(x, m)["sixd"], model(x, m)["sixd"]
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    k1, k2 = jax.random.key(1), jax.random.key(2)
    d1, d1b, d2 = (model(x, m, dropout_key=k)["sixd"] for k in (k1, k1, k2))
    np.testing.assert_array_equal(np.asarray(d1), np.asarray(d1b))
    assert not np.allclose(np.asarray(d1), np.asarray(d2))
    assert not np.allclose(np.asarray(d1), np.asarray(a))
    # Raw uint32 keys work too; dropout=0 with a key is the deterministic model.
    model(x, m, dropout_key=jax.random.PRNGKey(0))
    m0 = make(tiny(dropout=0.0))
    np.testing.assert_array_equal(np.asarray(m0(x, m, dropout_key=k1)["sixd"]),
                                  np.asarray(m0(x, m)["sixd"]))


def test_jit_split_merge_and_grad():
    cfg = tiny(dropout=0.2, predict_translation=True)
    model = make(cfg)
    graphdef, params = nnx.split(model)
    x, m = rand_inputs(cfg)

    @jax.jit
    def step(params, x, m, key):
        def loss(p):
            out = nnx.merge(graphdef, p)(x, m, dropout_key=key)
            return jnp.mean(out["rotmats"] ** 2) + jnp.mean(out["transl_params"] ** 2)
        return jax.value_and_grad(loss)(params)

    key = jax.random.key(0)
    val, grads = step(params, x, m, key)
    assert np.isfinite(float(val))
    assert jax.tree.structure(grads) == jax.tree.structure(params)
    eager = nnx.merge(graphdef, params)(x, m, dropout_key=key)
    jitted = jax.jit(lambda p: nnx.merge(graphdef, p)(x, m, dropout_key=key))(params)
    for k in eager:
        np.testing.assert_allclose(np.asarray(jitted[k]), np.asarray(eager[k]), atol=1e-5)


@pytest.mark.parametrize("kw", [dict(regressor_at_end=True, regressor_iters=3),
                                dict(share_regressor=False, regressor_iters=2),
                                dict(pos_encoding="sine"), dict(dtype="bfloat16")])
def test_variants_run(kw):
    cfg = tiny(**kw)
    model = make(cfg)
    x, m = rand_inputs(cfg)
    out = model(x, m, dropout_key=jax.random.key(0))
    n_layers = kw.get("regressor_iters", 1) if kw.get("regressor_at_end") else cfg.depth
    assert out["layers"].shape == (n_layers, B, T, 24)
    assert out["sixd"].dtype == jnp.float32 and out["rotmats"].shape == (B, T, 4, 3, 3)
    assert np.all(np.isfinite(np.asarray(out["rotmats"])))
    if cfg.pos_encoding == "sine":
        assert not hasattr(model, "pos_embedding")
        # Fixed PE: longer sequences than max_len are fine.
        long = model(np.zeros((1, 80, 24), np.float32), np.ones((1, 80)))
        assert long["sixd"].shape == (1, 80, 24)


@pytest.mark.parametrize("kw", [dict(), dict(regressor_at_end=True, regressor_iters=2),
                                dict(share_regressor=False, regressor_iters=2),
                                dict(predict_translation=True),
                                dict(init_from="input", init_fill="linear", start_filter=3,
                                     start_filter_gate=True, noise_conditioning=True)])
@pytest.mark.parametrize("frames", [(T - 1,), (2, T - 1), (0, 3, 5)])
def test_frames_argument_equals_full_outputs_at_those_frames(kw, frames):
    """frames=... computes only some frames (the streaming fast path); each output equals the
    full forward's at the same frames, masked frames (2, 3 of sequence 0) included."""
    cfg = tiny(**kw)
    model = make(cfg)
    x, m = rand_inputs(cfg)
    full = jax.jit(lambda x, m: model(x, m))(x, m)
    part = jax.jit(lambda x, m: model(x, m, frames=frames))(x, m)
    idx = np.asarray(frames)
    assert set(part) == set(full)
    for k in full:
        ref = np.asarray(full[k])[:, :, idx] if k.startswith("layers") else np.asarray(full[k])[:, idx]
        assert part[k].shape == ref.shape, k
        np.testing.assert_allclose(np.asarray(part[k]), ref, atol=2e-5, err_msg=k)


# ---------------------------------------------------------------------------------------------
# Config
# ---------------------------------------------------------------------------------------------

def test_config_round_trip_and_errors():
    cfg = tiny(mean_pose=list(np.arange(24.0)))
    assert isinstance(cfg.mean_pose, tuple) and hash(cfg)
    assert PoseBERTConfig.from_dict(cfg.to_dict()) == cfg
    d = cfg.to_dict()
    d["mean_pose"] = list(d["mean_pose"])  # as after JSON
    assert PoseBERTConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="unknown"):
        PoseBERTConfig.from_dict({**cfg.to_dict(), "dimm": 3})
    with pytest.raises(ValueError, match="preset"):
        preset("nope")
    assert dataclasses.replace(cfg, depth=3).depth == 3


def test_bad_call_shapes():
    cfg = tiny()
    model = make(cfg)
    with pytest.raises(ValueError, match="inputs"):
        model(np.zeros((2, 8, 5), np.float32), np.ones((2, 8)))
    with pytest.raises(ValueError, match="mask"):
        model(np.zeros((2, 8, 24), np.float32), np.ones((2, 7)))
    with pytest.raises(ValueError, match="max_len"):
        model(np.zeros((1, 65, 24), np.float32), np.ones((1, 65)))
