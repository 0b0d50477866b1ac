"""ONNX export of PoseBERT's inference graph with jax2onnx (optional extra `onnx`).

    posebert-jax export WORKDIR --format onnx --out posebert.onnx

Graph: inputs `inputs` (B, T, input_dim) float32 and `mask` (B, T) float32 (1 = visible) ->
`rotmats` (B, T, J, 3, 3) [and `transl_params` (B, T, 3)]. B is always dynamic; T is dynamic in
[1, max_len] ([3, max_len] for models using the window roughness, whose T < 3 branch is static),
except with pos_encoding="sine", whose table is computed for a fixed T (the export's window).

Two conversion details, neither changing the maths (the export test checks the graph against
the JAX model in onnxruntime):
* dropout layers are swapped for identities in an inference copy of the model (jax2onnx's
  Dropout plugin does not take a per-call `rngs`, and inference needs none);
* while converting, three helpers of model.py are swapped for equal-maths variants that
  jax2onnx converts with a symbolic T: frame numbers come from a cumsum (not arange(T), which
  it cannot broadcast against (B, T)) in float32 (exact below 2**24 frames),
  `fill_linear_visible` finds the previous / next visible frame by a masked max / min over a
  (B, T, T) grid (jax2onnx lowers cummax only for a static T, and onnxruntime rejects its int32
  MaxPool), and `temporal_filter` gathers its shifted copies at clipped indices instead
  of slicing a padded concatenation (jax2onnx mis-shapes concatenation along a symbolic axis).
"""
from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import numpy as np

from posebert_jax.inference.weights import ExportError, write_output

__all__ = ["export_onnx", "onnx_inference_fn", "onnx_session"]


def _jax2onnx():
    try:
        import jax2onnx
    except ImportError as e:
        raise ExportError("--format onnx needs jax2onnx and onnx (pip install "
                          "'posebert-jax[onnx]'; see the README for the pins)") from e
    return jax2onnx


def _frame_index(visible):
    """(B, T) float32 frame numbers 0..T-1, built without arange(T) (jax2onnx cannot broadcast
    an arange of a symbolic length against (B, T))."""
    import jax.numpy as jnp
    return jnp.cumsum(jnp.ones(visible.shape, jnp.float32), axis=1) - 1.0


def _fill_nearest_float_index(values, visible, fallback):
    """model.fill_nearest_visible with the frame distances built from `_frame_index`."""
    import jax.numpy as jnp
    t = _frame_index(visible)                                            # (B, T)
    T1 = t[:, -1:, None] + 2.0                                           # T + 1
    dist = jnp.abs(t[:, :, None] - t[:, None, :])                        # (B, T, T)
    dist = jnp.where(visible[:, None, :], dist, T1)
    src = jnp.argmin(dist, axis=-1)
    filled = jnp.take_along_axis(values, src[..., None], axis=1)
    any_vis = jnp.any(visible, axis=1)[:, None, None]
    return jnp.where(any_vis, filled, jnp.asarray(fallback, values.dtype))


def _temporal_filter_gather(values, weights):
    """model.temporal_filter with each shifted copy gathered at clipped frame indices (the same
    edge replication) instead of sliced from a padded concatenation (jax2onnx mis-shapes a
    concatenation along a symbolic axis)."""
    import jax.numpy as jnp
    t = _frame_index(values[..., 0])
    last = t[:, -1:]
    r = weights.shape[0] // 2
    out = 0.0
    for k in range(weights.shape[0]):
        idx = jnp.clip(t + float(k - r), 0.0, last).astype(jnp.int32)
        out = out + weights[k] * jnp.take_along_axis(values, idx[..., None], axis=1)
    return out


def _fill_linear_float_index(values, visible, fallback):
    """model.fill_linear_visible with the previous / next visible frame found by a masked max /
    min over a (B, T, T) frame grid (jax2onnx lowers cummax / cummin for a static T only)."""
    import jax.numpy as jnp
    t = _frame_index(visible)                                            # (B, T)
    T = t[:, -1:] + 1.0
    ti, si = t[:, :, None], t[:, None, :]                                # query t, source s
    vis_s = visible[:, None, :]
    prev = jnp.max(jnp.where(vis_s & (si <= ti), si, -1.0), axis=-1)     # (B, T)
    nxt = jnp.min(jnp.where(vis_s & (si >= ti), si, T[:, :, None]), axis=-1)
    has_prev, has_next = prev >= 0, nxt < T
    p = jnp.where(has_prev, prev, jnp.where(has_next, nxt, 0.0))
    n = jnp.where(has_next, nxt, p)
    vp = jnp.take_along_axis(values, p.astype(jnp.int32)[..., None], axis=1)
    vn = jnp.take_along_axis(values, n.astype(jnp.int32)[..., None], axis=1)
    w = jnp.where(n > p, (t - p) / jnp.maximum(n - p, 1.0), 0.0)[..., None].astype(values.dtype)
    filled = vp + w * (vn - vp)
    any_vis = jnp.any(visible, axis=1)[:, None, None]
    return jnp.where(any_vis, filled, jnp.asarray(fallback, values.dtype))


@contextlib.contextmanager
def _onnx_friendly():
    from posebert_jax.models import heads as model_lib
    from jax._src.export import shape_poly
    # jax2onnx's gather lowering deep-copies instructions holding symbolic dims, hence their
    # SymbolicScope; a copied scope is rebuilt half-initialised (its constraints are hashed
    # before its rules exist) and would be a different scope anyway: share the one scope.
    scope_cls = shape_poly.SymbolicScope
    had_deepcopy = "__deepcopy__" in scope_cls.__dict__
    saved_deepcopy = scope_cls.__dict__.get("__deepcopy__")
    scope_cls.__deepcopy__ = lambda self, memo: self
    names = ("fill_linear_visible", "fill_nearest_visible", "temporal_filter")
    saved = [getattr(model_lib, n) for n in names]
    for n, f in zip(names, (_fill_linear_float_index, _fill_nearest_float_index,
                            _temporal_filter_gather)):
        setattr(model_lib, n, f)
    try:
        yield
    finally:
        for n, f in zip(names, saved):
            setattr(model_lib, n, f)
        if had_deepcopy:
            scope_cls.__deepcopy__ = saved_deepcopy
        else:
            del scope_cls.__deepcopy__


def _without_dropout(model):
    """A copy of `model` whose nnx.Dropout layers are identities (inference graph)."""
    from flax import nnx

    class _Identity(nnx.Module):
        rate = 0.0  # the model may read the rate itself (and then skips a zero-rate layer)

        def __call__(self, x, deterministic=True, rngs=None):
            return x

    copy = nnx.clone(model)
    for path, mod in list(copy.iter_modules()):
        if isinstance(mod, nnx.Dropout):
            parent = copy
            for p in path[:-1]:
                parent = parent[p] if isinstance(p, int) else getattr(parent, p)
            setattr(parent, path[-1], _Identity())
    return copy


def onnx_inference_fn(model):
    """f(inputs, mask) -> rotmats [, transl_params]: the function the ONNX graph computes."""
    m = _without_dropout(model)
    with_t = model.cfg.predict_translation

    def f(inputs, mask):
        out = m(inputs, mask)
        return (out["rotmats"], out["transl_params"]) if with_t else out["rotmats"]
    return f


def export_onnx(model, out, *, window: int | None = None, force: bool = False,
                opset: int = 23) -> Path:
    """Writes the ONNX inference graph of a PoseBERT to `out` (see the module docstring)."""
    jax2onnx = _jax2onnx()
    import jax
    import jax.numpy as jnp
    cfg = model.cfg
    if cfg.arch != "posebert":
        raise ExportError(f"only PoseBERT models export to ONNX (model.arch={cfg.arch!r})")
    rough = cfg.noise_conditioning or cfg.visible_gate or (
        cfg.init_from == "input" and cfg.start_filter and cfg.start_filter_gate)
    if cfg.pos_encoding == "sine":
        if not window:
            raise ExportError("a sine-PE model exports for a fixed window: pass window=T")
        (B,) = jax.export.symbolic_shape("B")
        T = int(window)
    else:
        hi = [f"T <= {cfg.max_len}"] if cfg.pos_encoding == "learned" else []
        B, T = jax.export.symbolic_shape("B, T", constraints=[f"T >= {3 if rough else 1}", *hi])
    specs = [jax.ShapeDtypeStruct((B, T, cfg.input_dim), jnp.float32),
             jax.ShapeDtypeStruct((B, T), jnp.float32)]
    names = ["rotmats", "transl_params"] if cfg.predict_translation else ["rotmats"]
    fn = onnx_inference_fn(model)
    # jax2onnx probes optional plugin examples (dm_pix, equinox, ...) and logs each miss.
    logging.getLogger("jax2onnx").setLevel(logging.ERROR)
    logging.getLogger("onnx_ir").setLevel(logging.ERROR)
    with _onnx_friendly():
        try:
            proto = jax2onnx.to_onnx(fn, specs, model_name="posebert", opset=opset,
                                     input_names=["inputs", "mask"], output_names=names)
        except Exception as e:
            raise ExportError(f"jax2onnx could not convert the model ({type(e).__name__}: "
                              f"{str(e)[:500]})") from e
    return write_output(out, proto.SerializeToString(), force=force)


def onnx_session(path, *, threads: int | None = None):
    """An onnxruntime CPU InferenceSession of an exported graph."""
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise ExportError("running the ONNX graph needs onnxruntime "
                          "(pip install 'posebert-jax[onnx]')") from e
    so = ort.SessionOptions()
    so.log_severity_level = 3  # no warnings about initializers its optimiser drops
    if threads:
        so.intra_op_num_threads = threads
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def run_onnx(session, inputs, mask) -> dict[str, np.ndarray]:
    """{output name: array} of the graph on (inputs (B, T, input_dim), mask (B, T))."""
    feeds = {"inputs": np.asarray(inputs, np.float32), "mask": np.asarray(mask, np.float32)}
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(names, feeds)))
