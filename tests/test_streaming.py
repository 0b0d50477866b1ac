"""Streaming refinement equals the offline model on each window's last (and future) frame."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from posebert_jax.models.build import build_model
from posebert_jax.config.sections import PoseBERTConfig
from posebert_jax.inference.streaming import StreamingRefiner

J, T = 3, 8


def _model(arch):
    cfg = PoseBERTConfig(input_dim=6 * J, num_joints=J, dim=16, depth=2, num_heads=2, head_dim=8,
                         mlp_dim=32, dropout=0.0, max_len=16, init_from="input",
                         init_fill="linear", arch=arch)
    graphdef, params = nnx.split(build_model(cfg, nnx.Rngs(0)))

    def apply_fn(p, inputs, mask, **kw):
        return nnx.merge(graphdef, p)(inputs, mask, **kw)
    return apply_fn, params


def _rotations(n, seed=0):
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(seed)
    rv = np.cumsum(rng.normal(0, 0.1, (n, J, 3)), 0)
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(n, J, 3, 3).astype(np.float32)


@pytest.mark.parametrize("arch,horizon,selects", [("posebert", 0, False), ("posebert", 3, False),
                                                  ("posebert", 0, True), ("posebert", 3, True),
                                                  ("bigru", 2, False)])
def test_stream_equals_offline_windows(arch, horizon, selects):
    apply_fn, params = _model(arch)
    stream = StreamingRefiner(apply_fn, params, window=T, input_dim=6 * J, num_joints=J,
                              horizon=horizon, selects_frames=selects)
    n = 20
    R = _rotations(n)
    missing = {4, 5, 11, 17}
    offline = jax.jit(apply_fn)
    n_obs = T - horizon
    x_all = R[:, :, :, :2].reshape(n, 6 * J)
    for t in range(n):
        cur, fut = stream.push(None if t in missing else R[t])
        # The offline window: the last n_obs frames (masked padding before the start), then
        # `horizon` mask tokens.
        lo = t - n_obs + 1
        x = np.zeros((T, 6 * J), np.float32)
        m = np.zeros(T, np.float32)
        for k in range(n_obs):
            s = lo + k
            if s >= 0 and s not in missing:
                x[k], m[k] = x_all[s], 1.0
        out = np.asarray(offline(params, jnp.asarray(x[None]), jnp.asarray(m[None]))["rotmats"][0])
        np.testing.assert_allclose(cur, out[T - 1 - horizon], atol=2e-5, err_msg=f"t={t}")
        if horizon:
            np.testing.assert_allclose(fut, out[T - 1], atol=2e-5, err_msg=f"t={t}")
        else:
            assert fut is None
    # reset forgets the past: the first push again equals a window holding one frame.
    stream.reset()
    cur, _ = stream.push(R[0])
    x = np.zeros((T, 6 * J), np.float32)
    m = np.zeros(T, np.float32)
    x[n_obs - 1], m[n_obs - 1] = x_all[0], 1.0
    out = np.asarray(offline(params, jnp.asarray(x[None]), jnp.asarray(m[None]))["rotmats"][0])
    np.testing.assert_allclose(cur, out[T - 1 - horizon], atol=2e-5)


def test_stream_compiles_once_and_rejects_bad_frames():
    apply_fn, params = _model("posebert")
    calls = []

    def counting(p, i, m):
        calls.append(1)  # runs only while tracing
        return apply_fn(p, i, m)
    stream = StreamingRefiner(counting, params, window=T, input_dim=6 * J, num_joints=J)
    R = _rotations(12)
    for t in range(12):
        stream.push(R[t] if t % 3 else None)
    nan = R[0].copy()
    nan[0, 0, 0] = np.nan
    stream.push(nan)  # NaN = missing, same compiled step
    assert len(calls) == 1
    with pytest.raises(ValueError, match=r"\(3, 3, 3\)"):
        stream.push(np.zeros((J + 1, 3, 3)))
    with pytest.raises(ValueError, match="horizon"):
        StreamingRefiner(apply_fn, params, window=T, input_dim=6 * J, num_joints=J, horizon=T)


def test_from_trainer_matches_trainer_predict(tmp_path):
    from motion_fixtures import write_tiny_store

    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.data.store import MotionStore
    from posebert_jax.training.train import Trainer
    from posebert_jax.data.derived import resolve_model_config
    store_path = write_tiny_store(tmp_path / "tiny")
    cfg = apply_overrides(load_config("tiny"), [f"data.store={store_path!r}", "data.window=6"])
    trainer = Trainer(cfg, resolve_model_config(cfg, MotionStore.open(store_path)))
    params = trainer.init_state().params
    stream = StreamingRefiner.from_trainer(trainer, params)
    R = np.tile(_rotations(6, seed=1)[:, :1], (1, 4, 1, 1))   # tiny preset: 4 joints
    for t in range(6):
        cur, _ = stream.push(R[t])
    x = R[:, :, :, :2].reshape(1, 6, 24)
    ref = trainer.predict(params, jnp.asarray(x), jnp.ones((1, 6)))["rotmats"][0, -1]
    np.testing.assert_allclose(cur, np.asarray(ref), atol=2e-5)


@pytest.mark.parametrize("bad", ["huge", "zero", "scaled", "reflection"])
def test_a_frame_that_is_not_a_rotation_is_missing_and_counted(bad):
    """The same stream with the bad frame pushed and with None pushed in its place: equal
    outputs at every step after it (and no NaN), and the bad frame counted."""
    apply_fn, params = _model("posebert")
    R = _rotations(12, seed=3)
    frame = {"huge": np.full((J, 3, 3), 1e30), "zero": np.zeros((J, 3, 3)),
             "scaled": 1.5 * R[5], "reflection": -R[5]}[bad]
    outs = []
    for replaced in (frame, None):
        stream = StreamingRefiner(apply_fn, params, window=T, input_dim=6 * J, num_joints=J)
        seq = []
        for t in range(12):
            seq.append(stream.push(replaced if t == 5 else R[t])[0])
        outs.append(np.stack(seq))
        counted = stream.rejected_frames
        if replaced is not None:
            assert counted == 1
        else:
            assert counted == 0
    assert np.all(np.isfinite(outs[0]))
    np.testing.assert_allclose(outs[0], outs[1], atol=1e-6)
    # A rotation within float32 rounding is observed, as offline refine takes it.
    stream = StreamingRefiner(apply_fn, params, window=T, input_dim=6 * J, num_joints=J)
    stream.push(R[0] * (1 + 1e-6))
    assert stream.rejected_frames == 0


def test_a_non_orthonormal_sixd_input_is_missing_for_rotation_models():
    apply_fn, params = _model("posebert")
    stream = StreamingRefiner(apply_fn, params, window=T, input_dim=6 * J, num_joints=J)
    x = _rotations(1)[0][:, :, :2].reshape(-1) * 3.0
    cur, _ = stream.push_input(x)
    assert stream.rejected_frames == 1 and np.all(np.isfinite(cur))
    stream.reset()
    assert stream.rejected_frames == 0
