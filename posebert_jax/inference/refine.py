"""Refine a user's motion with a trained model: the pipeline behind `posebert-jax refine`
(`inference.refine_files` reads and writes the files).

    posebert-jax refine --model RUN_DIR_OR_WEIGHTS --input clip.npz --out clip_refined.npz

Inputs (the model's skeleton order):
  .npz with `rotmats` (F, J, 3, 3) local rotations, or `poses` (F, 3J) axis-angle, optional
  `trans` (F, 3) (passed through; missing frames interpolated), optional `mask` (F,) (1 observed,
  0 missing); a frame holding NaN/inf is missing too. Other keys (any name) are copied unchanged.
  Keypoint-trained models read `joints3d` (F, K, 3) (and `joints2d` (F, K, 2), normalised to
  [-1, 1], for "keypoints3d+2d"; projected from joints3d when absent) and write `rotmats` (the
  regressed local rotations), `joints3d` (their forward kinematics, the input's bone scale, at the
  input's root position) and, for camera models, `transl` (camera-frame root position).
  .bvh (BVH-trained models): the same hierarchy out, rotation channels refined; its names and
  parents must equal the skeleton saved with the model (a model whose skeleton is unknown, e.g.
  a work dir whose store moved and that saved none, refuses BVH input).
Output: the same keys, every frame filled, plus `mask` as given (all ones when none was given).

The pipeline (`refine_rotmats`), each step measured in benchmarks/refine_robustness.py:
1. outlier frames (a pose far from the running median of its neighbours, relative to the clip's
   own deviation level: jitter bursts, swapped poses) are treated as missing;
2. gaps longer than `long_gap` frames (default half the window, where windows start to hold no
   observed frame) are pre-filled by slerp and shown to the model as observations, so windows
   inside a long gap see a plausible motion instead of nothing;
3. the model runs on overlapping windows (`evaluate.predict_sequence`, triangle blend);
4. inside long gaps the output is blended towards the slerp interpolation with the distance
   from the nearest observed frame (model near the edges, interpolation deep inside);
5. noise fallback (`RefineOptions.noise_fallback`), by the clip's estimated noise level s
   (`estimate_noise_level`; thresholds and filters chosen on LAFAN1 validation frames of both
   clips, `benchmarks/tune_refine.py`): s < 0.008 rad (clean) keeps observed frames as given;
   from 0.016 rad observed frames get 0.7 SG(input) + 0.3 model (a model trained on 0 / 0.05 rad
   noise is not better than SG there: its visible-frame gate takes such input for clean); from
   0.08 rad on, SG of the model's output (the model removes most noise and outliers, SG the
   frame-to-frame jitter left); linear ramps
   between. Missing frames always come from the model.
"""
from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

from posebert_jax.evaluation import baselines
from posebert_jax.maths.np_rotations import rotmat_to_sixd, sixd_to_rotmat, slerp_rotmat

__all__ = ["RefineError", "RefineModel", "RefineOptions", "load_refine_model", "refine_rotmats",
           "model_stage", "finish_refine", "ModelStage",
           "gap_structure", "detect_outliers",
           "estimate_noise_level"]


class RefineError(ValueError):
    """A model or motion file `refine` cannot use; the message names the file and the problem."""

    def __init__(self, path, problem: str):
        super().__init__(f"{os.fspath(path)}: {problem}")


@dataclasses.dataclass
class RefineModel:
    """What refine needs of a trained model.

    predict(inputs (B, T, D), mask (B, T)) -> {"sixd" (B, T, J*6), "rotmats", ...}.
    """
    predict: Callable
    window: int
    representation: str
    num_joints: int
    input_dim: int
    skeleton: object | None  # skeleton.Skeleton (names, parents, offsets) or None if unknown
    source: str
    data_cfg: object | None = None


@dataclasses.dataclass(frozen=True)
class RefineOptions:
    reject_outliers: bool = True
    outlier_factor: float = 3.0       # outlier: deviation > factor x the clip's median deviation
    outlier_min_rad: float = 0.15     # ... and > this mean angle (rad) over the joints
    long_gap: int | None = None       # gaps longer than this are slerp-prefilled (None: window//2)
    blend_start: float | None = None  # distance (frames) to the nearest observed frame where the
    blend_end: float | None = None    # blend to slerp starts / is complete (None: T/4, T/2)
    noise_fallback: bool = True       # combine with Savitzky-Golay by the estimated noise level:
    keep_below: float = 0.008         #   below: observed frames kept as they are (clean input)
    blend_below: float = 0.016        #   up to: ramp to SG(input) on observed frames
    smooth_above: float = 0.08        #   from:  SG(model output) everywhere (ramped in between)
    low_noise_sg_weight: float = 0.7  #   SG(input)'s share there (the rest: the model)
    low_sg_window: int = 13           # SG (window, order) of the input at low noise ...
    low_sg_order: int = 2
    high_sg_window: int = 7           # ... and of the model output at high noise
    high_sg_order: int = 2
    # The fallback's values above: chosen on validation only (benchmarks/tune_refine.py, 16 distinct
    # trials of 20, every error model of benchmarks/refine_robustness.py, the 3 seed models of
    # the README's refine table), on the default LAFAN1 store (--test2-val-fraction 0.1:
    # validation from both clips, 985 frames); geometric mean of 1 mm + MPJPE 0.920x the values
    # a search on test.bvh's 655 validation frames alone had chosen.
    batch_size: int = 256

    # The knobs that act after the model has run (`finish_refine`): a search over them
    # (`inference.refine_tuning`) runs the model once per clip.
    FINISHING = ("noise_fallback", "keep_below", "blend_below", "smooth_above",
                 "low_noise_sg_weight", "low_sg_window", "low_sg_order", "high_sg_window",
                 "high_sg_order", "blend_start", "blend_end")


# ------------------------------------------------------------------------------ model loading
def load_refine_model(spec: str | os.PathLike) -> RefineModel:
    """A training work dir (best checkpoint) or an exported weights file (`weights.load_model`)."""
    import functools
    path = Path(spec)
    if path.is_dir():
        from posebert_jax.evaluation.trained import trained_skeleton
        from posebert_jax.training.train import load_trained
        trainer, params, cfg = load_trained(path)
        # A moved store leaves rotation .npz files usable; keypoints and BVH refuse on None.
        skeleton, _ = trained_skeleton(path, cfg)
        return RefineModel(functools.partial(trainer.predict, params), cfg.data.window,
                           cfg.data.representation, cfg.model.num_joints, cfg.model.input_dim,
                           skeleton, str(path), cfg.data)
    if path.is_file():
        return _weights_model(path)
    raise RefineError(path, "no such work dir or weights file")


def _weights_model(path: Path) -> RefineModel:
    """An exported .npz / .safetensors (`weights.load_export`): its window, input and skeleton."""
    import jax
    from flax import nnx

    from posebert_jax.config.sections import DataConfig
    from posebert_jax.inference import weights
    from posebert_jax.maths.skeleton import Skeleton
    try:
        model, config = weights.load_export(path)
    except (weights.ExportError, OSError) as e:
        raise RefineError(path, f"not a usable weights file ({e})") from None
    graphdef, params = nnx.split(model)

    @jax.jit
    def predict(x, m):
        out = nnx.merge(graphdef, params)(x, m)
        return {k: v for k, v in out.items() if not k.startswith("layers")}

    rep = config["input"].get("representation") or "rotations"
    camera = config["input"].get("camera") or {}
    window = int(config.get("window") or min(16, model.cfg.max_len))
    data_cfg = DataConfig(representation=rep, window=window,
                          **({"focal": float(camera["focal"]),
                              "image_size": tuple(camera["image_size"])} if camera else {}))
    skeleton = Skeleton.from_dict(config["skeleton"]) if config.get("skeleton") else None
    return RefineModel(predict, data_cfg.window, rep, model.cfg.num_joints, model.cfg.input_dim,
                       skeleton, str(path), data_cfg)


# ------------------------------------------------------------------------------- pure maths
def gap_structure(visible: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """visible (F,) bool -> (prev, next, gap_len, dist), each (F,).

    prev / next: last observed frame <= t (-1 if none) / first >= t (F if none); gap_len: length
    of the run of missing frames t lies in (0 if observed); dist: frames to the nearest observed.
    """
    F = len(visible)
    t = np.arange(F)
    prev = np.maximum.accumulate(np.where(visible, t, -1))
    nxt = np.minimum.accumulate(np.where(visible, t, F)[::-1])[::-1]
    gap_len = np.where(visible, 0, nxt - prev - 1)
    dist = np.minimum(np.where(prev >= 0, t - prev, F + 1), np.where(nxt < F, nxt - t, F + 1))
    return prev, nxt, gap_len, dist


def _angle(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) between rotation stacks (..., 3, 3)."""
    c = (np.einsum("...ij,...ij->...", A, B) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def frame_deviation(rotmats: np.ndarray, visible: np.ndarray, window: int = 7) -> np.ndarray:
    """(F,) mean over joints of the angle between each frame and the running median (in 6D,
    over `window` frames, missing frames filled by the nearest observed one)."""
    ref = baselines.median_filter_baseline(rotmats, visible, window=window)
    return _angle(rotmats.astype(np.float64), ref.astype(np.float64)).mean(-1)


def detect_outliers(rotmats: np.ndarray, visible: np.ndarray, *, factor: float = 3.0,
                    min_rad: float = 0.15) -> np.ndarray:
    """(F,) bool: observed frames whose deviation from the running median exceeds both `factor`
    times the clip's median deviation and `min_rad`. Gaussian noise raises every frame's
    deviation alike and is left to the model; isolated swapped or jittered frames stand out."""
    if visible.sum() < 7:
        return np.zeros(len(visible), bool)
    dev = frame_deviation(rotmats, visible)
    typical = np.median(dev[visible])
    return visible & (dev > factor * typical) & (dev > min_rad)


def estimate_noise_level(rotmats: np.ndarray, visible: np.ndarray) -> float:
    """Estimated per-component std (rad) of axis-angle noise R exp(eps), eps ~ N(0, s^2 I), on
    the observed frames (F, J, 3, 3).

    To first order the noise moves each rotation column by R (eps x e_c), an isotropic 2-D
    Gaussian of variance s^2 per direction; the second difference along time over runs of three
    observed frames removes smooth motion and has 6x that variance, so |d2 column|^2 ~ 6 s^2 chi2_2
    and s = sqrt(median / (6 * 2 ln 2)) (the median: robust to outlier frames). Smooth real motion
    adds a small positive bias (~0.004 rad on LAFAN1 at 30 fps).
    """
    R = rotmats.astype(np.float64)[..., :2]                       # (F, J, 3, 2) two columns
    v3 = visible[:-2] & visible[1:-1] & visible[2:]
    if v3.sum() < 3:
        return 0.0
    d2 = (R[:-2] - 2 * R[1:-1] + R[2:])[v3]
    sq = np.sum(d2 ** 2, axis=-2)                                  # (n, J, 2)
    return float(np.sqrt(np.median(sq) / (6.0 * 2.0 * np.log(2.0))))


def _timed_windows(model: RefineModel, inputs, mask, batch_size: int) -> tuple[dict, dict]:
    """`evaluate.predict_sequence` over (F, D) inputs, plus its cost: total seconds (XLA compiles
    each new batch shape on first use) and the warm per-frame cost (the last batch re-run once)."""
    import jax
    from posebert_jax.evaluation.evaluate import predict_sequence
    calls = []

    def predict(x, m):
        calls.append((x, m))
        return model.predict(x, m)

    t0 = time.perf_counter()
    res = predict_sequence(predict, inputs, mask, model.window, batch_size=batch_size)
    seconds = time.perf_counter() - t0
    x, m = calls[-1]
    t1 = time.perf_counter()
    jax.block_until_ready(model.predict(x, m))
    warm = (time.perf_counter() - t1) / x.shape[0] * sum(c[0].shape[0] for c in calls)
    F = len(inputs)
    return res, {"model_seconds": seconds, "ms_per_frame": 1000.0 * seconds / F,
                 "warm_ms_per_frame": 1000.0 * warm / F}


def _lerp6(A: np.ndarray, B: np.ndarray, w) -> np.ndarray:
    """(1 - w) A + w B in 6D, back to rotations; w scalar or broadcastable to (F, J)."""
    w = np.asarray(w, np.float64)[..., None, None] if np.ndim(w) else float(w)
    six = (1.0 - w) * rotmat_to_sixd(A.astype(np.float64)) + w * rotmat_to_sixd(B.astype(np.float64))
    return sixd_to_rotmat(six).astype(np.float32)


def _noise_fallback(out, rot, visible, noise, o: RefineOptions) -> np.ndarray:
    """The model output combined with Savitzky-Golay by the noise level (module docstring, 5)."""
    a_keep = np.clip((noise - o.keep_below) / (o.blend_below - o.keep_below), 0.0, 1.0)
    a_smooth = np.clip((noise - o.blend_below) / (o.smooth_above - o.blend_below), 0.0, 1.0)
    v = visible[:, None]
    res = out
    if a_smooth < 1.0:
        given = np.where(v[..., None, None], rot, out)
        low = _lerp6(out, baselines.savgol_baseline(rot, visible, o.low_sg_window, o.low_sg_order),
                     o.low_noise_sg_weight)
        low = np.where(v[..., None, None], low, out)
        res = given if a_keep == 0.0 else _lerp6(given, low, a_keep) if a_keep < 1.0 else low
    if a_smooth > 0.0:
        high = baselines.savgol_baseline(out, None, o.high_sg_window,
                                         o.high_sg_order).astype(np.float32)
        res = _lerp6(res, high, a_smooth) if a_smooth < 1.0 else high
    return res


def _blend_weight(dist: np.ndarray, long: np.ndarray, start: float, end: float) -> np.ndarray:
    """Weight of the interpolation (0..1) per frame: 0 outside long gaps, ramping from `start`
    to `end` frames away from the nearest observed frame."""
    ramp = np.clip((dist - start) / max(end - start, 1e-9), 0.0, 1.0)
    return np.where(long, ramp, 0.0)


@dataclasses.dataclass(frozen=True)
class ModelStage:
    """What `refine_rotmats` has before its finishing steps (noise fallback, long-gap blend):
    the model has run. `finish_refine` turns it into the result for any finishing options."""
    rot: np.ndarray       # (F, J, 3, 3) the input, identity on missing frames
    visible: np.ndarray   # (F,) observed and not an outlier
    outliers: np.ndarray  # (F,) frames dropped as outliers
    long: np.ndarray      # (F,) frames inside gaps longer than long_gap
    dist: np.ndarray      # (F,) frames to the nearest observed frame
    interp: np.ndarray    # (F, J, 3, 3) slerp fill of the missing frames
    out: np.ndarray       # (F, J, 3, 3) the model's output
    noise: float          # estimate_noise_level on the observed frames
    window: int
    cost: dict


def model_stage(model: RefineModel, rotmats: np.ndarray, visible: np.ndarray,
                options: RefineOptions = RefineOptions()) -> ModelStage:
    """Steps 1-3 of the pipeline (outliers, long-gap prefill, the model on windows)."""
    F, J = rotmats.shape[:2]
    visible = np.asarray(visible, bool).copy()
    rot = np.where(visible[:, None, None, None], rotmats, np.eye(3, dtype=np.float32)).astype(
        np.float32)
    outliers = np.zeros(F, bool)
    if options.reject_outliers:
        outliers = detect_outliers(rot, visible, factor=options.outlier_factor,
                                   min_rad=options.outlier_min_rad)
        visible &= ~outliers
    T = model.window
    long_gap = options.long_gap if options.long_gap is not None else max(T // 2, 1)
    _, _, gap_len, dist = gap_structure(visible)
    long = gap_len > long_gap
    interp = baselines.fill_slerp(rot, visible)
    seen = visible | long                 # long gaps shown to the model as their slerp
    inputs = (rotmat_to_sixd(interp).reshape(F, J * 6) * seen[:, None]).astype(np.float32)
    res, cost = _timed_windows(model, inputs, seen.astype(np.float32), options.batch_size)
    return ModelStage(rot, visible, outliers, long, dist, interp,
                      np.asarray(res["rotmats"], np.float32), estimate_noise_level(rot, visible),
                      T, cost)


def finish_refine(stage: ModelStage, options: RefineOptions = RefineOptions()
                  ) -> tuple[np.ndarray, dict]:
    """Steps 4-5 (noise fallback, long-gap blend) on a `model_stage`: only the FINISHING
    options act here."""
    out, F, J = stage.out, *stage.out.shape[:2]
    if options.noise_fallback:
        out = _noise_fallback(out, stage.rot, stage.visible, stage.noise, options)
    T = stage.window
    start = options.blend_start if options.blend_start is not None else T / 4
    end = options.blend_end if options.blend_end is not None else T / 2
    w = _blend_weight(stage.dist, stage.long, start, end)
    if np.any(w > 0):
        out = slerp_rotmat(out, stage.interp, np.broadcast_to(w[:, None], (F, J))).astype(np.float32)
    info = {"frames": F, "observed": int(stage.visible.sum()), "outliers": int(stage.outliers.sum()),
            "long_gap_frames": int(stage.long.sum()), "noise_estimate_rad": stage.noise,
            "noise_fallback": bool(options.noise_fallback), **stage.cost}
    return out, info


def refine_rotmats(model: RefineModel, rotmats: np.ndarray, visible: np.ndarray,
                   options: RefineOptions = RefineOptions()) -> tuple[np.ndarray, dict]:
    """The refine pipeline on local rotations (see the module docstring).

    rotmats (F, J, 3, 3) (values of missing frames ignored), visible (F,) bool with at least one
    True -> (refined (F, J, 3, 3) float32, info dict: outliers, long-gap frames, noise estimate,
    model seconds and ms per frame).
    """
    return finish_refine(model_stage(model, rotmats, visible, options), options)
