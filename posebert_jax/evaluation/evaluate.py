"""Evaluation on whole sequences: the one path from clean motion to scores, for every input
representation (rotations, 3D keypoints, 3D + 2D keypoints).

    clean (N, J, 3, 3) + root (N, 3)
      -> SequenceModel.place        the model's frame (the camera frame for camera-centric models)
      -> make_task_input            perturbation: axis-angle noise, dropped frames (mask)
      -> SequenceModel.run          encode with the model's own InputEncoder, sliding windows,
                                    stitched (predict_sequence), every frame's rotations
      -> baselines on the same perturbed rotations (nearest, slerp, Savitzky-Golay, median)
      -> metrics                    FK joint positions with the root at the origin, mm

Joint positions come from forward kinematics of the local rotations with the root at the origin
(root orientation included, translation dropped); errors in
mm. The tasks built on this path (drop curve, future prediction, in-betweening, MPVPE) are in
`tasks.py`.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from posebert_jax.evaluation import baselines
from posebert_jax.evaluation import metrics
from posebert_jax.data.pipeline import window_starts
from posebert_jax.maths.kinematics import positions_root_at_origin
from posebert_jax.data.masking import rotation_noise
from posebert_jax.maths.np_rotations import sixd_to_rotmat
from posebert_jax.data.representations import rotations_to_input
from posebert_jax.maths.skeleton import Skeleton


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One perturbation of clean motion: Gaussian axis-angle noise on visible frames and/or
    dropped frames (in blocks of 1..max_block frames, or independently with drop_mode="random")."""
    name: str
    noise_std: float = 0.0      # rad, on every visible frame
    drop_fraction: float = 0.0  # fraction of frames removed
    max_block: int = 8
    seed: int = 0
    drop_mode: str = "blocks"   # "blocks" | "random" (each frame independently, exact count)

    def __post_init__(self):
        if self.drop_mode not in ("blocks", "random"):
            raise ValueError(f"TaskSpec.drop_mode must be 'blocks' or 'random', got {self.drop_mode!r}")
        if not 0.0 <= self.drop_fraction < 1.0:
            raise ValueError(f"TaskSpec.drop_fraction must be in [0, 1), got {self.drop_fraction}")


DENOISE = TaskSpec("denoise", noise_std=0.05)
FILL = TaskSpec("fill", drop_fraction=0.3)

METHODS = ("input", "slerp", "savgol", "median", "posebert")  # "input" = nearest-filled input


def drop_mask(rng: np.random.Generator, n: int, fraction: float, max_block: int) -> np.ndarray:
    """(n,) float mask with ~`fraction` of frames set to 0 in random blocks; never all dropped."""
    mask = np.ones(n, np.float32)
    target = int(round(fraction * n))
    while n - mask.sum() < target:
        length = int(rng.integers(1, max_block + 1))
        start = int(rng.integers(0, max(n - length, 0) + 1))
        mask[start:start + length] = 0.0
    if mask.sum() == 0:
        mask[n // 2] = 1.0
    return mask


def random_drop_mask(rng: np.random.Generator, n: int, fraction: float) -> np.ndarray:
    """(n,) float mask with exactly round(fraction n) frames (a uniform subset) set to 0,
    keeping at least one frame."""
    mask = np.ones(n, np.float32)
    k = min(int(round(fraction * n)), n - 1)
    mask[rng.choice(n, size=k, replace=False)] = 0.0
    return mask


def make_task_input(rotmats: np.ndarray, task: TaskSpec) -> tuple[np.ndarray, np.ndarray]:
    """Clean (N, J, 3, 3) -> (perturbed rotmats, mask (N,)); deterministic for task.seed."""
    rng = np.random.default_rng(task.seed)
    noisy = rotation_noise(rng, rotmats, task.noise_std) if task.noise_std > 0 else rotmats.copy()
    if task.drop_fraction <= 0:
        mask = np.ones(len(rotmats), np.float32)
    elif task.drop_mode == "random":
        mask = random_drop_mask(rng, len(rotmats), task.drop_fraction)
    else:
        mask = drop_mask(rng, len(rotmats), task.drop_fraction, task.max_block)
    return noisy.astype(np.float32), mask


def _batched(predict_fn, inputs: np.ndarray, mask: np.ndarray, batch_size: int) -> dict:
    """predict_fn over (W, T, ...) windows in batches, each padded (masked windows) to a power
    of two so a jitted predict compiles for a few shapes only; -> outputs of the W windows."""
    W = len(inputs)
    outs = []
    for b in range(0, W, batch_size):
        x, m = inputs[b:b + batch_size], mask[b:b + batch_size]
        n = len(x)
        size = min(batch_size, 1 << max(n - 1, 0).bit_length())
        if size > n:
            x = np.concatenate([x, np.zeros((size - n,) + x.shape[1:], x.dtype)])
            m = np.concatenate([m, np.zeros((size - n,) + m.shape[1:], m.dtype)])
        o = jax.device_get(predict_fn(jnp.asarray(x), jnp.asarray(m)))
        outs.append({k: np.asarray(v)[:n] for k, v in o.items()
                     if np.ndim(v) >= 1 and np.shape(v)[0] == size})
    return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def predict_sequence(predict_fn, inputs: np.ndarray, mask: np.ndarray, window: int, *,
                     stride: int | None = None, blend: str = "average",
                     batch_size: int = 256) -> dict:
    """Runs a windowed model over a whole sequence and stitches the outputs.

    `predict_fn(inputs (B, T, D), mask (B, T)) -> {"sixd": (B, T, J*6), "rotmats": ..., ...}`.
    blend="average" (default): every frame is the mean of the 6D outputs of all windows that
    cover it, weighted by a triangle that peaks at the window centre, then Gram-Schmidt (other
    per-frame outputs, e.g. translation, are averaged alike); stride defaults to T/8. Each frame
    then draws on several windows, the seams between windows blur out, and frames near a
    window's edge (where the model sees one side only) weigh little.
    blend="centre": each frame takes the window in which it sits closest to the centre (stride
    defaults to T/2). A sequence shorter than the window is padded with masked frames.
    """
    if blend not in ("average", "centre"):
        raise ValueError(f"predict_sequence: blend must be 'average' or 'centre', got {blend!r}")
    n = len(inputs)
    stride = stride or max(window // (8 if blend == "average" else 2), 1)
    if n < window:  # pad with masked frames (mask 0 = missing: the model never reads them)
        pad = window - n
        inputs = np.concatenate([inputs, np.zeros((pad,) + inputs.shape[1:], inputs.dtype)])
        mask = np.concatenate([mask, np.zeros(pad, mask.dtype)])
    starts = window_starts(len(inputs), window, stride)
    idx = starts[:, None] + np.arange(window)[None]                       # (W, T)
    out = _batched(predict_fn, inputs[idx], mask[idx], batch_size)
    out = {k: v for k, v in out.items() if v.ndim >= 2 and v.shape[1] == window}
    if blend == "average":
        tri = 1.0 - np.abs(np.arange(window) - (window - 1) / 2.0) / (window / 2.0)  # > 0
        wsum = np.zeros(len(inputs))
        np.add.at(wsum, idx.reshape(-1), np.broadcast_to(tri, idx.shape).reshape(-1))
        res = {}
        for k in [k for k in out if k != "rotmats"]:
            v = out[k].reshape(idx.shape + (-1,)).astype(np.float64)
            acc = np.zeros((len(inputs), v.shape[-1]))
            np.add.at(acc, idx.reshape(-1), (v * tri[None, :, None]).reshape(-1, v.shape[-1]))
            res[k] = (acc / wsum[:, None]).reshape((len(inputs),) + out[k].shape[2:])[:n]
        if "sixd" not in res:
            raise ValueError("predict_sequence: blend='average' needs the model's 'sixd' output")
        J = res["sixd"].shape[-1] // 6
        res["rotmats"] = sixd_to_rotmat(res["sixd"].reshape(n, J, 6)).astype(np.float32)
        return res
    # For each frame, the window whose centre is nearest.
    centre = starts + (window - 1) / 2.0
    frames = np.arange(len(inputs))
    covers = (frames[:, None] >= starts[None]) & (frames[:, None] < starts[None] + window)
    dist = np.where(covers, np.abs(frames[:, None] - centre[None]), np.inf)
    w = np.argmin(dist, axis=1)
    t = frames - starts[w]
    return {k: v[w, t][:n] for k, v in out.items()}


# ============================================================================================
# the model side of the one path


@dataclasses.dataclass(frozen=True)
class SequenceModel:
    """A trained windowed model and how to feed it any motion, whatever its input representation.

    predict_fn(inputs (B, T, Din), mask (B, T)) -> {"sixd", "rotmats", ...} (`Trainer.predict`
    with its params bound). encoder: the training pipeline's `data.InputEncoder` (None = the 6D
    of the rotations). camera: the camera-centric variant; `place` then moves each sequence into
    the camera frame at the validation batches' fixed placement, and the ground truth is compared
    in that frame too. frame_step: the model was trained on every k-th frame (`data.frame_step`):
    each of the k phases of a sequence is run separately and the results interleaved.
    """
    predict_fn: Callable
    window: int
    encoder: object | None = None
    camera: bool = False
    root_offset: tuple = (0.0, 0.0, 0.0)
    up_axis: str = "y"
    frame_step: int = 1
    blend: str = "average"
    name: str = "posebert"

    @property
    def representation(self) -> str:
        return "rotations" if self.encoder is None else self.encoder.representation

    def place(self, rotmats: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World (N, J, 3, 3), (N, 3) -> the model's frame (the camera frame if camera)."""
        if not self.camera:
            return rotmats, root
        from posebert_jax.data.augment import random_camera_placement
        from posebert_jax.config.sections import AugmentConfig
        from posebert_jax.data.pipeline import no_augmentation
        enc = self.encoder
        return random_camera_placement(None, rotmats, root, np.asarray(self.root_offset),
                                       no_augmentation(AugmentConfig()), up_axis=self.up_axis,
                                       focal=enc.focal, image_size=enc.image_size)

    def encode(self, rotmats: np.ndarray, root: np.ndarray | None, mask: np.ndarray) -> np.ndarray:
        """(..., N, J, 3, 3) rotations (+ root) -> model inputs (..., N, Din), zero where masked."""
        if self.encoder is None or self.encoder.representation == "rotations":
            x = rotations_to_input(rotmats)
        else:
            if root is None:
                root = np.zeros(np.shape(rotmats)[:-3] + (3,), np.float32)
            x = self.encoder(rotmats, root)
        return (x * np.asarray(mask)[..., None]).astype(np.float32)

    def run(self, rotmats: np.ndarray, root: np.ndarray | None, mask: np.ndarray) -> np.ndarray:
        """A whole perturbed sequence (N, J, 3, 3) with mask (N,) -> (N, J, 3, 3) rotations."""
        x = self.encode(rotmats, root, mask)
        mask = np.asarray(mask, np.float32)
        k = self.frame_step
        if k <= 1:
            return predict_sequence(self.predict_fn, x, mask, self.window, blend=self.blend)["rotmats"]
        out = np.zeros(np.shape(rotmats), np.float32)
        for p in range(min(k, len(x))):
            out[p::k] = predict_sequence(self.predict_fn, x[p::k], mask[p::k], self.window,
                                         blend=self.blend)["rotmats"]
        return out

    def run_windows(self, rotmats: np.ndarray, root: np.ndarray | None, mask: np.ndarray, *,
                    batch_size: int = 256) -> np.ndarray:
        """A batch of short clips (W, L, J, 3, 3), mask (W, L), L <= window, each run as one
        window (padded with masked frames) -> (W, L, J, 3, 3)."""
        W, L = np.shape(mask)
        if L > self.window:
            raise ValueError(f"SequenceModel.run_windows: clips of {L} frames do not fit the "
                             f"model's window of {self.window}")
        x = self.encode(rotmats, root, mask)
        pad = self.window - L
        x = np.concatenate([x, np.zeros((W, pad, x.shape[-1]), np.float32)], 1)
        m = np.concatenate([np.asarray(mask, np.float32), np.zeros((W, pad), np.float32)], 1)
        return _batched(self.predict_fn, x, m, batch_size)["rotmats"][:, :L].astype(np.float32)


def sequence_model(trainer, params, cfg, skeleton, *, up_axis: str | None = None) -> SequenceModel:
    """The `SequenceModel` of a trained (trainer, params, config) on `skeleton` (the store's);
    up_axis: the store's (its manifest's "up_axis"), used by the camera placement."""
    from posebert_jax.data.pipeline import InputEncoder
    d = cfg.data
    enc = None
    if d.representation != "rotations" or d.use_camera:
        enc = InputEncoder(d.representation, skeleton, focal=d.focal, image_size=d.image_size)
    up = cfg.augment.up_axis or up_axis or "y"
    return SequenceModel(functools.partial(trainer.predict, params), d.window, encoder=enc,
                         camera=d.use_camera, root_offset=tuple(np.asarray(skeleton.offsets[0]).tolist()),
                         up_axis=up, frame_step=int(d.frame_step))


def _as_model(model, predict_fn, window) -> SequenceModel | None:
    if model is not None:
        return model
    return None if predict_fn is None else SequenceModel(predict_fn, window)


# ============================================================================================
# metrics of the path


@functools.lru_cache(maxsize=8)
def _root_at_origin_fk(skeleton: Skeleton):
    return jax.jit(functools.partial(positions_root_at_origin, skeleton=skeleton))


def positions_from_rotmats(rotmats: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(N, J, 3, 3) local rotations -> (N, J, 3) joint positions with the root at the origin."""
    return np.asarray(_root_at_origin_fk(skeleton)(jnp.asarray(rotmats, jnp.float32)))


def _summary(preds, pred_positions, gts, gt_positions, valids=None, *, full: bool = True) -> dict:
    """Frame-weighted mean of per-sequence metrics (so accelerations never span two clips);
    full=False: MPJPE (mm) only, the cheap summary of a curve's many points."""
    per, weights = [], []
    for k, (pred, pos, gt, gt_pos) in enumerate(zip(preds, pred_positions, gts, gt_positions)):
        v = None if valids is None else valids[k]
        if v is not None and v.sum() == 0:
            continue
        if full:
            per.append(metrics.pose_metrics(pos, gt_pos, v, pred_rotmats=pred, gt_rotmats=gt))
        else:
            per.append({"mpjpe": 1000.0 * metrics.mpjpe(pos, gt_pos, v),
                        "frames": float(len(pos) if v is None else np.sum(v))})
        weights.append(per[-1].pop("frames"))
    if not per:
        return {}
    keys = set.intersection(*(set(m) for m in per))
    w = np.asarray(weights)
    out = {k: float(np.sum([m[k] for m in per] * w) / w.sum()) for k in sorted(keys)}
    out["frames"] = float(w.sum())
    return out


def run_methods(noisy: np.ndarray, mask: np.ndarray, root: np.ndarray | None, *,
                model: SequenceModel | None, methods=METHODS, savgol_window: int = 9,
                savgol_order: int = 2, median_window: int = 5) -> dict:
    """Every method's (N, J, 3, 3) output on one perturbed sequence (nearest-filled input,
    slerp fill, Savitzky-Golay and median filter after nearest fill, PoseBERT)."""
    out = {}
    for m in methods:
        if m == "input":
            out[m] = baselines.fill_nearest(noisy, mask)
        elif m == "slerp":
            out[m] = baselines.fill_slerp(noisy, mask)
        elif m == "savgol":
            out[m] = baselines.savgol_baseline(noisy, mask, window=savgol_window, order=savgol_order)
        elif m == "median":
            out[m] = baselines.median_filter_baseline(noisy, mask, window=median_window)
        elif m == "posebert":
            if model is not None:
                out[m] = model.run(noisy, root, mask)
        else:
            raise ValueError(f"evaluate: unknown method {m!r}; known: {METHODS}")
    return {k: np.asarray(v, np.float32) for k, v in out.items()}


def evaluate_sequences(sequences: list[np.ndarray], skeleton: Skeleton, task: TaskSpec, *,
                       predict_fn=None, window: int = 16, model: SequenceModel | None = None,
                       roots: list[np.ndarray] | None = None,
                       methods=("input", "slerp", "savgol", "median", "posebert"),
                       savgol_window: int = 9, savgol_order: int = 2, median_window: int = 5,
                       return_outputs: bool = False, full_metrics: bool = True) -> dict:
    """Metrics (mm, degrees) of every method in `methods` on clean (N, J, 3, 3) sequences.

    model: a `SequenceModel` (any representation); or predict_fn + window, the shorthand for a
    rotation-input model. roots: the sequences' (N, 3) root translations (keypoint models need
    them; zeros if None). "input" for missing frames is the nearest visible frame (what a
    pipeline without PoseBERT would show). Metrics cover all frames and, with dropped frames,
    also the missing ones only (`*_missing`). return_outputs adds "outputs": per method the list
    of predicted rotations, plus "gt" and "masks" (for plots; not JSON). full_metrics=False
    scores MPJPE only.
    """
    model = _as_model(model, predict_fn, window)
    rows: dict[str, list] = {m: [] for m in methods}
    gts, masks = [], []
    for i, clean in enumerate(sequences):
        clean = np.asarray(clean, np.float32)
        root = (np.zeros((len(clean), 3), np.float32) if roots is None
                else np.asarray(roots[i], np.float32))
        if model is not None:
            clean, root = model.place(clean, root)
        noisy, mask = make_task_input(clean, dataclasses.replace(task, seed=task.seed + i))
        for m, r in run_methods(noisy, mask, root, model=model, methods=methods,
                                savgol_window=savgol_window, savgol_order=savgol_order,
                                median_window=median_window).items():
            rows[m].append(r)
        gts.append(clean)
        masks.append(mask)
    gt_pos = [positions_from_rotmats(g, skeleton) for g in gts]
    report = {}
    for name, preds in rows.items():
        if not preds:
            continue
        pos = [positions_from_rotmats(p, skeleton) for p in preds]  # once, for both summaries
        report[name] = _summary(preds, pos, gts, gt_pos, full=full_metrics)
        if task.drop_fraction > 0:
            miss = _summary(preds, pos, gts, gt_pos, [(m == 0).astype(np.float32) for m in masks],
                            full=full_metrics)
            report[name].update({f"{k}_missing": v for k, v in miss.items() if k != "accel"})
    report["num_frames"] = int(sum(len(g) for g in gts))
    report["task"] = dataclasses.asdict(task)
    if return_outputs:
        report["outputs"] = {k: v for k, v in rows.items() if v}
        report["gt"], report["masks"] = gts, masks
    return report


def split_rotmats(store, split: str) -> list[np.ndarray]:
    """The clean (N, J, 3, 3) float32 rotations of every sequence of a store's split."""
    return [np.asarray(store.sequence_rotmats(i), np.float32) for i in store.split_sequences(split)]


def split_clips(store, split: str, *, exclude_clips=()) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(rotations (N, J, 3, 3), root translations (N, 3)) of every sequence of a split (without
    the sequences of `exclude_clips`)."""
    ids = store.split_sequences(split, exclude_clips=exclude_clips)
    return ([np.asarray(store.sequence_rotmats(i), np.float32) for i in ids],
            [np.asarray(store.sequence_root_translation(i), np.float32) for i in ids])


def load_sequence_model(workdir, *, best: bool = True, store=None):
    """(SequenceModel, config, opened store) of a trained work dir (its own store by default).

    Another store is opened and its skeleton compared with the one the run was trained on
    before any weights are read: a different tree (names, parents, rest offsets) or one that
    cannot be compared is a `SkeletonMismatch`; the joint count is checked for every store."""
    from pathlib import Path

    from posebert_jax.config.loading import load_config
    from posebert_jax.data.store import MotionStore
    from posebert_jax.evaluation.trained import (SKELETON_FILE, SkeletonMismatch,
                                                 check_same_skeleton, trained_skeleton)
    from posebert_jax.training.train import load_trained
    config_file = Path(workdir) / "config.json"
    if not config_file.exists():
        raise FileNotFoundError(f"{workdir}: no config.json; is this a posebert-jax work dir?")
    cfg = load_config(str(config_file))
    opened = MotionStore.open(store or cfg.data.store)
    if opened.num_joints != cfg.model.num_joints:
        raise SkeletonMismatch(f"{opened.path}: the store has {opened.num_joints} joints, the "
                               f"model {config_file} has {cfg.model.num_joints}")
    if store is not None or (Path(workdir) / SKELETON_FILE).is_file():
        trained, where = trained_skeleton(workdir, cfg)
        if trained is None:
            raise SkeletonMismatch(f"{opened.path}: cannot compare its skeleton with the one the "
                                   f"model {workdir} was trained on: {where}")
        check_same_skeleton(trained, workdir, opened.skeleton, opened.path, read_from=where)
    trainer, params, cfg = load_trained(workdir, best=best)
    up = (opened.manifest or {}).get("up_axis")
    return sequence_model(trainer, params, cfg, opened.skeleton, up_axis=up), cfg, opened


def format_table(results: dict, extra=()) -> str:
    """A Markdown table (MPJPE mm of every method, PoseBERT PA-MPJPE and accel) of every
    denoise / fill result in `results` (other entries are skipped); `extra`: the labels of
    compared models (`evaluate --compare`), a column each after PoseBERT's."""
    nan = float("nan")
    names = {"input": "input", "slerp": "slerp fill", "savgol": "Savitzky-Golay",
             "median": "median", "posebert": "PoseBERT"}
    rows = {k: r for k, r in results.items() if isinstance(r, dict) and "input" in r}
    cols = [m for m in tuple(METHODS) + tuple(extra) if any(m in r for r in rows.values())]
    lines = ["| task | frames | " + " | ".join(f"{names.get(m, m)} MPJPE" for m in cols)
             + " | PoseBERT PA-MPJPE | PoseBERT accel |",
             "|---|---|" + "---|" * (len(cols) + 2)]
    for key, r in rows.items():
        pb = r.get("posebert", {})
        vals = " | ".join(f"{r.get(m, {}).get('mpjpe', nan):.1f}" for m in cols)
        lines.append(f"| {key} | {r['num_frames']} | {vals} | {pb.get('pa_mpjpe', nan):.1f} | "
                     f"{pb.get('accel', nan):.2f} |")
    return "\n".join(lines)
