"""Tests for posebert_jax/models/signal.py against loop / NumPy references."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from posebert_jax.models.signal import (fill_linear_visible, fill_nearest_visible,
                                        sine_positional_encoding, temporal_filter,
                                        window_roughness)


def np_fill_nearest(values, visible, fallback):
    out = np.array(values, copy=True)
    for b in range(values.shape[0]):
        idx = np.flatnonzero(visible[b])
        for t in range(values.shape[1]):
            if idx.size == 0:
                out[b, t] = fallback
            else:  # earliest among the closest
                out[b, t] = values[b, idx[np.argmin(np.abs(idx - t))]]
    return out


def test_fill_nearest_visible_matches_loop_reference():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(5, 11, 3)).astype(np.float32)
    vis = rng.random((5, 11)) < 0.4
    vis[0] = False
    vis[1] = [0, 0, 1, 0, 1, 0, 0, 0, 1, 0, 0]  # ties at t=3 and t=6 -> earlier frame
    fb = np.array([7.0, 8.0, 9.0], np.float32)
    np.testing.assert_array_equal(np.asarray(fill_nearest_visible(v, vis, fb)),
                                  np_fill_nearest(v, vis, fb))
    got = np.asarray(fill_nearest_visible(v, vis, fb))
    np.testing.assert_array_equal(got[1, 3], v[1, 2])
    np.testing.assert_array_equal(got[1, 6], v[1, 4])


def test_fill_linear_visible_matches_numpy_interp():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(4, 12, 3)).astype(np.float32)
    vis = rng.random((4, 12)) < 0.5
    vis[0] = False
    vis[1] = [0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 0, 0]
    fb = np.array([7.0, 8.0, 9.0], np.float32)
    got = np.asarray(fill_linear_visible(v, vis, fb))
    t = np.arange(12)
    for b in range(4):
        if not vis[b].any():
            np.testing.assert_array_equal(got[b], np.broadcast_to(fb, (12, 3)))
            continue
        # np.interp holds the end values constant beyond the first / last visible frame.
        ref = np.stack([np.interp(t, t[vis[b]], v[b, vis[b], c]) for c in range(3)], -1)
        np.testing.assert_allclose(got[b], ref, atol=1e-5)


def test_temporal_filter_matches_numpy_convolution():
    rng = np.random.default_rng(2)
    v = rng.normal(size=(2, 10, 3)).astype(np.float32)
    w = np.array([0.1, 0.2, 0.4, 0.2, 0.1], np.float32)
    got = np.asarray(temporal_filter(jnp.asarray(v), jnp.asarray(w)))
    padded = np.concatenate([v[:, :1].repeat(2, 1), v, v[:, -1:].repeat(2, 1)], 1)
    ref = np.stack([[np.convolve(padded[b, :, c], w[::-1], mode="valid") for c in range(3)]
                    for b in range(2)]).transpose(0, 2, 1)
    np.testing.assert_allclose(got, ref, atol=1e-6)


def test_window_roughness_matches_numpy_and_ignores_masked_frames():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(2, 9, 6)).astype(np.float32)
    vis = np.ones((2, 9), bool)
    vis[1, 4] = False
    got = np.asarray(window_roughness(jnp.asarray(v), jnp.asarray(vis)))
    d2 = v[:, 2:] - 2 * v[:, 1:-1] + v[:, :-2]
    per = (d2 ** 2).mean(-1)
    keep = [t for t in range(7) if 4 not in (t, t + 1, t + 2)]
    np.testing.assert_allclose(got, np.log([per[0].mean() + 1e-8, per[1, keep].mean() + 1e-8]),
                               rtol=1e-5)
    smooth = np.linspace(0, 1, 9, dtype=np.float32)[None, :, None].repeat(6, -1)
    assert float(window_roughness(jnp.asarray(smooth), jnp.ones((1, 9), bool))[0]) < -15


def test_sine_encoding_formula():
    pe = sine_positional_encoding(10, 8)
    for pos in (0, 3, 9):
        for i in range(4):
            w = 1.0 / 10000 ** (2 * i / 8)
            assert pe[pos, 2 * i] == pytest.approx(math.sin(pos * w), abs=1e-6)
            assert pe[pos, 2 * i + 1] == pytest.approx(math.cos(pos * w), abs=1e-6)
