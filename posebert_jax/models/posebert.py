"""PoseBERT (Baradel et al., TPAMI 2022) in Flax NNX (its config: `config.sections.PoseBERTConfig`,
presets: `posebert_jax.config.presets`; built by `models.build.build_model`).

A transformer over T per-frame pose vectors that regresses a clean, complete sequence of
per-joint rotations (6D -> Gram-Schmidt -> rotation matrices), plus an optional camera-centric
translation branch.

Architecture (paper, section "PoseBERT"; module shapes mirror the official demo code so its
checkpoint imports, `posebert-jax import-official`; see "Official layout" below)::

    e_t   = mask_t ? Linear(input_dim, D)(input_t) : mask_token          (D,)
    x^0_t = e_t + PE_t                     learned (1, max_len, D) or fixed sine
    for l in 1..L:                         pre-LayerNorm transformer blocks
        x = x + Dropout(Linear(MHA(LN(x), key_mask)))        masked frames masked as keys
        x = x + Dropout(Linear(Dropout(GELU(Linear(LN(x))))))
        repeat regressor_iters times:      "iterative pose regression"
            y = y + Linear(Dropout(GELU(Linear([LN(x), y]))))  last Linear ~ 0 at init
    y^0 = mean pose (init_from="mean") or the input's own 6D (init_from="input")

`regressor_at_end=True` is the paper's ablation: the L blocks first, then the regressor's
iterations on the last block's output only. Everything but the embedding and the blocks (the
starting pose, the regressors, noise conditioning, the visible gate, the outputs) is
`models.heads.PoseHeads`, shared with the bi-GRU baseline.

Official layout (facts read from naver/posebert's posebert.py, shapes only)
--------------------------------------------------------------------------
* embedding Linear(144, 512) with bias; mask token (1, 1, 512) and PE (1, 1024, 512), both
  standard-normal at init, PE added after the mask-token replacement;
* to_qkv Linear(512, 3 * 8 * 64, bias=False); its output splits as [q | k | v], each laid out
  (head, head_dim) -- our `reshape(B, T, 3, H, Dh)` reads the same layout;
  to_out Linear(512, 512) + Dropout; scale 64**-0.5; masked keys get -finfo.max (so with every key
  masked the softmax is uniform over all frames: finite, no NaN);
* feed-forward Linear(512, 512) -> GELU (exact erf) -> Dropout -> Linear(512, 512) -> Dropout;
* LayerNorm (PyTorch eps 1e-5) before attention, feed-forward, and inside the regressor
  (applied to x only, the regressor's own norm); no final LayerNorm;
* regressor: LN(D) on x, Linear(D + out, mlp_dim) -> GELU -> Dropout -> Linear(mlp_dim, out)
  (hidden size = the transformer's mlp_dim, 512), last weight xavier-uniform with gain 0.01;
  one module object shared by all layers;
* mean pose a non-trainable buffer (zeros when not given).
PyTorch Linear weights are (out, in); ours (`kernel`) are (in, out): transpose when importing.

Parameter count of the `smpl` preset: 7,316,112 (the paper says ~7.3M), made of
    embedding 144*512 + 512                                   =    74,240
    mask token 512 + learned PE 1024*512                      =   524,800
    4 blocks x (2 LN 2*1,024 + to_qkv 512*1,536 + to_out 262,656 + FF 2*262,656)
                                                              = 6,305,792
    shared regressor: LN 1,024 + Linear(512+144, 512) 336,384 + Linear(512, 144) 73,872
                                                              =   411,280
so the paper's figure counts the whole 1,024-long PE table (0.52M, of which a T=16 model only
ever reads 16 rows) and one shared regressor; the mean pose is a constant, not a parameter.
With share_regressor=False the regressor is counted 4 times (+1.23M).

Deviations from the official code, on purpose (documented here so checkpoints still line up):
* default y^0 when no mean pose is given is the identity rotation's 6D (1,0,0,1,0,0) per joint,
  not zeros (a zero 6D vector is a degenerate rotation: Gram-Schmidt of (0, 0) is undefined);
* the regressor's iterations concatenate the *running* estimate (HMR-style); the official loop
  re-reads its initial value each iteration (identical for the default single iteration);
* the regressor's last bias starts at zero (PyTorch's default bias init is U(+-1/sqrt(512))),
  so that at init the output is exactly the starting pose.

Pure functional use (what the train step does)::

    graphdef, params = nnx.split(model)           # params: nnx.State of nnx.Param only
    out = nnx.merge(graphdef, params)(x, m, dropout_key=k)   # inside jax.jit

The model holds no RNG state: dropout masks come from `dropout_key` (None = deterministic).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from posebert_jax.config.sections import PoseBERTConfig
from posebert_jax.models.heads import PoseHeads, pose_outputs, translation_start
from posebert_jax.models.layers import DropoutKeys, FeedForward, dropout, layer_norm, linear
from posebert_jax.models.signal import sine_positional_encoding

__all__ = ["PoseBERT", "Block", "Attention"]

_FILE = "posebert_jax/models/posebert.py"


class Attention(nnx.Module):
    """Multi-head self-attention (B, T, dim) -> (B, T, dim); key_mask (B, T) bool: False keys
    get no attention."""

    def __init__(self, dim, num_heads, head_dim, dropout_rate, *, dtype, rngs):
        self.num_heads, self.head_dim = num_heads, head_dim
        inner = num_heads * head_dim
        self.to_qkv = linear(dim, 3 * inner, use_bias=False, dtype=dtype, rngs=rngs)
        self.to_out = linear(inner, dim, dtype=dtype, rngs=rngs)
        self.drop = nnx.Dropout(dropout_rate)

    def __call__(self, x, key_mask, key, queries=None):
        """queries: optional static frame indices; only those frames' outputs are computed."""
        B, T, _ = x.shape
        qkv = self.to_qkv(x).reshape(B, T, 3, self.num_heads, self.head_dim)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]                  # (B, T, H, Dh)
        if queries is not None:
            q = q[:, queries]                                              # (B, Q, H, Dh)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32)
        logits = logits * (self.head_dim ** -0.5)
        # Finite fill (not -inf): with every key masked the softmax is uniform, never NaN.
        logits = jnp.where(key_mask[:, None, None, :], logits, jnp.finfo(jnp.float32).min)
        attn = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
        out = jnp.einsum("bhqk,bkhd->bqhd", attn, v).reshape(B, q.shape[1], -1)
        return dropout(self.drop, self.to_out(out), key)


class Block(nnx.Module):
    """Pre-LayerNorm transformer block: x + Attn(LN(x)), then x + FF(LN(x))."""

    def __init__(self, cfg: PoseBERTConfig, *, dtype, rngs):
        self.attn_norm = layer_norm(cfg.dim, dtype=dtype, rngs=rngs)
        self.attn = Attention(cfg.dim, cfg.num_heads, cfg.head_dim, cfg.dropout,
                              dtype=dtype, rngs=rngs)
        self.ff_norm = layer_norm(cfg.dim, dtype=dtype, rngs=rngs)
        self.ff = FeedForward(cfg.dim, cfg.mlp_dim, cfg.dropout, dtype=dtype, rngs=rngs)

    def __call__(self, x, key_mask, keys: DropoutKeys, queries=None):
        """queries: optional static frame indices -> only those frames, (B, Q, D)."""
        res = x if queries is None else x[:, queries]
        x = res + self.attn(self.attn_norm(x), key_mask, keys(), queries)
        return x + self.ff(self.ff_norm(x), keys)


class PoseBERT(PoseHeads):
    """PoseBERT; see the module docstring. State: nnx.Param only (no RNG, no buffers).

    __call__(inputs (B, T, input_dim), mask (B, T) [1/True = visible], *, dropout_key=None) ->
      dict(sixd (B, T, J*6) float32, rotmats (B, T, J, 3, 3) float32,
           layers (n, B, T, J*6): the estimate after every regressor step (n = depth, or
             regressor_iters with regressor_at_end), for optional deep supervision,
           [transl_params (B, T, 3), layers_transl (n, B, T, 3)] when predict_translation).
    Masked frames' inputs never reach the outputs (not even NaN/inf): they are replaced by the
    mask token, masked as attention keys, and (init_from="input") refilled from neighbours.
    Padding frames must be passed as mask 0 too.
    """

    def __init__(self, cfg: PoseBERTConfig, *, rngs: nnx.Rngs):
        if not isinstance(cfg, PoseBERTConfig):
            raise ValueError(f"{_FILE}: PoseBERT needs a PoseBERTConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        dtype = jnp.dtype(cfg.dtype)
        self.embed = linear(cfg.input_dim, cfg.dim, dtype=dtype, rngs=rngs)
        # Standard-normal init for both, as the official code does.
        self.mask_token = nnx.Param(jax.random.normal(rngs.params(), (cfg.dim,), jnp.float32))
        if cfg.pos_encoding == "learned":
            self.pos_embedding = nnx.Param(
                jax.random.normal(rngs.params(), (1, cfg.max_len, cfg.dim), jnp.float32))
        self.blocks = nnx.List([Block(cfg, dtype=dtype, rngs=rngs) for _ in range(cfg.depth)])

        self.init_heads(dtype=dtype, rngs=rngs)

    # -- helpers --------------------------------------------------------------------------------
    def _check(self, inputs, mask):
        cfg = self.cfg
        if inputs.ndim != 3 or inputs.shape[-1] != cfg.input_dim:
            raise ValueError(f"{_FILE}: PoseBERT inputs must be (B, T, {cfg.input_dim}), "
                             f"got {tuple(inputs.shape)}")
        if tuple(mask.shape) != tuple(inputs.shape[:2]):
            raise ValueError(f"{_FILE}: PoseBERT mask must be (B, T) = {tuple(inputs.shape[:2])},"
                             f" got {tuple(mask.shape)}")
        if cfg.pos_encoding == "learned" and inputs.shape[1] > cfg.max_len:
            raise ValueError(f"{_FILE}: sequence length {inputs.shape[1]} exceeds "
                             f"max_len={cfg.max_len} of the learned positional encoding")

    # -- forward --------------------------------------------------------------------------------
    def __call__(self, inputs, mask, *, dropout_key=None, frames=None):
        """frames: optional static tuple of frame indices: only those frames' outputs are
        computed (the regressors on them alone, the last block's queries on them alone), e.g.
        the newest frame of a streaming window; outputs then have Q = len(frames) in place of T."""
        cfg = self.cfg
        inputs = jnp.asarray(inputs, jnp.float32)
        mask = jnp.asarray(mask)
        self._check(inputs, mask)
        B, T, _ = inputs.shape
        visible = mask > 0.5 if mask.dtype != jnp.bool_ else mask
        # Zero masked frames before anything touches them: no NaN/inf can leak into the
        # forward pass or into gradients (0 * nan through the embedding's backward).
        inputs = jnp.where(visible[..., None], inputs, 0.0)
        keys = DropoutKeys(dropout_key)

        # The residual stream stays float32 under bf16 compute (only the matmuls and their
        # outputs are bf16): mixed precision with f32 accumulation of the residual sums.
        x = self.embed(inputs).astype(jnp.float32)
        x = jnp.where(visible[..., None], x, self.mask_token[...])
        if cfg.pos_encoding == "learned":
            x = x + self.pos_embedding[:, :T].astype(x.dtype)
        elif cfg.pos_encoding == "sine":
            x = x + jnp.asarray(sine_positional_encoding(T, cfg.dim), x.dtype)[None]
        # "none": the paper's ablation, no positional information at all
        x, rough = self.condition_on_noise(x, inputs, visible)

        y = self.initial_pose(inputs, visible, rough)
        idx = None if frames is None else np.asarray(frames, np.int32)
        if idx is not None:
            y = y[:, idx]
        with_t = cfg.predict_translation
        yt = translation_start(cfg, B, T if idx is None else len(idx)) if with_t else None
        layers, layers_t = [], []
        last = len(self.blocks) - 1
        for l, block in enumerate(self.blocks):
            x = block(x, visible, keys, idx if l == last else None)
            if cfg.regressor_at_end:
                continue
            r = 0 if cfg.share_regressor else l
            xr = x if idx is None or l == last else x[:, idx]
            y = self.regressors[r](xr, y, cfg.regressor_iters, keys)
            layers.append(y)
            if with_t:
                yt = self.transl_regressors[r](xr, yt, cfg.regressor_iters, keys)
                layers_t.append(yt)
        if cfg.regressor_at_end:
            for _ in range(cfg.regressor_iters):
                y = self.regressors[0](x, y, 1, keys)
                layers.append(y)
                if with_t:
                    yt = self.transl_regressors[0](x, yt, 1, keys)
                    layers_t.append(yt)
        y, layers = self.apply_visible_gate(inputs, visible, y, layers, idx)

        return pose_outputs(cfg, y, layers, yt, layers_t)
