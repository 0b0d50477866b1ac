"""PoseBERT's inference forward pass in pure NumPy, from an exported weights file.

This file is self-contained on purpose: it imports only NumPy and the standard library, so it
can be copied alone next to a `posebert-jax export` file and run where JAX is not installed::

    from numpy_forward import load_weights, numpy_forward
    w = load_weights("weights.npz")             # or a .safetensors export (read without the package)
    out = numpy_forward(w, inputs, mask)        # inputs (B, T, input_dim), mask (B, T) 1 = visible
    out["rotmats"]                              # (B, T, J, 3, 3)
    out["transl_params"]                        # (B, T, 3), when the model predicts translation

`weights` maps the exported names (`embed/kernel`, `blocks/0/attn/to_qkv/kernel`, ...; see the
README, "Exported weights") to arrays, plus `config_json` (a str, bytes or 0-d array), the JSON
whose "model" entry holds every option of the forward pass. Kernels are (in, out): y = x @ W + b.

The maths is the JAX model's (posebert_jax/models/posebert.py) in inference mode (no dropout), computed in
float64 by default; it matches the JAX float32 model to ~1e-6 relative (tests/test_export.py).
Its matrix products go through NumPy's BLAS: on a machine busy with other work, a single BLAS
thread (OPENBLAS_NUM_THREADS=1) was 14x faster per window than the default thread pool.
"""
from __future__ import annotations

import json
import math
import struct

import numpy as np

__all__ = ["load_weights", "read_config", "numpy_forward", "sixd_to_rotmat"]

_LN_EPS = 1e-5                       # PyTorch's LayerNorm default, as in the JAX model
_MASK_FILL = float(np.finfo(np.float32).min)   # masked attention keys (finite: no NaN)
_SIXD_EPS = 1e-12                    # floor on |column|^2 in Gram-Schmidt (the model's float32 one)
_ST_DTYPES = {"F32": np.float32, "F64": np.float64, "F16": np.float16, "I64": np.int64,
              "I32": np.int32, "U8": np.uint8}


# ---------------------------------------------------------------------------- reading weights
def _read_safetensors(path) -> dict:
    """A .safetensors file as {name: array} plus its metadata's `config_json`, NumPy only.

    Layout: 8-byte little-endian header size N, N bytes of JSON {name: {dtype, shape,
    data_offsets: [begin, end]}, "__metadata__": {str: str}}, then the raw little-endian data.
    """
    with open(path, "rb") as f:
        raw = f.read()
    if len(raw) < 8:
        raise ValueError(f"{path}: {len(raw)} bytes, shorter than the 8-byte safetensors header size")
    (n,) = struct.unpack("<Q", raw[:8])
    if n > len(raw) - 8:
        raise ValueError(f"{path}: safetensors header size {n} runs past the end of the file")
    header = json.loads(raw[8:8 + n])
    if not isinstance(header, dict):
        raise ValueError(f"{path}: safetensors header is a JSON {type(header).__name__}, "
                         "expected an object {name: {dtype, shape, data_offsets}}")
    data = memoryview(raw)[8 + n:]
    out = {}
    meta = header.pop("__metadata__", {}) or {}
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: safetensors __metadata__ is not an object")
    for name, info in header.items():
        try:
            dtype, shape, (b, e) = info["dtype"], info["shape"], info["data_offsets"]
            if dtype not in _ST_DTYPES:
                raise ValueError(f"unsupported dtype {dtype}")
            dt = np.dtype(_ST_DTYPES[dtype]).newbyteorder("<")
            arr = np.frombuffer(data[int(b):int(e)], dtype=dt).reshape([int(d) for d in shape])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: safetensors entry {name!r} is not a valid array "
                             f"description ({type(err).__name__}: {err})") from None
        out[name] = arr.astype(dt.newbyteorder("="))
    if "config_json" in meta:
        out["config_json"] = meta["config_json"]
    return out


def load_weights(path) -> dict:
    """{name: np.ndarray} of an exported `.npz` or `.safetensors` file (config_json: a str)."""
    path = str(path)
    if path.endswith(".safetensors"):
        return _read_safetensors(path)
    with np.load(path, allow_pickle=False) as z:
        w = {k: z[k] for k in z.files}
    if "config_json" in w:
        w["config_json"] = str(w["config_json"][()])
    return w


def read_config(weights) -> dict:
    """The export's JSON config as a dict (its "model" entry holds the forward's options)."""
    c = weights["config_json"]
    if isinstance(c, np.ndarray):
        c = c[()]
    if isinstance(c, bytes):
        c = c.decode("utf-8")
    return json.loads(str(c))


# ---------------------------------------------------------------------------- pure maths
def _erf(x):
    """Error function, vectorised (NumPy has none): math.erf applied elementwise, exact."""
    return np.frompyfunc(math.erf, 1, 1)(x).astype(x.dtype)


def _gelu(x):
    return 0.5 * x * (1.0 + _erf(x / math.sqrt(2.0)))


def _layer_norm(x, scale, bias):
    mean = x.mean(-1, keepdims=True)
    var = np.maximum((x * x).mean(-1, keepdims=True) - mean * mean, 0.0)
    return (x - mean) / np.sqrt(var + _LN_EPS) * scale + bias


def _softmax(x, axis=-1):
    e = np.exp(x - x.max(axis=axis, keepdims=True))
    return e / e.sum(axis=axis, keepdims=True)


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def sine_positional_encoding(length: int, dim: int) -> np.ndarray:
    """(length, dim) fixed sinusoids: even channels sin, odd channels cos (rounded to float32,
    as the JAX model uses them)."""
    pos = np.arange(length, dtype=np.float64)[:, None]
    freq = np.exp(-math.log(10000.0) * np.arange(0, dim, 2, dtype=np.float64) / dim)[None]
    pe = np.zeros((length, dim), np.float64)
    pe[:, 0::2] = np.sin(pos * freq)
    pe[:, 1::2] = np.cos(pos * freq)
    return pe.astype(np.float32)


def _fill_nearest(values, visible, fallback):
    """Masked frames of (B, T, C) get the nearest visible frame's value (ties: the earlier)."""
    T = values.shape[1]
    t = np.arange(T)
    dist = np.where(visible[:, None, :], np.abs(t[:, None] - t[None, :])[None], T + 1)
    src = dist.argmin(-1)                                                   # (B, T)
    filled = np.take_along_axis(values, src[..., None], axis=1)
    return np.where(visible.any(1)[:, None, None], filled, fallback)


def _fill_linear(values, visible, fallback):
    """Masked frames between visible p < t < n get the linear interpolation; beyond the ends
    the nearest end's value."""
    T = values.shape[1]
    t = np.arange(T)
    prev = np.maximum.accumulate(np.where(visible, t, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(visible, t, T)[:, ::-1], axis=1)[:, ::-1]
    has_prev, has_next = prev >= 0, nxt < T
    p = np.where(has_prev, prev, np.where(has_next, nxt, 0))
    n = np.where(has_next, nxt, p)
    vp = np.take_along_axis(values, p[..., None], axis=1)
    vn = np.take_along_axis(values, n[..., None], axis=1)
    w = np.where(n > p, (t - p) / np.maximum(n - p, 1), 0.0)[..., None]
    return np.where(visible.any(1)[:, None, None], vp + w * (vn - vp), fallback)


def _extrapolate_ends(values, visible, lam):
    """Frames past the last visible e move on by lam (1 - lam^s) / (1 - lam) (v[e] - v[e-1]),
    those before the first visible f by the same of (v[f] - v[f+1]); see models.signal.extrapolate_ends."""
    B, T, _ = values.shape
    out = values.copy()
    for b in range(B):   # a handful of windows: plain indexing is clearer than vectorising
        vis = np.flatnonzero(visible[b])
        if not len(vis):
            continue
        first, last = vis[0], vis[-1]
        reach = lambda s: lam * (1.0 - lam ** s) / (1.0 - lam)
        if last >= 1:
            s = np.arange(1, T - last)
            out[b, last + 1:] += reach(s)[:, None] * (values[b, last] - values[b, last - 1])
        if first <= T - 2:
            s = np.arange(first, 0, -1)
            out[b, :first] += reach(s)[:, None] * (values[b, first] - values[b, first + 1])
    return out


def _roughness(values, visible):
    """(B,) log mean squared second difference over runs of three visible frames."""
    B, T = values.shape[:2]
    if T < 3:
        return np.full(B, math.log(1e-8))
    d2 = values[:, 2:] - 2.0 * values[:, 1:-1] + values[:, :-2]
    vis3 = (visible[:, 2:] & visible[:, 1:-1] & visible[:, :-2]).astype(values.dtype)
    per = (d2 ** 2).mean(-1)
    mean = (per * vis3).sum(1) / np.maximum(vis3.sum(1), 1.0)
    return np.log(mean + 1e-8)


def _channel_roughness(values, visible):
    """(B,) mean over channels of log(mean squared second difference + 1e-8) over runs of three
    visible frames, and (B,) the number of runs."""
    B, T, C = values.shape
    if T < 3:
        return np.full(B, math.log(1e-8)), np.zeros(B)
    d2 = values[:, 2:] - 2.0 * values[:, 1:-1] + values[:, :-2]
    vis3 = (visible[:, 2:] & visible[:, 1:-1] & visible[:, :-2]).astype(values.dtype)
    runs = vis3.sum(1)
    per = ((d2 ** 2) * vis3[..., None]).sum(1) / np.maximum(runs, 1.0)[:, None]
    return np.log(per + 1e-8).mean(-1), runs


def _temporal_filter(values, taps):
    """(B, T, C) filtered along T by K (odd) taps, edges padded by replication."""
    r, T = len(taps) // 2, values.shape[1]
    padded = np.concatenate([np.repeat(values[:, :1], r, 1), values,
                             np.repeat(values[:, -1:], r, 1)], axis=1)
    return sum(taps[k] * padded[:, k:k + T] for k in range(len(taps)))


def sixd_to_rotmat(x):
    """(..., 6) -> (..., 3, 3): reshape to two columns (..., 3, 2), Gram-Schmidt, b3 = b1 x b2."""
    m = x.reshape(x.shape[:-1] + (3, 2))

    def unit(v):
        return v / np.sqrt(np.maximum((v * v).sum(-1, keepdims=True), _SIXD_EPS))

    b1 = unit(m[..., 0])
    b2 = unit(m[..., 1] - (b1 * m[..., 1]).sum(-1, keepdims=True) * b1)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


# ---------------------------------------------------------------------------- forward
def numpy_forward(weights, inputs, mask, *, dtype=np.float64) -> dict:
    """The exported model's inference forward pass.

    weights: {name: array} of an export (`load_weights`), with `config_json`.
    inputs (B, T, input_dim) float; mask (B, T), 1/True = visible (masked frames' values are
    never read). Returns dict(sixd (B, T, J*6), rotmats (B, T, J, 3, 3)
    [, transl_params (B, T, 3)]) in `dtype`.
    """
    cfg = read_config(weights)["model"]
    W = {k: np.asarray(v, dtype) for k, v in weights.items() if k != "config_json"}
    inputs = np.asarray(inputs, dtype)
    mask = np.asarray(mask)
    J, D = cfg["num_joints"], cfg["dim"]
    out_dim = 6 * J
    if inputs.ndim != 3 or inputs.shape[-1] != cfg["input_dim"]:
        raise ValueError(f"numpy_forward: inputs must be (B, T, {cfg['input_dim']}), "
                         f"got {inputs.shape}")
    if mask.shape != inputs.shape[:2]:
        raise ValueError(f"numpy_forward: mask must be (B, T) = {inputs.shape[:2]}, got {mask.shape}")
    B, T, _ = inputs.shape
    if cfg["pos_encoding"] == "learned" and T > cfg["max_len"]:
        raise ValueError(f"numpy_forward: T={T} exceeds max_len={cfg['max_len']}")
    visible = mask if mask.dtype == np.bool_ else mask > 0.5
    inputs = np.where(visible[..., None], inputs, 0.0)

    def linear(name, x):
        y = x @ W[f"{name}/kernel"]
        return y + W[f"{name}/bias"] if f"{name}/bias" in W else y

    def norm(name, x):
        return _layer_norm(x, W[f"{name}/scale"], W[f"{name}/bias"])

    # Tokens: embedded visible frames, the mask token elsewhere, plus the positional encoding.
    x = np.where(visible[..., None], linear("embed", inputs), W["mask_token"])
    if cfg["pos_encoding"] == "learned":
        x = x + W["pos_embedding"][:, :T]
    elif cfg["pos_encoding"] == "sine":
        x = x + sine_positional_encoding(T, D).astype(dtype)[None]
    # "none": no positional information (the paper's ablation)
    rough = None
    if cfg["noise_conditioning"]:
        rough = _roughness(inputs[..., :out_dim], visible)
        x = x + linear("noise_embed", ((rough + 9.0) / 4.0)[:, None, None])

    # Starting pose y^0.
    mean = W["mean_pose"]
    if cfg["init_from"] == "mean":
        y = np.broadcast_to(mean, (B, T, out_dim)).copy()
    else:
        fill = _fill_linear if cfg["init_fill"] == "linear" else _fill_nearest
        y = fill(inputs[..., :out_dim], visible, mean)
        if cfg["start_filter"]:
            filtered = _temporal_filter(y, _softmax(W["start_filter_logits"]))
            if cfg["start_filter_gate"]:
                a, b = W["start_gate"]
                r = _roughness(y, visible) if rough is None else rough
                filtered = y + _sigmoid(a * r + b)[:, None, None] * (filtered - y)
            y = filtered
        if cfg.get("extrapolate"):
            y = _extrapolate_ends(y, visible, float(cfg["extrapolate"]))
    with_t = cfg["predict_translation"]
    yt = np.broadcast_to(W["mean_transl"], (B, T, 3)).copy() if with_t else None

    H, Dh = cfg["num_heads"], cfg["head_dim"]

    def attention(p, h):
        qkv = linear(f"{p}/to_qkv", h).reshape(B, T, 3, H, Dh)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        logits = np.einsum("bqhd,bkhd->bhqk", q, k) * Dh ** -0.5
        logits = np.where(visible[:, None, None, :], logits, _MASK_FILL)
        o = np.einsum("bhqk,bkhd->bqhd", _softmax(logits), v).reshape(B, T, H * Dh)
        return linear(f"{p}/to_out", o)

    def regress(p, x, y, iters):
        h = norm(f"{p}/norm", x)
        for _ in range(iters):
            z = _gelu(linear(f"{p}/fc1", np.concatenate([h, y], -1)))
            y = y + linear(f"{p}/fc2", z)
        return y

    iters, at_end = cfg["regressor_iters"], cfg["regressor_at_end"]
    for l in range(cfg["depth"]):
        p = f"blocks/{l}"
        x = x + attention(f"{p}/attn", norm(f"{p}/attn_norm", x))
        x = x + linear(f"{p}/ff/fc2", _gelu(linear(f"{p}/ff/fc1", norm(f"{p}/ff_norm", x))))
        if not at_end:
            r = 0 if cfg["share_regressor"] else l
            y = regress(f"regressors/{r}", x, y, iters)
            if with_t:
                yt = regress(f"transl_regressors/{r}", x, yt, iters)
    if at_end:
        for _ in range(iters):
            y = regress("regressors/0", x, y, 1)
            if with_t:
                yt = regress("transl_regressors/0", x, yt, 1)

    if cfg.get("visible_gate"):  # visible frames pulled back to their inputs, per-window gate
        x0 = inputs[..., :out_dim]
        rough, runs = _channel_roughness(x0, visible)
        s, c = W["visible_gate"]
        g = np.where(runs > 0, _sigmoid(s * (rough - c)), 1.0)[:, None, None]
        y = np.where(visible[..., None], x0 + g * (y - x0), y)

    out = {"sixd": y, "rotmats": sixd_to_rotmat(y.reshape(B, T, J, 6))}
    if with_t:
        out["transl_params"] = yt
    return out


if __name__ == "__main__":  # python numpy_forward.py weights.npz: a smoke run on random inputs
    import sys
    w = load_weights(sys.argv[1])
    c = read_config(w)
    T = int(c.get("window") or 16)
    rng = np.random.default_rng(0)
    res = numpy_forward(w, rng.normal(size=(1, T, c["model"]["input_dim"])), rng.random((1, T)) > 0.2)
    print({k: v.shape for k, v in res.items()})
