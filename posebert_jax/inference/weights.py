"""The export contract: a PoseBERT as plain float32 arrays + a JSON config, checked both ways.

An `.npz` / `.safetensors` export holds one float32 array per parameter, named by its path in
the Flax model joined with "/" (`embed/kernel`, `blocks/0/attn/to_qkv/kernel`,
`regressors/0/fc1/kernel`, `mask_token`, `pos_embedding`, ...; kernels are (in, out)), plus the
effective starting pose `mean_pose` (J*6,) [and `mean_transl` (3,)], plus `config_json`: a JSON
string (in the .safetensors metadata) with

    format, version     "posebert-jax weights", 1
    model               PoseBERTConfig.to_dict(): input_dim, num_joints, every forward option
    window              the training window length T (any T <= model.max_len works)
    input               representation ("rotations", "keypoints3d", "keypoints3d+2d"), a layout
                        description, and the camera (focal, image_size) of camera-centric models
    outputs             names and shapes of the outputs
    skeleton            names, parents, offsets (metres), units -- or null when unknown
    source              the work dir and step it came from

`posebert_jax.inference.numpy_forward` runs such a file with NumPy alone; `load_model(path)` rebuilds the
Flax model. A file with a missing, extra, mis-shaped or non-finite array, or a config that does
not describe those arrays, is refused (`ExportError`, naming the array and both shapes). Every
write goes to a temporary file renamed into place; an existing output needs `force=True`.

The other layouts (`official`, `onnx_export`) and the `export` command build on this module.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Callable

import numpy as np

from posebert_jax.common.files import atomic_write
from posebert_jax.inference import numpy_forward as npf

__all__ = ["ExportError", "FORMAT", "VERSION", "param_arrays", "expected_shapes",
           "make_export", "check_export", "write_export", "write_output", "read_export",
           "load_model", "load_export", "model_from_export", "max_relative_error"]

FORMAT = "posebert-jax weights"
VERSION = 1

_LAYOUTS = {
    "rotations": "per frame the J joints' 6D, each R[:, :2] flattened row-major "
                 "(r00, r01, r10, r11, r20, r21), joints in skeleton order: J*6 numbers",
    "keypoints3d": "per frame K keypoints, bone lengths normalised, root at the origin, rotated "
                   "to the canonical frame, then the 6D of that rotation: 3K+6 numbers",
    "keypoints3d+2d": "keypoints3d (3K+6) then the 2D keypoints normalised to [-1, 1] by half the "
                      "larger image side (2K): 5K+6 numbers",
}


class ExportError(ValueError):
    """A weights file or export request that cannot be honoured (names the file and problem)."""


# ---------------------------------------------------------------------------- arrays <-> model
def _name(path) -> str:
    return "/".join(str(getattr(p, "key", getattr(p, "idx", p))) for p in path)


def param_arrays(model) -> dict[str, np.ndarray]:
    """{"/"-joined parameter path: float32 array} of a PoseBERT's nnx.Param leaves."""
    from flax import nnx
    return {_name(path): np.asarray(v[...], np.float32)
            for path, v in nnx.to_flat_state(nnx.state(model, nnx.Param))}


def _constants(cfg) -> dict[str, np.ndarray]:
    """The starting pose [and translation] the model's forward uses, stored beside its weights."""
    from posebert_jax.models.heads import mean_pose, mean_translation
    out = {"mean_pose": mean_pose(cfg)}
    if cfg.predict_translation:
        out["mean_transl"] = mean_translation(cfg)
    return out


def expected_shapes(cfg) -> dict[str, tuple[int, ...]]:
    """{name: shape} of every array an export of a model with PoseBERTConfig `cfg` holds."""
    from flax import nnx

    from posebert_jax.models.posebert import PoseBERT
    abstract = nnx.eval_shape(lambda: PoseBERT(cfg, rngs=nnx.Rngs(0)))
    shapes = {_name(p): tuple(v.shape) for p, v in nnx.to_flat_state(nnx.state(abstract, nnx.Param))}
    shapes.update({k: v.shape for k, v in _constants(cfg).items()})
    return shapes


def make_export(model, *, window: int | None = None, representation: str | None = None,
                skeleton=None, camera: dict | None = None, source: dict | None = None
                ) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, config) of a PoseBERT: its parameters + constants, and the JSON config."""
    cfg = model.cfg
    if cfg.arch != "posebert":
        raise ExportError(f"only PoseBERT models export (model.arch={cfg.arch!r})")
    arrays = dict(param_arrays(model), **_constants(cfg))
    outputs = {"rotmats": ["B", "T", cfg.num_joints, 3, 3], "sixd": ["B", "T", 6 * cfg.num_joints]}
    if cfg.predict_translation:
        outputs["transl_params"] = ["B", "T", 3]
    config = {
        "format": FORMAT, "version": VERSION,
        "model": cfg.to_dict(),
        "window": None if window is None else int(window),
        "input": {"representation": representation,
                  "layout": _LAYOUTS.get(representation),
                  "shape": ["B", "T", cfg.input_dim],
                  "mask": "(B, T), 1 = visible frame, 0 = missing (its values are never read)",
                  "camera": camera},
        "outputs": outputs,
        "skeleton": None if skeleton is None else skeleton.to_dict(),
        "source": source,
    }
    config = json.loads(json.dumps(config))   # exactly what a file gives back (lists, not tuples)
    check_export(arrays, config, where="export")
    return arrays, config


def check_export(arrays: dict, config: dict, *, where: str = "weights"):
    """The PoseBERTConfig of a valid (arrays, config) pair; else ExportError naming the problem.

    Checks: the format tag, the model config (every key known, values valid), every array the
    config needs present with its shape, no extra array, floating and finite values, the
    constants equal to the config's (mean_pose / mean_transl), the skeleton's joint count.
    """
    from posebert_jax.config.sections import PoseBERTConfig
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise ExportError(f"{where}: not a posebert-jax weights file (config_json format "
                          f"{config.get('format') if isinstance(config, dict) else None!r}, "
                          f"expected {FORMAT!r})")
    if config.get("version") != VERSION:
        raise ExportError(f"{where}: weights format version {config.get('version')!r}; this "
                          f"posebert-jax reads version {VERSION}")
    try:
        cfg = PoseBERTConfig.from_dict(config["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise ExportError(f"{where}: config_json model entry is invalid: {e}") from e
    if cfg.arch != "posebert":
        raise ExportError(f"{where}: model.arch={cfg.arch!r}; only PoseBERT weights are supported")
    want = expected_shapes(cfg)
    missing = sorted(set(want) - set(arrays))
    if missing:
        raise ExportError(f"{where}: array {missing[0]!r} is missing (the config needs shape "
                          f"{want[missing[0]]})" + (f"; {len(missing) - 1} more missing: "
                                                    f"{missing[1:6]}" if len(missing) > 1 else ""))
    extra = sorted(set(arrays) - set(want))
    if extra:
        raise ExportError(f"{where}: unexpected array {extra[0]!r} of shape "
                          f"{tuple(np.shape(arrays[extra[0]]))} (a model with this config has no "
                          f"such parameter)" + (f"; also {extra[1:6]}" if len(extra) > 1 else ""))
    for name, shape in want.items():
        a = np.asarray(arrays[name])
        if a.shape != shape:
            raise ExportError(f"{where}: array {name!r} has shape {a.shape}, the config needs "
                              f"{shape}")
        if not np.issubdtype(a.dtype, np.floating):
            raise ExportError(f"{where}: array {name!r} has dtype {a.dtype}, expected float32")
        if not np.all(np.isfinite(a)):
            raise ExportError(f"{where}: array {name!r} holds non-finite values")
    for name, value in _constants(cfg).items():
        if not np.array_equal(np.asarray(arrays[name], np.float32), value):
            raise ExportError(f"{where}: array {name!r} does not match the config's "
                              f"model.{name} (config and weights disagree)")
    _check_described_fields(config, cfg, where)
    return cfg


def _check_described_fields(config: dict, cfg, where: str) -> None:
    """The config_json fields a loader reads besides the model: input, window, skeleton."""
    from posebert_jax.maths.skeleton import Skeleton
    inp = config.get("input")
    if not isinstance(inp, dict):
        raise ExportError(f"{where}: config_json field 'input' is {type(inp).__name__}, expected "
                          "an object with the representation")
    rep = inp.get("representation")
    if rep is not None and rep not in _LAYOUTS:
        raise ExportError(f"{where}: config_json field 'input.representation' is {rep!r}, "
                          f"expected one of {sorted(_LAYOUTS)}")
    camera = inp.get("camera")
    if camera is not None and not (isinstance(camera, dict) and "focal" in camera
                                   and "image_size" in camera):
        raise ExportError(f"{where}: config_json field 'input.camera' must be null or "
                          "{focal, image_size}")
    window = config.get("window")
    if window is not None and (not isinstance(window, int) or isinstance(window, bool)
                               or not 1 <= window <= cfg.max_len):
        raise ExportError(f"{where}: config_json field 'window' is {window!r}; the model takes "
                          f"windows of 1 to model.max_len = {cfg.max_len} frames")
    sk = config.get("skeleton")
    if sk is None:
        return
    if not isinstance(sk, dict):
        raise ExportError(f"{where}: config_json field 'skeleton' is {type(sk).__name__}, "
                          "expected null or {names, parents, offsets, units}")
    try:
        skeleton = Skeleton.from_dict(sk)
    except (KeyError, TypeError, ValueError) as e:
        raise ExportError(f"{where}: config_json field 'skeleton' is not a valid skeleton "
                          f"({type(e).__name__}: {e})") from None
    if skeleton.num_joints != cfg.num_joints:
        raise ExportError(f"{where}: config_json field 'skeleton' has {skeleton.num_joints} "
                          f"joints, the model {cfg.num_joints}")


def model_from_export(arrays: dict, config: dict, *, where: str = "weights"):
    """A PoseBERT holding exactly `arrays` (validated first)."""
    import jax.numpy as jnp
    from flax import nnx

    from posebert_jax.models.posebert import PoseBERT
    cfg = check_export(arrays, config, where=where)
    model = PoseBERT(cfg, rngs=nnx.Rngs(0))
    flat = nnx.to_flat_state(nnx.state(model, nnx.Param))
    nnx.update(model, nnx.from_flat_state(
        [(p, jnp.asarray(np.asarray(arrays[_name(p)], np.float32))) for p, _ in flat]))
    return model


# ---------------------------------------------------------------------------- files
def write_output(path: str | os.PathLike, data: bytes | Callable[[str], object], *,
                 force: bool = False) -> Path:
    """`atomic_write` of an export output (`data`: the bytes, or a function writing a temporary
    path). An existing `path` is refused unless `force`, and a missing folder is named, both as
    an ExportError; on any failure nothing is left behind."""
    path = Path(path)
    refused = f"{path}: already exists (pass --force / force=True to overwrite)"
    if path.exists() and not force:
        raise ExportError(refused)
    if not path.parent.is_dir():
        raise ExportError(f"{path}: folder {path.parent} does not exist")
    try:
        return atomic_write(path, data, overwrite=force)
    except FileExistsError as e:  # appeared while writing
        raise ExportError(refused) from e


def write_export(path, arrays: dict, config: dict, *, fmt: str | None = None,
                 force: bool = False) -> Path:
    """Writes (arrays, config) as .npz (default) or .safetensors (`fmt` or the suffix)."""
    fmt = fmt or ("safetensors" if str(path).endswith(".safetensors") else "npz")
    check_export(arrays, config, where=str(path))
    text = json.dumps(config)
    arrays = {k: np.ascontiguousarray(v, np.float32) for k, v in sorted(arrays.items())}
    if fmt == "npz":
        def write(tmp):
            with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a name
                np.savez(f, config_json=np.array(text), **arrays)
        return write_output(path, write, force=force)
    if fmt == "safetensors":
        try:
            from safetensors.numpy import save
        except ImportError as e:
            raise ExportError("--format safetensors needs the safetensors package "
                              "(pip install 'posebert-jax[export]')") from e
        return write_output(path, save(arrays, metadata={"config_json": text}), force=force)
    raise ExportError(f"{path}: write_export writes npz or safetensors, not {fmt!r}")


def read_export(path) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, config) of an .npz / .safetensors export, validated."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such weights file")
    try:
        w = npf.load_weights(path)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as e:
        raise ExportError(f"{path}: cannot read as a weights file ({type(e).__name__}: {e})") from e
    if "config_json" not in w:
        raise ExportError(f"{path}: no config_json entry; not a posebert-jax weights file")
    try:
        config = npf.read_config(w)
    except json.JSONDecodeError as e:
        raise ExportError(f"{path}: config_json is not valid JSON ({e})") from e
    arrays = {k: v for k, v in w.items() if k != "config_json"}
    check_export(arrays, config, where=str(path))
    return arrays, config


def load_export(path):
    """(PoseBERT, config dict) of an export file: the model holds the file's exact weights."""
    arrays, config = read_export(path)
    return model_from_export(arrays, config, where=str(path)), config


def load_model(path):
    """The Flax PoseBERT of an .npz / .safetensors export (round trip exact).

    `model(inputs (B, T, input_dim), mask (B, T))` is the inference forward (no dropout key):
    a dict with `rotmats` (B, T, J, 3, 3), `sixd` (B, T, J*6) [and `transl_params` (B, T, 3)].
    """
    return load_export(path)[0]



def max_relative_error(a, b) -> float:
    """max |a - b| / max |b| (b the reference): the error measure of the export checks."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), math.ulp(1.0)))
