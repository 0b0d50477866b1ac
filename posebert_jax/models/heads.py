"""What every sequence model here (PoseBERT, the bi-GRU baseline) has around its token mixer:
the starting pose, the iterative pose regressor(s), the noise conditioning, the visible-frame
gate, the translation branch and the output dict.

`PoseHeads` is their common base: a subclass builds its embedding and token mixer, then calls
`init_heads`, which adds the shared parameters under the same names in both models
(`regressors/0/fc1/kernel`, `start_filter_logits`, `visible_gate`, ...), so checkpoints, the
exports and the NumPy forward see one layout.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from posebert_jax.config.sections import PoseBERTConfig
from posebert_jax.maths.rotations import sixd_to_rotmat
from posebert_jax.models.layers import DropoutKeys, dropout, layer_norm, linear
# Looked up here at trace time: the ONNX export swaps these three for variants it can trace
# with a symbolic window length.
from posebert_jax.models.signal import (channel_roughness, extrapolate_ends, fill_linear_visible,
                                        fill_nearest_visible, temporal_filter, window_roughness)

__all__ = ["PoseHeads", "Regressor", "identity_sixd", "mean_pose", "mean_translation",
           "translation_start", "gate_visible", "pose_outputs"]


def identity_sixd(num_joints: int) -> np.ndarray:
    """(num_joints * 6,) float32: the identity rotation's 6D per joint, R[:, :2].reshape(6)."""
    return np.tile(np.array([1.0, 0.0, 0.0, 1.0, 0.0, 0.0], np.float32), num_joints)


def mean_pose(cfg: PoseBERTConfig) -> np.ndarray:
    """(J * 6,) the starting pose of init_from="mean" and the fill of windows with no visible
    frame: cfg.mean_pose, else the identity rotation per joint (a zero 6D vector would be a
    degenerate rotation)."""
    return (np.asarray(cfg.mean_pose, np.float32) if cfg.mean_pose is not None
            else identity_sixd(cfg.num_joints))


def mean_translation(cfg: PoseBERTConfig) -> np.ndarray:
    """(3,) the starting (x2d, y2d, nearness) of the translation branch: cfg.mean_transl, else 0."""
    return (np.zeros(3, np.float32) if cfg.mean_transl is None
            else np.asarray(cfg.mean_transl, np.float32))


def translation_start(cfg: PoseBERTConfig, B: int, T: int):
    """(B, T, 3) starting (x2d, y2d, nearness) of every frame: `mean_translation(cfg)`."""
    return jnp.broadcast_to(jnp.asarray(mean_translation(cfg)), (B, T, 3))


def gate_visible(gate, start, visible, y, layers, frames=None):
    """The `visible_gate`: visible frames' estimates pulled back to their inputs.

    gate (2,) = (slope, threshold); start (B, T, C) the inputs' pose channels; visible (B, T)
    bool; y (B, Q, C) the estimate and `layers` a list of (B, Q, C) per-step estimates; frames:
    the static indices Q of y among the T frames (None = all). Each window gets one gate
    g = sigmoid(slope * (r - threshold)) on its `channel_roughness` r (g = 1, the estimate as it
    is, where the window has no run of three visible frames); visible frames become
    start + g * (estimate - start), masked frames stay as estimated. -> (y, layers).
    """
    rough, runs = channel_roughness(start, visible)
    g = jax.nn.sigmoid(gate[0] * (rough - gate[1]))[:, None, None]
    visible = visible & (runs > 0)[:, None]      # no evidence: the estimate as it is
    if frames is not None:
        start, visible = start[:, frames], visible[:, frames]
    vis = visible[..., None]

    def blend(v):  # g = 0 gives the input exactly
        return jnp.where(vis, start + g * (v - start), v)
    return blend(y), [blend(v) for v in layers]


def pose_outputs(cfg: PoseBERTConfig, y, layers, yt=None, layers_t=()) -> dict:
    """The models' output dict from y (B, Q, J*6), the per-step estimates `layers` (n of
    (B, Q, J*6)) and, with the translation branch, yt (B, Q, 3) and its steps `layers_t`:
    {"sixd", "rotmats" (B, Q, J, 3, 3), "layers" (n, B, Q, J*6)[, "transl_params",
    "layers_transl" (n, B, Q, 3)]}."""
    B, T = y.shape[:2]
    out = {"sixd": y, "rotmats": sixd_to_rotmat(y.reshape(B, T, cfg.num_joints, 6)),
           "layers": jnp.stack(layers)}
    if yt is not None:
        out["transl_params"] = yt
        out["layers_transl"] = jnp.stack(layers_t)
    return out


class Regressor(nnx.Module):
    """Iterative regression y <- y + MLP([LN(x), y]), `iters` times.

    x (B, T, dim), y (B, T, out_dim) -> (B, T, out_dim). The MLP is Linear(dim + out_dim,
    hidden) -> GELU -> Dropout -> Linear(hidden, out_dim), whose last layer starts near zero
    (xavier-uniform with gain 0.01, zero bias) so that at init the output is the starting pose.
    Each iteration concatenates the running estimate (HMR-style).
    """

    def __init__(self, dim: int, out_dim: int, hidden: int, dropout_rate: float, *, dtype,
                 rngs: nnx.Rngs):
        self.norm = layer_norm(dim, dtype=dtype, rngs=rngs)
        self.fc1 = linear(dim + out_dim, hidden, dtype=dtype, rngs=rngs)
        # xavier-uniform with gain 0.01 is a variance scale of gain**2
        self.fc2 = linear(hidden, out_dim, dtype=dtype, rngs=rngs,
                          kernel_init=jax.nn.initializers.variance_scaling(
                              1e-4, "fan_avg", "uniform"))
        self.drop = nnx.Dropout(dropout_rate)

    def __call__(self, x, y, iters: int, keys: DropoutKeys):
        h = self.norm(x)
        for _ in range(iters):  # static, small (regressor_iters)
            z = jnp.concatenate([h, y.astype(h.dtype)], axis=-1)
            z = dropout(self.drop, jax.nn.gelu(self.fc1(z), approximate=False), keys())
            y = y + self.fc2(z).astype(y.dtype)
        return y


class PoseHeads(nnx.Module):
    """Base class of the sequence models: the parameters and steps shared around the token mixer.

    A subclass sets `self.cfg` (a PoseBERTConfig), builds its own parameters, then calls
    `init_heads`; its forward pass uses `condition_on_noise`, `initial_pose`, the `regressors`
    (and `transl_regressors`), `apply_visible_gate` and `pose_outputs`.
    """

    def init_heads(self, *, dtype, rngs: nnx.Rngs) -> None:
        """Adds, in this order (parameter initialisation follows it): the regressor(s), the start
        filter and its gate, the noise embedding, the visible gate, the translation regressor(s)."""
        cfg = self.cfg

        def regressors(out_dim):
            return nnx.List([Regressor(cfg.dim, out_dim, cfg.mlp_dim, cfg.dropout,
                                       dtype=dtype, rngs=rngs)
                             for _ in range(cfg.num_regressors)])

        self.regressors = regressors(cfg.output_dim)
        if cfg.start_filter:
            k = cfg.start_filter
            # centre logit 4.5, others 0: at init the filter is close to the identity
            self.start_filter_logits = nnx.Param(jnp.where(jnp.arange(k) == k // 2, 4.5, 0.0)
                                                 .astype(jnp.float32))
            if cfg.start_filter_gate:
                self.start_gate = nnx.Param(jnp.array([0.0, -2.0], jnp.float32))
        if cfg.noise_conditioning:
            self.noise_embed = linear(1, cfg.dim, dtype=dtype, rngs=rngs)
        if cfg.visible_gate:  # (slope, threshold) of the gate on log roughness, see the config
            self.visible_gate = nnx.Param(jnp.array([2.0, -7.0], jnp.float32))
        if cfg.predict_translation:
            self.transl_regressors = regressors(3)

    def condition_on_noise(self, x, inputs, visible):
        """x (B, T, dim) tokens, inputs (B, T, input_dim) with masked frames zeroed, visible
        (B, T) -> (x, rough): with noise_conditioning, x plus the embedding of the window's
        `window_roughness` rough (B,); else (x, None)."""
        cfg = self.cfg
        if not cfg.noise_conditioning:
            return x, None
        rough = window_roughness(inputs[..., :cfg.output_dim], visible)
        # ~[-1, 1] for clean (~1e-6) to noisy (~1e-2) windows
        return x + self.noise_embed(((rough + 9.0) / 4.0)[:, None, None].astype(x.dtype)), rough

    def initial_pose(self, inputs, visible, rough=None):
        """(B, T, J*6) starting pose y^0 from inputs (B, T, input_dim) and visible (B, T).

        init_from="mean": `mean_pose(cfg)` everywhere. init_from="input": the inputs' first J*6
        channels with masked frames filled from visible ones (linear or nearest, `mean_pose` in
        windows with no visible frame), then optionally the learned start filter (blended in by
        a gate on the window's roughness `rough`, (B,), computed here when None) and the damped
        extrapolation of the ends.
        """
        cfg = self.cfg
        mean = mean_pose(cfg)
        B, T, _ = inputs.shape
        if cfg.init_from == "mean":
            return jnp.broadcast_to(jnp.asarray(mean), (B, T, cfg.output_dim))
        fill = fill_linear_visible if cfg.init_fill == "linear" else fill_nearest_visible
        y = fill(inputs[..., :cfg.output_dim].astype(jnp.float32), visible, mean)
        if cfg.start_filter:
            filtered = temporal_filter(y, jax.nn.softmax(self.start_filter_logits[...]))
            if cfg.start_filter_gate:
                a, b = self.start_gate[0], self.start_gate[1]
                # visible frames keep their input values in y, so this equals the token statistic
                rough = window_roughness(y, visible) if rough is None else rough
                g = jax.nn.sigmoid(a * rough + b)[:, None, None]
                filtered = y + g * (filtered - y)
            y = filtered
        if cfg.extrapolate:
            y = extrapolate_ends(y, visible, cfg.extrapolate)
        return y

    def apply_visible_gate(self, inputs, visible, y, layers, frames=None):
        """`gate_visible` with this model's gate on the inputs' pose channels when
        cfg.visible_gate, else (y, layers) unchanged."""
        cfg = self.cfg
        if not cfg.visible_gate:
            return y, layers
        return gate_visible(self.visible_gate[...], inputs[..., :cfg.output_dim], visible, y,
                            layers, frames)
