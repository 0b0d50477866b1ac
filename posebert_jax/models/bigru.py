"""The paper's recurrent baseline: a bidirectional GRU with PoseBERT's input/output contract.

Selected by ``model.arch = "bigru"`` (`models.build.build_model`), trained by the same
`Trainer` and loop, scored by the same tasks, so any study can compare the two. Everything but
the sequence mixer is PoseBERT's: the embedding, the mask token replacing masked frames, and the
shared `models.heads.PoseHeads` (the starting pose: mean or the input, filled, optionally
start-filtered and gated; the noise conditioning; the regressor after every layer; the visible
gate). Each layer is

    x = x + Dropout(BiGRU(LN(x)))          hidden dim/2 per direction, concatenated -> dim
    x = x + FF(LN(x))                      PoseBERT's feed-forward (mlp_dim)
    y = y + Regressor([LN(x), y])

so a layer holds ~4.5 dim^2 + 2 dim mlp_dim weights against the transformer block's
4 dim (heads * head_dim) + 2 dim mlp_dim: similar capacity at the same dim / depth / mlp_dim (the
lafan preset: `posebert-jax info --config lafan --set model.arch=bigru` prints both counts).
No positional encoding: recurrence knows the order (``pos_encoding`` is ignored).

GRU (PyTorch's equations): r = s(W_ir x + b_i + W_hr h + b_hr), z = s(W_iz x + W_hz h + b),
n = tanh(W_in x + b_in + r * (W_hn h + b_hn)), h' = (1 - z) n + z h. The input projections of
all frames and both directions are one matmul; one `lax.scan` over time runs both directions at
once (the backward one on the time-reversed sequence).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from posebert_jax.config.sections import PoseBERTConfig
from posebert_jax.models.heads import PoseHeads, pose_outputs, translation_start
from posebert_jax.models.layers import DropoutKeys, FeedForward, dropout, layer_norm, linear

__all__ = ["BiGRU", "BiGRULayer"]

_FILE = "posebert_jax/models/bigru.py"


class BiGRULayer(nnx.Module):
    """(B, T, d_in) -> (B, T, 2 * hidden): forward and backward GRU states concatenated."""

    def __init__(self, d_in: int, hidden: int, *, dtype, rngs: nnx.Rngs):
        self.hidden = hidden
        self.w_in = linear(d_in, 2 * 3 * hidden, dtype=dtype, rngs=rngs)   # [fwd r z n | bwd]
        orth = jax.nn.initializers.orthogonal()
        self.w_h = nnx.Param(jnp.stack([orth(rngs.params(), (hidden, 3 * hidden), jnp.float32)
                                        for _ in range(2)]))                 # (2, H, 3H)
        self.b_h = nnx.Param(jnp.zeros((2, 3 * hidden), jnp.float32))

    def __call__(self, x):
        B, T, _ = x.shape
        H = self.hidden
        xi = self.w_in(x).astype(jnp.float32).reshape(B, T, 2, 3 * H)
        xs = jnp.stack([xi[:, :, 0], xi[:, ::-1, 1]], axis=0)               # (2, B, T, 3H)
        xs = jnp.moveaxis(xs, 2, 0)                                          # (T, 2, B, 3H)
        w_h, b_h = self.w_h[...], self.b_h[...][:, None]

        def step(h, xt):                                                     # h (2, B, H)
            hh = jnp.einsum("dbh,dhk->dbk", h, w_h) + b_h
            r = jax.nn.sigmoid(xt[..., :H] + hh[..., :H])
            z = jax.nn.sigmoid(xt[..., H:2 * H] + hh[..., H:2 * H])
            n = jnp.tanh(xt[..., 2 * H:] + r * hh[..., 2 * H:])
            h = (1.0 - z) * n + z * h
            return h, h

        _, hs = jax.lax.scan(step, jnp.zeros((2, B, H), jnp.float32), xs)   # (T, 2, B, H)
        out = jnp.concatenate([hs[:, 0], hs[::-1, 1]], axis=-1)              # (T, B, 2H)
        return jnp.swapaxes(out, 0, 1).astype(x.dtype)


class _GRUBlock(nnx.Module):
    """x + Dropout(BiGRU(LN(x))), then x + FF(LN(x)): (B, T, dim) -> (B, T, dim)."""

    def __init__(self, cfg: PoseBERTConfig, *, dtype, rngs):
        self.rnn_norm = layer_norm(cfg.dim, dtype=dtype, rngs=rngs)
        self.rnn = BiGRULayer(cfg.dim, cfg.dim // 2, dtype=dtype, rngs=rngs)
        self.drop = nnx.Dropout(cfg.dropout)
        self.ff_norm = layer_norm(cfg.dim, dtype=dtype, rngs=rngs)
        self.ff = FeedForward(cfg.dim, cfg.mlp_dim, cfg.dropout, dtype=dtype, rngs=rngs)

    def __call__(self, x, keys: DropoutKeys):
        x = x + dropout(self.drop, self.rnn(self.rnn_norm(x)), keys())
        return x + self.ff(self.ff_norm(x), keys)


class BiGRU(PoseHeads):
    """Bidirectional-GRU baseline with PoseBERT's contract:

    __call__(inputs (B, T, input_dim), mask (B, T) [1 = visible], *, dropout_key=None) ->
      {"sixd" (B, T, J*6), "rotmats" (B, T, J, 3, 3), "layers" (depth, B, T, J*6)
       [, "transl_params" (B, T, 3), "layers_transl"]}.
    Masked frames' inputs never reach the outputs (zeroed, replaced by the mask token). Unlike
    the transformer, a padding frame still passes the recurrence as a mask token, so outputs
    next to padding depend (slightly) on how much padding there is.
    """

    def __init__(self, cfg: PoseBERTConfig, *, rngs: nnx.Rngs):
        if not isinstance(cfg, PoseBERTConfig):
            raise ValueError(f"{_FILE}: BiGRU needs a PoseBERTConfig, got {type(cfg).__name__}")
        if cfg.dim % 2:
            raise ValueError(f"{_FILE}: BiGRU splits dim between two directions: dim must be "
                             f"even, got {cfg.dim}")
        if cfg.regressor_at_end:
            raise ValueError(f"{_FILE}: BiGRU has a regressor after every layer; "
                             "regressor_at_end is a transformer ablation")
        self.cfg = cfg
        dtype = jnp.dtype(cfg.dtype)
        self.embed = linear(cfg.input_dim, cfg.dim, dtype=dtype, rngs=rngs)
        self.mask_token = nnx.Param(jax.random.normal(rngs.params(), (cfg.dim,), jnp.float32))
        self.blocks = nnx.List([_GRUBlock(cfg, dtype=dtype, rngs=rngs) for _ in range(cfg.depth)])

        self.init_heads(dtype=dtype, rngs=rngs)

    def __call__(self, inputs, mask, *, dropout_key=None):
        cfg = self.cfg
        inputs = jnp.asarray(inputs, jnp.float32)
        mask = jnp.asarray(mask)
        if inputs.ndim != 3 or inputs.shape[-1] != cfg.input_dim or mask.shape != inputs.shape[:2]:
            raise ValueError(f"{_FILE}: BiGRU inputs must be (B, T, {cfg.input_dim}) and mask "
                             f"(B, T), got {tuple(inputs.shape)} and {tuple(mask.shape)}")
        B, T, _ = inputs.shape
        visible = mask > 0.5 if mask.dtype != jnp.bool_ else mask
        inputs = jnp.where(visible[..., None], inputs, 0.0)   # no NaN of masked frames leaks
        keys = DropoutKeys(dropout_key)
        x = self.embed(inputs)
        x = jnp.where(visible[..., None], x, self.mask_token[...].astype(x.dtype))
        x, rough = self.condition_on_noise(x, inputs, visible)
        y = self.initial_pose(inputs, visible, rough)
        with_t = cfg.predict_translation
        yt = translation_start(cfg, B, T) if with_t else None
        layers, layers_t = [], []
        for l, block in enumerate(self.blocks):
            x = block(x, keys)
            r = 0 if cfg.share_regressor else l
            y = self.regressors[r](x, y, cfg.regressor_iters, keys)
            layers.append(y)
            if with_t:
                yt = self.transl_regressors[r](x, yt, cfg.regressor_iters, keys)
                layers_t.append(yt)
        y, layers = self.apply_visible_gate(inputs, visible, y, layers)
        return pose_outputs(cfg, y, layers, yt, layers_t)
