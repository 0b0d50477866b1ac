"""Non-learned baselines for pose sequences (NumPy/SciPy): fill, smooth, propagate.

Conventions:

* ``mask`` is per frame, 1/True = visible, 0/False = masked or missing (the batches' ``mask``).
  Float masks count as visible when ``> 0.5``. ``mask=None`` means every frame is visible.
  A mask has the shape of the dims up to and including time (e.g. ``(N,)`` or ``(B, N)``);
  a ``(N,)`` mask is shared by all leading dims.
* Rotation baselines take ``(..., N, J, 3, 3)`` rotation matrices or ``(..., N, J, 6)`` 6D
  (``R[..., :, :2]`` flattened, the layout of ``rotations.rotmat_to_sixd``) and always return
  rotation matrices ``(..., N, J, 3, 3)`` in the input's float dtype. The time axis defaults to
  the dim just before the joints (-4 for matrices, -3 for 6D); ``axis`` counts dims of the
  array as given.
* Every sequence (each leading-dim row) needs at least one visible frame, else ValueError.
"""

from __future__ import annotations

import numpy as np
import scipy.ndimage
import scipy.signal
from scipy.spatial.transform import Rotation

from posebert_jax.maths.np_rotations import rotmat_to_sixd, sixd_to_rotmat, slerp_rotmat

__all__ = [
    "nearest_visible_index",
    "fill_nearest",
    "fill_linear",
    "fill_slerp",
    "savgol_baseline",
    "median_filter_baseline",
    "hold_last",
    "linear_extrapolate",
    "no_velocity_baseline",
    "velocity_baseline",
]


# --------------------------------------------------------------------------- masks and filling


def _time_axis(ndim: int, axis: int, feature_dims: int, name: str) -> int:
    ax = axis + ndim if axis < 0 else axis
    if not 0 <= ax < ndim - feature_dims:
        raise ValueError(f"baselines.{name}: time axis {axis} invalid for an array of {ndim} dims")
    return ax


def _visible(mask, lead_shape: tuple[int, ...], name: str) -> np.ndarray:
    """Boolean visibility of shape ``lead_shape`` (= array dims up to and including time)."""
    if mask is None:
        return np.ones(lead_shape, dtype=bool)
    m = np.asarray(mask)
    m = m > 0.5 if m.dtype != bool else m
    try:
        m = np.broadcast_to(m, lead_shape)
    except ValueError:
        raise ValueError(
            f"baselines.{name}: mask shape {np.shape(mask)} does not match the array's "
            f"dims up to time {lead_shape}"
        ) from None
    if not m.any(axis=-1).all():
        raise ValueError(f"baselines.{name}: a sequence has no visible frame to fill from")
    return m


def _prev_next(vis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the last visible frame ``<= t`` (-1 if none) and the first ``>= t`` (N if none)."""
    n = vis.shape[-1]
    ar = np.arange(n)
    prev = np.maximum.accumulate(np.where(vis, ar, -1), axis=-1)
    nxt = np.flip(np.minimum.accumulate(np.flip(np.where(vis, ar, n), -1), axis=-1), -1)
    return prev, nxt


def nearest_visible_index(mask) -> np.ndarray:
    """For each frame, the index of the nearest visible frame (itself if visible).

    ``mask (..., N)`` -> int ``(..., N)``; ties (equidistant) go to the earlier frame.
    """
    vis = _visible(mask, np.shape(mask), "nearest_visible_index")
    n = vis.shape[-1]
    ar = np.arange(n)
    prev, nxt = _prev_next(vis)
    d_prev = np.where(prev >= 0, ar - prev, n + 1)
    d_next = np.where(nxt < n, nxt - ar, n + 1)
    return np.where(d_prev <= d_next, prev, nxt)


def _gather_time(x: np.ndarray, idx: np.ndarray, ax: int) -> np.ndarray:
    """``x[..., idx[..., t], ...]`` along axis ``ax``; ``idx`` has x's dims up to ``ax``."""
    idx = idx.reshape(idx.shape + (1,) * (x.ndim - ax - 1))
    return np.take_along_axis(x, idx, axis=ax)


def fill_nearest(x, mask, *, axis: int = 0) -> np.ndarray:
    """Copy into every masked frame the nearest visible frame (ties -> the earlier one).

    ``x (N, ...)`` (or ``(L..., N, ...)`` with ``axis`` = the time axis), ``mask (N,)`` or
    ``(L..., N)``. Returns a new array of x's shape and dtype; visible frames are unchanged.
    """
    x = np.asarray(x)
    ax = _time_axis(x.ndim, axis, 0, "fill_nearest")
    vis = _visible(mask, x.shape[: ax + 1], "fill_nearest")
    return _gather_time(x, nearest_visible_index(vis), ax)


def _bracket(vis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame: visible neighbours ``a <= t <= b`` and the fraction ``w = (t-a)/(b-a)``.

    Before the first / after the last visible frame both neighbours are that frame (w = 0):
    the ends are held, not extrapolated. Visible frames get ``a = b = t``, w = 0.
    """
    prev, nxt = _prev_next(vis)
    n = vis.shape[-1]
    a = np.where(prev >= 0, prev, nxt)
    b = np.where(nxt < n, nxt, prev)
    span = b - a
    w = np.where(span > 0, (np.arange(n) - a) / np.maximum(span, 1), 0.0)
    return a, b, w


def fill_linear(x, mask, *, axis: int = 0) -> np.ndarray:
    """Linear interpolation of masked frames between the visible frames around them (any
    feature array, e.g. root translation); ends are held at the first / last visible frame.

    ``x (N, ...)`` (or with leading dims and ``axis``), ``mask (N,)``/``(L..., N)``; float out.
    Visible frames are unchanged.
    """
    x = np.asarray(x)
    dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.dtype(np.float64)
    ax = _time_axis(x.ndim, axis, 0, "fill_linear")
    vis = _visible(mask, x.shape[: ax + 1], "fill_linear")
    a, b, w = _bracket(vis)
    x64 = x.astype(np.float64)
    xa, xb = _gather_time(x64, a, ax), _gather_time(x64, b, ax)
    w = w.reshape(w.shape + (1,) * (x.ndim - ax - 1))
    out = xa + w * (xb - xa)
    keep = vis.reshape(vis.shape + (1,) * (x.ndim - ax - 1))
    return np.where(keep, x64, out).astype(dtype, copy=False)


def fill_slerp(rotmats, mask, *, axis: int | None = None) -> np.ndarray:
    """Slerp of every joint's rotation across each run of masked frames (shortest path, at
    constant angular speed from the last visible frame before to the first one after);
    frames before the first / after the last visible frame hold it.

    ``rotmats (..., N, J, 3, 3)`` or 6D ``(..., N, J, 6)`` -> ``(..., N, J, 3, 3)``; visible
    frames are returned unchanged (re-orthonormalised for 6D input).
    """
    six, ax, dtype = _as_sixd(rotmats, axis, "fill_slerp")
    r = sixd_to_rotmat(six) if np.asarray(rotmats).shape[-1] == 6 else np.asarray(rotmats, np.float64)
    vis = _visible(mask, r.shape[: ax + 1], "fill_slerp")
    a, b, w = _bracket(vis)
    ra, rb = _gather_time(r, a, ax), _gather_time(r, b, ax)
    w = np.broadcast_to(w.reshape(w.shape + (1,) * (r.ndim - ax - 3)), ra.shape[:-2])
    out = slerp_rotmat(ra, rb, w)
    keep = vis.reshape(vis.shape + (1,) * (r.ndim - ax - 1))
    return np.where(keep, r, out).astype(dtype, copy=False)


# --------------------------------------------------------------------------- rotation input


def _as_sixd(rot, axis: int | None, name: str) -> tuple[np.ndarray, int, np.dtype]:
    """Accept ``(..., J, 3, 3)`` or ``(..., J, 6)``; return float64 6D, time axis, out dtype."""
    r = np.asarray(rot)
    dtype = r.dtype if np.issubdtype(r.dtype, np.floating) else np.dtype(np.float64)
    if r.ndim >= 4 and r.shape[-2:] == (3, 3):
        ax = _time_axis(r.ndim, -4 if axis is None else axis, 3, name)
        six = rotmat_to_sixd(r.astype(np.float64))
    elif r.ndim >= 3 and r.shape[-1] == 6:
        ax = _time_axis(r.ndim, -3 if axis is None else axis, 2, name)
        six = r.astype(np.float64)
    else:
        raise ValueError(
            f"baselines.{name}: expected rotations (..., N, J, 3, 3) or 6D (..., N, J, 6), "
            f"got shape {r.shape}"
        )
    return six, ax, dtype


def _filter_window(window: int, n: int, order: int, name: str) -> int:
    """Savitzky-Golay window for a sequence of n frames: the largest odd ``<= min(window, n)``.

    Returns 0 (= no filtering) when that is ``<= order`` (too short to fit the polynomial).
    """
    if window < 1 or window % 2 == 0:
        raise ValueError(f"baselines.{name}: window must be a positive odd int, got {window}")
    w = min(window, n if n % 2 else n - 1)
    return w if w > order else 0


def savgol_baseline(rotmats, mask=None, window: int = 9, order: int = 2, *,
                    axis: int | None = None, mode: str = "interp") -> np.ndarray:
    """Savitzky-Golay baseline of the paper: fill, smooth in 6D, back to rotations.

    ``rotmats (..., N, J, 3, 3)`` or 6D ``(..., N, J, 6)``; ``mask (N,)`` / ``(..., N)`` or
    None. Masked frames get the nearest visible frame (ties -> earlier), then
    ``scipy.signal.savgol_filter(window, order, mode)`` runs along time on the 6D values of
    every joint and Gram-Schmidt maps back to ``(..., N, J, 3, 3)``. Visible frames are
    smoothed too (this is the denoiser). Sequences shorter than ``window`` use the largest odd
    window ``<= N``; if that is ``<= order`` (e.g. N <= 2 with order 2) no filtering is done
    and the result is the filled input, re-orthonormalised.
    """
    six, ax, dtype = _as_sixd(rotmats, axis, "savgol_baseline")
    if order < 0:
        raise ValueError(f"baselines.savgol_baseline: order must be >= 0, got {order}")
    vis = _visible(mask, six.shape[: ax + 1], "savgol_baseline")
    six = _gather_time(six, nearest_visible_index(vis), ax)
    w = _filter_window(window, six.shape[ax], order, "savgol_baseline")
    if w:
        six = scipy.signal.savgol_filter(six, w, order, axis=ax, mode=mode)
    return sixd_to_rotmat(six).astype(dtype, copy=False)


def median_filter_baseline(rotmats, mask=None, window: int = 5, *,
                           axis: int | None = None) -> np.ndarray:
    """Median-filter baseline: fill masked frames (nearest), running median in 6D, Gram-Schmidt.

    Same shapes and mask rules as :func:`savgol_baseline`. ``scipy.ndimage.median_filter``
    with size ``window`` along time only (1 elsewhere) and ``mode="nearest"`` edges, which
    also handles sequences shorter than the window.
    """
    six, ax, dtype = _as_sixd(rotmats, axis, "median_filter_baseline")
    if window < 1:
        raise ValueError(f"baselines.median_filter_baseline: window must be >= 1, got {window}")
    vis = _visible(mask, six.shape[: ax + 1], "median_filter_baseline")
    six = _gather_time(six, nearest_visible_index(vis), ax)
    size = tuple(window if i == ax else 1 for i in range(six.ndim))
    six = scipy.ndimage.median_filter(six, size=size, mode="nearest")
    return sixd_to_rotmat(six).astype(dtype, copy=False)


# --------------------------------------------------------------------------- propagation


def _anchor_indices(vis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame t: ``a`` = last visible <= t (or the first visible if none), ``b`` = last
    visible < a (-1 if none), and the step ``k = t - a`` (0 where there was no visible before t).
    """
    prev, nxt = _prev_next(vis)
    first = nxt[..., :1]
    a = np.where(prev >= 0, prev, first)
    # Last visible strictly before each frame, then looked up at a.
    before = np.concatenate([np.full(prev.shape[:-1] + (1,), -1), prev[..., :-1]], axis=-1)
    b = np.take_along_axis(before, a, axis=-1)
    k = np.arange(vis.shape[-1]) - a
    k = np.where(prev >= 0, k, 0)
    return a, b, k


def hold_last(x, mask, *, axis: int = 0) -> np.ndarray:
    """Causal fill: every masked frame copies the last visible frame before it.

    Frames before the first visible one copy the first visible one. ``x (N, ...)`` (or with
    leading dims and ``axis``), ``mask (N,)``/``(L..., N)``. Visible frames are unchanged.
    """
    x = np.asarray(x)
    ax = _time_axis(x.ndim, axis, 0, "hold_last")
    vis = _visible(mask, x.shape[: ax + 1], "hold_last")
    a, _, _ = _anchor_indices(vis)
    return _gather_time(x, a, ax)


def linear_extrapolate(x, mask, *, axis: int = 0) -> np.ndarray:
    """Constant-velocity extrapolation of any feature array (e.g. root translation, 6D).

    A masked frame t after visible frames ``b < a <= t`` (``a`` the last visible, ``b`` the one
    before it) gets ``x[a] + (t - a) * (x[a] - x[b]) / (a - b)``; with a single visible frame
    before t the velocity is zero; frames before the first visible one copy it.
    Visible frames are unchanged. Output is float (x's dtype if floating).
    """
    x = np.asarray(x)
    dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.dtype(np.float64)
    ax = _time_axis(x.ndim, axis, 0, "linear_extrapolate")
    vis = _visible(mask, x.shape[: ax + 1], "linear_extrapolate")
    a, b, k = _anchor_indices(vis)
    x64 = x.astype(np.float64)
    xa = _gather_time(x64, a, ax)
    xb = _gather_time(x64, np.maximum(b, 0), ax)
    rate = np.where(b >= 0, k / np.maximum(a - b, 1), 0.0)
    rate = rate.reshape(rate.shape + (1,) * (x.ndim - ax - 1))
    out = xa + rate * (xa - xb)
    keep = vis.reshape(vis.shape + (1,) * (x.ndim - ax - 1))
    return np.where(keep, x64, out).astype(dtype, copy=False)


def no_velocity_baseline(rotmats, mask, *, axis: int | None = None) -> np.ndarray:
    """Future-prediction baseline "no velocity": repeat the last visible pose (:func:`hold_last`).

    ``rotmats (..., N, J, 3, 3)`` or 6D ``(..., N, J, 6)`` -> ``(..., N, J, 3, 3)``.
    """
    six, ax, dtype = _as_sixd(rotmats, axis, "no_velocity_baseline")
    out = sixd_to_rotmat(hold_last(six, mask, axis=ax))
    return out.astype(dtype, copy=False)


def velocity_baseline(rotmats, mask, *, axis: int | None = None,
                      space: str = "rotvec", damping: float = 1.0) -> np.ndarray:
    """Future-prediction baseline "velocity": extrapolate with the last visible velocity.

    For a masked frame t with last visible frames ``b < a <= t`` (per joint, local rotations):

    * ``space="rotvec"``: constant angular velocity, ``R_t = R_a exp(r (t-a)/(a-b))`` with
      ``r = log(R_b^T R_a)`` (axis-angle of the relative rotation, body frame);
    * ``space="sixd"``: :func:`linear_extrapolate` on 6D, then Gram-Schmidt.

    damping lam < 1 ("damped velocity", rotvec only): the step count t - a becomes
    lam + lam^2 + ... + lam^(t-a), so the motion slows and stops after ~1 / (1 - lam) frames'
    worth of the last step (1.0: constant velocity).
    Zero velocity with a single visible frame before t; frames before the first visible one
    copy it. Visible frames are returned unchanged (re-orthonormalised for 6D input).
    """
    six, ax, dtype = _as_sixd(rotmats, axis, "velocity_baseline")
    if not 0.0 < damping <= 1.0 or (damping < 1.0 and space != "rotvec"):
        raise ValueError(f"baselines.velocity_baseline: damping must be in (0, 1] (below 1 with "
                         f"space='rotvec' only), got {damping!r} with space={space!r}")
    if space == "sixd":
        return sixd_to_rotmat(linear_extrapolate(six, mask, axis=ax)).astype(dtype, copy=False)
    if space != "rotvec":
        raise ValueError(
            f"baselines.velocity_baseline: space must be 'rotvec' or 'sixd', got {space!r}"
        )
    r = sixd_to_rotmat(six)
    vis = _visible(mask, r.shape[: ax + 1], "velocity_baseline")
    a, b, k = _anchor_indices(vis)
    if damping < 1.0:
        k = damping * (1.0 - damping ** k) / (1.0 - damping)
    ra = _gather_time(r, a, ax)
    rb = _gather_time(r, np.maximum(b, 0), ax)
    rate = np.where(b >= 0, k / np.maximum(a - b, 1), 0.0)
    rate = rate.reshape(rate.shape + (1,) * (r.ndim - ax - 3))
    rel = np.einsum("...ji,...jk->...ik", rb, ra)  # R_b^T R_a
    flat = rel.reshape(-1, 3, 3)
    step = Rotation.from_matrix(flat).as_rotvec().reshape(rel.shape[:-2] + (3,))
    delta = Rotation.from_rotvec((step * rate[..., None]).reshape(-1, 3)).as_matrix()
    out = ra @ delta.reshape(ra.shape)
    keep = vis.reshape(vis.shape + (1,) * (r.ndim - ax - 1))
    return np.where(keep, r, out).astype(dtype, copy=False)
