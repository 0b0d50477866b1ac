"""Reading SMPL / MANO body-model files into NumPy arrays (the data side: no JAX).

The official SMPL / MANO `.pkl` files are latin1 pickles written by Python 2 whose arrays may be
chumpy `Ch` objects or scipy sparse matrices; they are read without chumpy installed (a chumpy
class unpickles into a stub that keeps its state, whose "x" holds the array). `.npz` files with
the same keys are read with `allow_pickle=False`. `body_model.load_body_model` wraps the result
into the JAX `BodyModel` used by LBS; data preparation (`prepare amass --body-model`) reads the
arrays here and never imports JAX.
"""
from __future__ import annotations

import io
import os
import pickle
from typing import Any

import numpy as np

from posebert_jax.maths.skeleton import SMPL_PARENTS

__all__ = ["BodyModelFormatError", "read_body_model", "rest_joints_np", "REQUIRED_KEYS", "MANO_KEYS"]

REQUIRED_KEYS = ("v_template", "shapedirs", "posedirs", "J_regressor", "weights",
                 "kintree_table", "f")
MANO_KEYS = ("hands_components", "hands_mean")
_ROOT_SENTINELS = (-1, 2**32 - 1)  # Python-2 SMPL files store the root's parent as uint32 -1


class BodyModelFormatError(ValueError):
    """A body-model file is unreadable, lacks a key or has an array of the wrong shape."""


class _ChumpyStub:
    """Stands in for any chumpy class while unpickling: keeps the pickled state.

    A pickled chumpy `Ch` is `NEWOBJ(chumpy.ch.Ch)` + `BUILD(state)` with the value in state["x"].
    """

    def __init__(self, *args, **kwargs):  # protocol-0/1 pickles may call the class
        self.state = {}

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            merged = {}
            for part in state:
                if isinstance(part, dict):
                    merged.update(part)
            state = merged
        self.state = state if isinstance(state, dict) else {"x": state}


class _BodyModelUnpickler(pickle.Unpickler):
    """Maps chumpy classes to `_ChumpyStub` and old module paths to their modern homes."""

    def find_class(self, module, name):
        if module == "chumpy" or module.startswith("chumpy."):
            return _ChumpyStub
        if module.startswith("scipy.sparse"):
            # Old scipy module paths (scipy.sparse.csc, .csr, ...) moved to private modules.
            import scipy.sparse
            if hasattr(scipy.sparse, name):
                return getattr(scipy.sparse, name)
        if module.startswith("numpy.core"):  # numpy 2 renamed numpy.core -> numpy._core
            module = "numpy._core" + module[len("numpy.core"):]
        return super().find_class(module, name)


def _to_ndarray(value: Any, path, key: str) -> np.ndarray:
    """A loaded value (ndarray, chumpy stub, scipy sparse, list) -> a dense ndarray."""
    for _ in range(8):  # a Ch's "x" may itself be a Ch
        if not isinstance(value, _ChumpyStub):
            break
        if "x" not in value.state:
            raise BodyModelFormatError(
                f"{path}: key {key!r} is a chumpy expression without a stored value "
                f"(state keys {sorted(value.state)}); only plain chumpy.Ch arrays can be read")
        value = value.state["x"]
    if hasattr(value, "toarray") and hasattr(value, "nnz"):  # scipy sparse (any format)
        value = value.toarray()
    try:
        arr = np.asarray(value)
    except Exception as e:  # pragma: no cover - exotic objects
        raise BodyModelFormatError(f"{path}: key {key!r} cannot be read as an array ({e})") from e
    if arr.dtype == object:
        raise BodyModelFormatError(f"{path}: key {key!r} holds Python objects, not numbers")
    return arr


def _read_raw(path) -> dict:
    path_s = os.fspath(path)
    if not os.path.exists(path_s):
        raise FileNotFoundError(f"{path_s}: no such body-model file")
    if path_s.endswith(".npz"):
        try:
            with np.load(path_s, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except ValueError as e:  # object arrays, corrupt zip members
            raise BodyModelFormatError(f"{path_s}: cannot read the .npz ({e})") from e
        except Exception as e:
            raise BodyModelFormatError(f"{path_s}: not a readable .npz file ({e})") from e
    with open(path_s, "rb") as fh:
        data = fh.read()
    try:
        obj = _BodyModelUnpickler(io.BytesIO(data), encoding="latin1").load()
    except Exception as e:
        raise BodyModelFormatError(f"{path_s}: not a readable body-model pickle ({type(e).__name__}: {e})") from e
    if not isinstance(obj, dict):
        raise BodyModelFormatError(f"{path_s}: the pickle holds a {type(obj).__name__}, expected a dict")
    return obj


def _check_shape(path, key, arr, expected):
    """expected: tuple of ints or None (any size)."""
    ok = arr.ndim == len(expected) and all(e is None or e == s for e, s in zip(expected, arr.shape))
    if not ok:
        exp = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise BodyModelFormatError(
            f"{os.fspath(path)}: key {key!r} has shape {tuple(arr.shape)}, expected {exp}")


def read_body_model(path, *, kind: str | None = None) -> dict:
    """Load an SMPL-family model (.pkl as distributed, or .npz with the same keys).

    Args:
      path: SMPL / SMPL-H / MANO file (.pkl: latin1 pickle, chumpy arrays and scipy sparse
        matrices are read without chumpy; .npz: plain arrays).
      kind: "smpl" or "mano"; inferred when None (MANO keys present -> "mano"; 24 joints with the
        SMPL tree -> "smpl"; otherwise None).
    Returns:
      dict of dense NumPy arrays (v_template, shapedirs, posedirs, J_regressor, weights, faces
      int32, MANO: hands_components, hands_mean (45,)), parents (root normalised to -1), kind.
    Raises:
      BodyModelFormatError (a ValueError) naming the file and the missing key / wrong shape.
    """
    raw = _read_raw(path)
    p = os.fspath(path)
    missing = [k for k in REQUIRED_KEYS if k not in raw]
    if missing:
        raise BodyModelFormatError(f"{p}: missing key(s) {missing} (found {sorted(map(str, raw))})")
    a = {k: _to_ndarray(raw[k], p, k) for k in REQUIRED_KEYS}
    _check_shape(p, "v_template", a["v_template"], (None, 3))
    _check_shape(p, "kintree_table", a["kintree_table"], (2, None))
    V, J = a["v_template"].shape[0], a["kintree_table"].shape[1]
    _check_shape(p, "shapedirs", a["shapedirs"], (V, 3, None))
    _check_shape(p, "posedirs", a["posedirs"], (V, 3, 9 * (J - 1)))
    _check_shape(p, "J_regressor", a["J_regressor"], (J, V))
    _check_shape(p, "weights", a["weights"], (V, J))
    _check_shape(p, "f", a["f"], (None, 3))

    parents = [int(x) for x in a["kintree_table"][0].astype(np.int64)]
    parents = [-1 if x in _ROOT_SENTINELS else x for x in parents]
    for j, q in enumerate(parents):
        if not ((j == 0 and q == -1) or 0 <= q < j):
            raise BodyModelFormatError(
                f"{p}: kintree_table gives joint {j} the parent {q}; expected the root (joint 0, "
                "parent -1) first and every parent before its child")
    faces = a["f"]
    if not np.issubdtype(faces.dtype, np.integer) or (faces.size and (faces.min() < 0 or faces.max() >= V)):
        raise BodyModelFormatError(f"{p}: key 'f' must hold integer vertex indices in [0, {V})")

    hands = {}
    has_mano = [k for k in MANO_KEYS if k in raw]
    if kind is None:
        kind = "mano" if has_mano else ("smpl" if tuple(parents) == SMPL_PARENTS else None)
    if kind == "mano":
        for k in MANO_KEYS:
            if k not in raw:
                raise BodyModelFormatError(f"{p}: missing MANO key {k!r}")
        hc = _to_ndarray(raw["hands_components"], p, "hands_components")
        hm = _to_ndarray(raw["hands_mean"], p, "hands_mean")
        n_hand = 3 * (J - 1)
        _check_shape(p, "hands_components", hc, (None, n_hand))
        if hc.shape[0] > n_hand:
            raise BodyModelFormatError(f"{p}: key 'hands_components' has shape {hc.shape}, "
                                       f"expected at most {n_hand} rows")
        if hm.shape not in ((n_hand,), (1, n_hand)):
            _check_shape(p, "hands_mean", hm, (n_hand,))
        hands = dict(hands_components=hc, hands_mean=hm.reshape(-1))
    elif kind not in ("smpl", None):
        raise ValueError(f"read_body_model: kind must be 'smpl', 'mano' or None, got {kind!r}")

    return dict(v_template=a["v_template"], shapedirs=a["shapedirs"], posedirs=a["posedirs"],
                J_regressor=a["J_regressor"], weights=a["weights"], faces=faces.astype(np.int32),
                parents=tuple(parents), kind=kind, **hands)


def rest_joints_np(arrays: dict, betas=None) -> np.ndarray:
    """Rest joint positions (J, 3) float64 of `read_body_model`'s arrays for `betas` (default 0)."""
    v = np.asarray(arrays["v_template"], np.float64)
    if betas is not None and len(betas):
        b = np.asarray(betas, np.float64)
        v = v + np.einsum("vcb,b->vc", np.asarray(arrays["shapedirs"], np.float64)[..., :len(b)], b)
    return np.asarray(arrays["J_regressor"], np.float64) @ v
