"""The official PyTorch PoseBERT checkpoint layout (naver/posebert demo), both ways.

    posebert-jax export WORKDIR --format official-pt --out posebert.pt
    posebert-jax import-official posebert_smpl.pt --out weights.npz [--heads 8]

The official demo builds its PoseBERT and calls `load_state_dict(ckpt["model_state_dict"])`.
Facts about that state dict (names and shapes read from the public posebert.py; PyTorch Linear
weights are (out, in), ours (in, out), so every Linear weight is transposed):

    emb.weight (D, in) / emb.bias (D,)           ours embed/kernel (in, D), embed/bias
    mask_token (1, 1, D)                         ours mask_token (D,)
    pos.pe (1, 1024, D)                          ours pos_embedding (1, max_len, D), max_len 1024
    init_pose (1, 1, J*6) buffer                 ours mean_pose (the effective starting pose)
    decoder.layers.<i>.0.norm.{weight,bias}      blocks/<i>/attn_norm/{scale,bias}
    decoder.layers.<i>.0.fn.to_qkv.weight (3*H*Dh, D), no bias   blocks/<i>/attn/to_qkv/kernel
        (rows [q | k | v], each (head, head_dim): the same split as ours)
    decoder.layers.<i>.0.fn.to_out.0.{weight,bias}                blocks/<i>/attn/to_out
    decoder.layers.<i>.1.norm.{weight,bias}      blocks/<i>/ff_norm
    decoder.layers.<i>.1.fn.net.0 / net.3        blocks/<i>/ff/fc1 / fc2 (net.1 GELU, 2/4 dropout)
    decoder.layers.<i>.2.norm.{weight,bias}      regressors/<r>/norm      (LayerNorm on x only)
    decoder.layers.<i>.2.fn.net.0 (mlp, D + J*6) regressors/<r>/fc1       (input [LN(x), y])
    decoder.layers.<i>.2.fn.net.3 (J*6, mlp)     regressors/<r>/fc2

With a shared regressor (the official default) one module object sits in every layer, and
PyTorch's state_dict lists it under every layer's index with equal tensors: we write it under
each layer and, importing, take it as shared when all layers' copies are equal.

The official model has: a learned PE table of 1024 rows, the mean-pose start, one regressor
iteration per layer, no translation branch; its class accepts in_dim 144 (SMPL 6D) or 54. The
head count is not in the state dict (official default 8); `heads` says it when importing.
torch is needed only to read / write the .pt file (`pip install 'posebert-jax[official]'`).
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from posebert_jax.inference.weights import (ExportError, check_export, make_export, write_export,
                                            write_output)

__all__ = ["OFFICIAL_PE_ROWS", "official_incompatibilities", "to_official_state",
           "from_official_state", "write_official", "read_official", "import_official"]

OFFICIAL_PE_ROWS = 1024
_OFFICIAL_IN_DIMS = (24 * 6, 16 * 3 + 6)


def official_incompatibilities(cfg) -> list[str]:
    """The options of PoseBERTConfig `cfg` the official architecture does not have ([] = ok)."""
    want = dict(arch="posebert", pos_encoding="learned", max_len=OFFICIAL_PE_ROWS,
                init_from="mean", start_filter=0, noise_conditioning=False, visible_gate=False,
                extrapolate=0.0,
                predict_translation=False, regressor_at_end=False, regressor_iters=1)
    return [f"model.{k}={getattr(cfg, k)!r} (official: {v!r})" for k, v in want.items()
            if getattr(cfg, k) != v]


def _block_names(i: int) -> dict[str, tuple[str, bool]]:
    """{official key: (our name, transpose)} of block i (not its regressor)."""
    p, q = f"decoder.layers.{i}", f"blocks/{i}"
    return {f"{p}.0.norm.weight": (f"{q}/attn_norm/scale", False),
            f"{p}.0.norm.bias": (f"{q}/attn_norm/bias", False),
            f"{p}.0.fn.to_qkv.weight": (f"{q}/attn/to_qkv/kernel", True),
            f"{p}.0.fn.to_out.0.weight": (f"{q}/attn/to_out/kernel", True),
            f"{p}.0.fn.to_out.0.bias": (f"{q}/attn/to_out/bias", False),
            f"{p}.1.norm.weight": (f"{q}/ff_norm/scale", False),
            f"{p}.1.norm.bias": (f"{q}/ff_norm/bias", False),
            f"{p}.1.fn.net.0.weight": (f"{q}/ff/fc1/kernel", True),
            f"{p}.1.fn.net.0.bias": (f"{q}/ff/fc1/bias", False),
            f"{p}.1.fn.net.3.weight": (f"{q}/ff/fc2/kernel", True),
            f"{p}.1.fn.net.3.bias": (f"{q}/ff/fc2/bias", False)}


def _regressor_names(i: int, r: int) -> dict[str, tuple[str, bool]]:
    p, q = f"decoder.layers.{i}.2", f"regressors/{r}"
    return {f"{p}.norm.weight": (f"{q}/norm/scale", False),
            f"{p}.norm.bias": (f"{q}/norm/bias", False),
            f"{p}.fn.net.0.weight": (f"{q}/fc1/kernel", True),
            f"{p}.fn.net.0.bias": (f"{q}/fc1/bias", False),
            f"{p}.fn.net.3.weight": (f"{q}/fc2/kernel", True),
            f"{p}.fn.net.3.bias": (f"{q}/fc2/bias", False)}


def to_official_state(arrays: dict, cfg) -> dict[str, np.ndarray]:
    """Our export arrays (see `posebert_jax.inference.weights`) -> the official state dict's arrays."""
    bad = official_incompatibilities(cfg)
    if bad:
        raise ExportError("this model has no official-layout equivalent: " + ", ".join(bad))
    D = cfg.dim
    sd = {"pos.pe": arrays["pos_embedding"].reshape(1, OFFICIAL_PE_ROWS, D),
          "emb.weight": arrays["embed/kernel"].T,
          "emb.bias": arrays["embed/bias"],
          "mask_token": arrays["mask_token"].reshape(1, 1, D)}
    for i in range(cfg.depth):
        names = dict(_block_names(i), **_regressor_names(i, 0 if cfg.share_regressor else i))
        for key, (ours, transpose) in names.items():
            sd[key] = arrays[ours].T if transpose else arrays[ours]
    sd["init_pose"] = arrays["mean_pose"].reshape(1, 1, -1)
    return {k: np.ascontiguousarray(v, np.float32) for k, v in sd.items()}


def _shape(sd, key, where, ndim: int):
    """The shape of sd[key], which must have `ndim` dimensions (the sizes are read from it)."""
    if key not in sd:
        raise ExportError(f"{where}: state dict has no {key!r}")
    shape = tuple(np.shape(sd[key]))
    if len(shape) != ndim:
        raise ExportError(f"{where}: key {key!r} has shape {shape}, the official layout needs "
                          f"{ndim} dimensions")
    return shape


def from_official_state(sd: dict, *, heads: int = 8, dropout: float = 0.1,
                        where: str = "state dict") -> tuple[dict[str, np.ndarray], dict]:
    """An official state dict ({key: array}) -> (our export arrays, export config).

    Sizes come from the shapes (D, input_dim, J, mlp_dim, depth); `heads` splits to_qkv's
    3*H*Dh rows (the state dict does not record it). The regressor is shared when every layer's
    copy is equal. Any missing, extra or mis-shaped key is an ExportError naming it.
    """
    from posebert_jax.config.sections import PoseBERTConfig
    D, in_dim = _shape(sd, "emb.weight", where, 2)
    layers = sorted({int(m.group(1)) for k in sd for m in [re.match(r"decoder\.layers\.(\d+)\.", k)]
                     if m})
    if not layers or layers != list(range(len(layers))):
        raise ExportError(f"{where}: decoder.layers.<i> indices {layers} are not 0..L-1")
    depth = len(layers)
    inner = _shape(sd, "decoder.layers.0.0.fn.to_qkv.weight", where, 2)[0] // 3
    if inner % heads:
        raise ExportError(f"{where}: to_qkv has 3 x {inner} rows, not divisible into {heads} heads "
                          f"(pass the official model's head count)")
    mlp = _shape(sd, "decoder.layers.0.1.fn.net.0.weight", where, 2)[0]
    out = _shape(sd, "decoder.layers.0.2.fn.net.3.weight", where, 2)[0]
    if out % 6:
        raise ExportError(f"{where}: regressor output size {out} is not J * 6")
    regs = [{k: np.asarray(sd[k]) for k in _regressor_names(i, 0) if k in sd} for i in range(depth)]
    shared = all(len(r) == len(regs[0]) and all(np.array_equal(r[k2], regs[0][k1])
                                                 for k1, k2 in zip(regs[0], r)) for r in regs)
    pe_rows = _shape(sd, "pos.pe", where, 3)[1]
    init_pose = np.asarray(sd.get("init_pose", np.zeros((1, 1, out), np.float32)), np.float32)
    try:
        cfg = PoseBERTConfig(input_dim=in_dim, num_joints=out // 6, dim=D, depth=depth,
                             num_heads=heads, head_dim=inner // heads, mlp_dim=mlp,
                             dropout=dropout, max_len=pe_rows, share_regressor=shared,
                             mean_pose=tuple(init_pose.reshape(-1).tolist()))
    except (TypeError, ValueError) as e:
        raise ExportError(f"{where}: the state dict's shapes give no valid model ({e})") from None
    if pe_rows != OFFICIAL_PE_ROWS:
        raise ExportError(f"{where}: 'pos.pe' has shape {_shape(sd, 'pos.pe', where, 3)}, the "
                          f"official layout needs (1, {OFFICIAL_PE_ROWS}, {D})")
    expected = _expected_official_shapes(cfg)
    missing = [k for k in expected if k not in sd]
    if missing:
        raise ExportError(f"{where}: key {missing[0]!r} is missing (expected shape "
                          f"{expected[missing[0]]})")
    extra = sorted(set(sd) - set(expected))
    if extra:
        raise ExportError(f"{where}: unexpected key {extra[0]!r} of shape "
                          f"{tuple(np.shape(sd[extra[0]]))} (not in the official layout)")
    for k, shape in expected.items():
        if tuple(np.shape(sd[k])) != shape:
            raise ExportError(f"{where}: key {k!r} has shape {tuple(np.shape(sd[k]))}, expected "
                              f"{shape}")
    arrays = {"pos_embedding": sd["pos.pe"], "embed/kernel": np.asarray(sd["emb.weight"]).T,
              "embed/bias": sd["emb.bias"], "mask_token": np.asarray(sd["mask_token"]).reshape(D),
              "mean_pose": init_pose.reshape(-1)}
    for i in range(depth):
        names = dict(_block_names(i))
        if not shared or i == 0:
            names.update(_regressor_names(i, 0 if shared else i))
        for key, (ours, transpose) in names.items():
            arrays[ours] = np.asarray(sd[key]).T if transpose else np.asarray(sd[key])
    arrays = {k: np.ascontiguousarray(v, np.float32) for k, v in arrays.items()}
    representation = "rotations" if in_dim == 24 * 6 else None
    config = {"format": "posebert-jax weights", "version": 1, "model": cfg.to_dict(),
              "window": None,
              "input": {"representation": representation, "layout": None,
                        "shape": ["B", "T", in_dim], "mask": "(B, T), 1 = visible", "camera": None},
              "outputs": {"rotmats": ["B", "T", out // 6, 3, 3], "sixd": ["B", "T", out]},
              "skeleton": None, "source": {"official_state_dict": where}}
    if representation == "rotations":
        config["input"]["layout"] = ("per frame the 24 SMPL joints' 6D, R[:, :2] flattened "
                                     "row-major (the official demo's rotmat input)")
    check_export(arrays, config, where=where)
    return arrays, config


def _expected_official_shapes(cfg) -> dict[str, tuple[int, ...]]:
    D, inner, out = cfg.dim, cfg.num_heads * cfg.head_dim, 6 * cfg.num_joints
    shapes = {"pos.pe": (1, OFFICIAL_PE_ROWS, D), "emb.weight": (D, cfg.input_dim),
              "emb.bias": (D,), "mask_token": (1, 1, D), "init_pose": (1, 1, out)}
    for i in range(cfg.depth):
        p = f"decoder.layers.{i}"
        shapes.update({f"{p}.0.norm.weight": (D,), f"{p}.0.norm.bias": (D,),
                       f"{p}.0.fn.to_qkv.weight": (3 * inner, D),
                       f"{p}.0.fn.to_out.0.weight": (D, inner), f"{p}.0.fn.to_out.0.bias": (D,),
                       f"{p}.1.norm.weight": (D,), f"{p}.1.norm.bias": (D,),
                       f"{p}.1.fn.net.0.weight": (cfg.mlp_dim, D),
                       f"{p}.1.fn.net.0.bias": (cfg.mlp_dim,),
                       f"{p}.1.fn.net.3.weight": (D, cfg.mlp_dim), f"{p}.1.fn.net.3.bias": (D,),
                       f"{p}.2.norm.weight": (D,), f"{p}.2.norm.bias": (D,),
                       f"{p}.2.fn.net.0.weight": (cfg.mlp_dim, D + out),
                       f"{p}.2.fn.net.0.bias": (cfg.mlp_dim,),
                       f"{p}.2.fn.net.3.weight": (out, cfg.mlp_dim),
                       f"{p}.2.fn.net.3.bias": (out,)})
    return shapes


def _torch():
    try:
        import torch
    except ImportError as e:
        raise ExportError("the official .pt layout needs torch (pip install "
                          "'posebert-jax[official]', a CPU build: torch==2.13.0)") from e
    return torch


def write_official(model, out, *, force: bool = False) -> Path:
    """Writes a PoseBERT as {"model_state_dict": official state dict} with torch.save."""
    torch = _torch()
    arrays, config = make_export(model)
    sd = to_official_state(arrays, model.cfg)
    state = {k: torch.from_numpy(v.copy()) for k, v in sd.items()}
    cfg = model.cfg
    notes = {"config_json": json.dumps(config),
             "official_kwargs": dict(in_dim=cfg.input_dim, n_jts_out=cfg.num_joints, dim=cfg.dim,
                                     depth=cfg.depth, heads=cfg.num_heads, dim_head=cfg.head_dim,
                                     mlp_dim=cfg.mlp_dim, dropout=cfg.dropout,
                                     share_regressor=int(cfg.share_regressor))}
    if cfg.input_dim not in _OFFICIAL_IN_DIMS:
        notes["warning"] = (f"in_dim={cfg.input_dim}: the official PoseBERT class only builds "
                            f"in_dim 144 (SMPL 6D) or 54; the tensors follow its layout")

    def write(tmp):
        torch.save({"model_state_dict": state, "posebert_jax": notes}, tmp)
    return write_output(out, write, force=force)


def read_official(path) -> dict[str, np.ndarray]:
    """{key: float32 array} of an official checkpoint (its "model_state_dict", or a bare
    state dict), read with torch.load(weights_only=True)."""
    torch = _torch()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ExportError(f"{path}: cannot read as a PyTorch checkpoint ({type(e).__name__}: "
                          f"{str(e)[:300]})") from e
    sd = ck.get("model_state_dict", ck) if isinstance(ck, dict) else None
    if not isinstance(sd, dict) or not all(torch.is_tensor(v) for v in sd.values()):
        raise ExportError(f"{path}: no model_state_dict of tensors in this checkpoint")
    return {k: v.detach().cpu().float().numpy() for k, v in sd.items()}


def import_official(path, out, *, heads: int = 8, force: bool = False,
                    fmt: str | None = None) -> Path:
    """Converts an official checkpoint to our .npz / .safetensors export."""
    arrays, config = from_official_state(read_official(path), heads=heads, where=str(path))
    return write_export(out, arrays, config, fmt=fmt, force=force)
