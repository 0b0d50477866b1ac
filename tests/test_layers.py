"""layers.py against independent references: the Linear layer's forward and its hand-written
backward against float64 NumPy and against nnx.Linear (fp32 and bf16), the unrolled Threefry
against jax.random.bits, the dropout against nnx.Dropout bit for bit, and a whole PoseBERT
built on them against the same model built on nnx.Linear / nnx.Dropout."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from posebert_jax.models import layers
from posebert_jax.models.posebert import PoseBERT
from posebert_jax.config.presets import model_preset


def _np64(x):
    return np.asarray(jnp.asarray(x, jnp.float32), np.float64)


@pytest.mark.parametrize("wgrad_copy", [False, True])
@pytest.mark.parametrize("use_bias", [True, False])
def test_dense_forward_and_gradients_match_numpy_float64(use_bias, wgrad_copy, monkeypatch):
    # both weight-gradient forms: the row-contracting dot (f32) and x^T copied first (bf16's)
    monkeypatch.setattr(layers, "_WGRAD_TN", () if wgrad_copy else ("float32",))
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 5, 7)).astype(np.float32)
    w = rng.normal(size=(7, 4)).astype(np.float32)
    b = rng.normal(size=(4,)).astype(np.float32) if use_bias else None
    g = rng.normal(size=(3, 5, 4)).astype(np.float32)

    def f(x, w, b):
        return jnp.sum(layers.dense(x, w, b, jnp.dtype(jnp.float32)) * g)

    y = layers.dense(jnp.asarray(x), jnp.asarray(w), None if b is None else jnp.asarray(b),
                     jnp.dtype(jnp.float32))
    ref = x.astype(np.float64) @ w + (0 if b is None else b)
    np.testing.assert_allclose(np.asarray(y), ref, rtol=1e-5, atol=1e-5)
    dx, dw, db = jax.grad(f, argnums=(0, 1, 2))(jnp.asarray(x), jnp.asarray(w),
                                                None if b is None else jnp.asarray(b))
    g2, x2 = g.reshape(-1, 4).astype(np.float64), x.reshape(-1, 7).astype(np.float64)
    np.testing.assert_allclose(np.asarray(dx), (g2 @ w.T).reshape(x.shape), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(dw), x2.T @ g2, rtol=1e-5, atol=1e-5)
    if use_bias:
        np.testing.assert_allclose(np.asarray(db), g2.sum(0), rtol=1e-5, atol=1e-5)
    else:
        assert db is None


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_linear_equals_nnx_linear_forward_and_gradients(dtype):
    ours = layers.Linear(24, 40, dtype=dtype, param_dtype=jnp.float32, rngs=nnx.Rngs(1))
    ref = nnx.Linear(24, 40, dtype=dtype, param_dtype=jnp.float32, rngs=nnx.Rngs(1))
    # same parameter names, shapes and initial values (export and checkpoints depend on them)
    s_ours, s_ref = nnx.state(ours, nnx.Param), nnx.state(ref, nnx.Param)
    assert jax.tree.structure(s_ours) == jax.tree.structure(s_ref)
    for a, b in zip(jax.tree.leaves(s_ours), jax.tree.leaves(s_ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    x = jax.random.normal(jax.random.key(2), (4, 16, 24))
    g = jax.random.normal(jax.random.key(3), (4, 16, 40))

    def loss(module, x):
        return jnp.sum(module(x).astype(jnp.float32) * g)

    # float64 NumPy reference of loss and gradients, on the values the layer really multiplies:
    # in bf16 its inputs, weights and the cotangent of its bf16 output are rounded to bf16 first,
    # so what is left is the rounding of one result to bf16 (<= 2^-9 relative; 2^-7 allowed) and
    # f32 accumulation
    rnd = (lambda a: _np64(jnp.asarray(a, jnp.bfloat16))) if dtype == "bfloat16" else _np64
    k, b = rnd(ref.kernel[...]), rnd(ref.bias[...])
    x64, g64 = rnd(x).reshape(-1, 24), rnd(g).reshape(-1, 40)
    want = {"y": x64 @ k + b, "dx": g64 @ k.T, "dk": x64.T @ g64, "db": g64.sum(0)}
    tol = dict(rtol=1e-5, atol=1e-4) if dtype == "float32" else dict(rtol=2 ** -7, atol=1e-5)
    for m in (ours, ref):
        y = m(x)
        assert y.dtype == jnp.dtype(dtype)
        np.testing.assert_allclose(_np64(y).reshape(-1, 40), want["y"], **tol)
        gm, gx = nnx.grad(loss, argnums=(0, 1))(m, x)
        assert gm["kernel"][...].dtype == jnp.float32 and gx.dtype == jnp.float32
        np.testing.assert_allclose(_np64(gx).reshape(-1, 24), want["dx"], **tol)
        np.testing.assert_allclose(_np64(gm["kernel"][...]), want["dk"], **tol)
        if dtype == "float32":
            np.testing.assert_allclose(_np64(gm["bias"][...]), want["db"], **tol)
        else:  # a sum of 64 bf16 cotangents, reduced in bf16: the pairwise-summation bound
            bound = np.ceil(np.log2(len(g64))) * 2 ** -8 * np.abs(g64).sum(0)
            assert np.all(np.abs(_np64(gm["bias"][...]) - want["db"]) <= bound)
    if dtype == "float32":  # and ours equals nnx.Linear to float rounding
        np.testing.assert_allclose(np.asarray(ours(x)), np.asarray(ref(x)), rtol=1e-6, atol=1e-5)


@pytest.mark.parametrize("shape", [(32, 16, 512), (7, 5), (3,), (1, 1)])
def test_threefry_bits_equal_jax_random_bits(shape):
    for seed in (0, 1, 2 ** 31 + 5):
        key = jax.random.fold_in(jax.random.key(seed), 17)
        np.testing.assert_array_equal(np.asarray(layers.threefry_bits(key, shape)),
                                      np.asarray(jax.random.bits(key, shape)))


def test_threefry_hash_known_answer():
    # Random123's published known-answer vectors for threefry2x32 (20 rounds)
    cases = [((0, 0), (0, 0), (0x6B200159, 0x99BA4EFE)),
             ((0xFFFFFFFF, 0xFFFFFFFF), (0xFFFFFFFF, 0xFFFFFFFF), (0x1CB996FC, 0xBB002BE7)),
             ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0))]
    for (k0, k1), (x0, x1), want in cases:
        u = lambda v: jnp.asarray(v, jnp.uint32)
        got = layers.threefry2x32(u(k0), u(k1), u(x0), u(x1))
        assert (int(got[0]), int(got[1])) == want


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_dropout_equals_nnx_dropout_bit_for_bit(dtype):
    drop = nnx.Dropout(0.1)
    x = jax.random.normal(jax.random.key(1), (4, 16, 64)).astype(dtype)
    fast = jax.jit(lambda x, k: layers.dropout(drop, x, k))
    slow = jax.jit(lambda x, k: drop(x, deterministic=False, rngs=k))
    for i in range(3):
        k = jax.random.fold_in(jax.random.key(5), i)
        out = fast(x, k)
        assert out.dtype == dtype
        np.testing.assert_array_equal(np.asarray(out, np.float32), np.asarray(slow(x, k), np.float32))
    kept = np.asarray(fast(jnp.ones((256, 256)), jax.random.key(0)))
    assert set(np.unique(kept)) <= {0.0, np.float32(1 / 0.9)}
    assert abs((kept == 0).mean() - 0.1) < 0.005
    # no key: identity; other key kinds: nnx.Dropout itself
    np.testing.assert_array_equal(np.asarray(layers.dropout(drop, x, None)), np.asarray(x))
    rbg = jax.random.key(0, impl="rbg")
    np.testing.assert_array_equal(np.asarray(layers.dropout(drop, x, rbg), np.float32),
                                  np.asarray(drop(x, deterministic=False, rngs=rbg), np.float32))


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_posebert_on_these_layers_equals_posebert_on_nnx_layers(dtype):
    cfg = model_preset("tiny", dtype=dtype, init_from="input", start_filter=3,
                       start_filter_gate=True, noise_conditioning=True)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(3, 12, cfg.input_dim)), jnp.float32)
    mask = jnp.asarray(rng.random((3, 12)) > 0.2)
    key = jax.random.key(7)

    def loss_and_grads(model):
        graphdef, params = nnx.split(model, nnx.Param)

        def loss(p):
            out = nnx.merge(graphdef, p)(x, mask, dropout_key=key)
            return jnp.sum(out["sixd"] ** 2) + jnp.sum(out["layers"] ** 2)
        return jax.jit(jax.value_and_grad(loss))(params)

    fast = loss_and_grads(PoseBERT(cfg, rngs=nnx.Rngs(0)))
    with layers.nnx_reference():
        slow_model = PoseBERT(cfg, rngs=nnx.Rngs(0))
        assert all(type(m) is nnx.Linear for m in (
            slow_model.embed, slow_model.blocks[0].ff.fc1, slow_model.regressors[0].fc2))
        slow = loss_and_grads(slow_model)
    tol = 1e-5 if dtype == "float32" else 3e-2
    np.testing.assert_allclose(float(fast[0]), float(slow[0]), rtol=tol)
    scale = max(float(jnp.max(jnp.abs(g))) for g in jax.tree.leaves(slow[1]))
    for a, b in zip(jax.tree.leaves(fast[1]), jax.tree.leaves(slow[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=tol * scale, rtol=tol)
