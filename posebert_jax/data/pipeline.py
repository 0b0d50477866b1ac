"""The training pipeline: (sequence, start) windows of a MotionStore -> augmented, perturbed,
batched model inputs, as a grain dataset. NumPy only (grain workers are separate processes).

    ds = make_train_dataset(cfg, "~/.cache/posebert-jax/data/lafan")  # a Config's window, batch...
    it = iter(ds)
    batch = next(it)              # dict of np.float32 arrays, keys below
    state = it.get_state()        # JSON-serialisable; it.set_state(state) resumes exactly

Pipeline (grain, all transforms picklable top-level classes)::

    MapDataset.range(len(WindowSource))  one index per (sequence, start) window, start stride
      .seed(seed).shuffle().repeat()     reshuffled every epoch (seed folded with the epoch), infinite
      .batch(batch_size, drop_remainder=True)   a batch of window indices
      .random_map(TrainBatch)            per batch, vectorised over its windows (no loop over
                                         windows or frames), with grain's per-batch generator:
        WindowDraws      draw every window's augmentations (time-warp speed, reversal, mirror,
                         yaw, [camera placement]) and perturbations (rotation noise, joint
                         perturbation, frame mask) (`batch_sampling`), gather all source frames
                         with one fancy index into the store's memory-mapped arrays
        BatchTransform   apply them (slerp, mirror, yaw, [camera] -> clean targets;
                         R @ exp(eps) -> noisy), replace frames by another sequence's poses,
                         encode the representation (6D / keypoints via FK / 2D), keypoint
                         noise, zero the masked frames
      .to_iter_dataset(ReadOptions)      background threads prefetch batches
      [.mp_prefetch(num_workers)]        worker processes, each computing whole batches

Every random draw of a batch comes from grain's generator for that batch (seeded from `seed`
and the batch's index in the stream), so a pipeline is deterministic for a seed, identical for
any number of workers and threads, and the iterator state is just a position in the stream.

Batch keys (all np.float32), exactly:
  inputs (B, T, Din)          perturbed model inputs, zeros on masked / padded frames
  mask (B, T)                 1 = frame visible to the model, 0 = masked or padding
  valid (B, T)                1 = real frame, 0 = padding of a sequence shorter than T
  target_rotmats (B, T, J, 3, 3)  clean (augmented) local rotations
  target_root (B, T, 3)       clean root translation, metres (camera frame in camera mode)
  target_transl (B, T, 3)     (x2d, y2d, log(1/z)) of the root joint -- camera variant only

Short sequences (fewer than T frames) give one window padded at the end by repeating the last
frame (so targets stay valid rotations), with valid = mask = 0 there (`DataConfig.pad_short`;
False skips them).
"""
from __future__ import annotations

import dataclasses
import logging
import math
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from posebert_jax.data import augment as aug_lib
from posebert_jax.data import batch_maths as bm
from posebert_jax.data import batch_sampling as bs
from posebert_jax.data import masking as mask_lib
from posebert_jax.maths import np_rotations as npr
from posebert_jax.data import representations as rep
from posebert_jax.data.augment import MirrorSpec
from posebert_jax.config.sections import AXES, AugmentConfig, DEFAULT_FOCAL, DEFAULT_IMAGE_SIZE, DataConfig, REPRESENTATIONS
from posebert_jax.config.sections import Config, MaskConfig

__all__ = [ "WindowSource", "WindowDraws", "TrainBatch", "BatchTransform", "InputEncoder",
           "make_train_dataset", "make_window_stream", "window_source", "up_axis_and_mirror",
           "WindowBatches", "input_dim", "no_augmentation",
           "window_starts", "mean_pose_from_store", "BATCH_KEYS", "REPRESENTATIONS"]

log = logging.getLogger(__name__)

BATCH_KEYS = ("inputs", "mask", "valid", "target_rotmats", "target_root")  # + target_transl


def input_dim(data_cfg: DataConfig, *, num_joints: int) -> int:
    """Per-frame input size: J*6 (rotations), 3J+6 (keypoints3d), 5J+6 (keypoints3d+2d)."""
    r = data_cfg.representation
    if r == "rotations":
        return 6 * num_joints
    if r == "keypoints3d":
        return 3 * num_joints + 6
    return 5 * num_joints + 6


def no_augmentation(aug_cfg: AugmentConfig | None = None) -> AugmentConfig:
    """The same config with every random augmentation off (validation batches); the camera
    placement stays but is fixed (middle of the depth range, image centre)."""
    return dataclasses.replace(aug_cfg or AugmentConfig(), yaw=False, mirror=False,
                               time_warp=False, reverse=False, random_placement=False)


# ============================================================================================
# store access

def _open_store(store):
    """A store folder path, or an opened `MotionStore` (returned as is)."""
    if isinstance(store, (str, os.PathLike)):
        from posebert_jax.data.store import MotionStore
        return MotionStore.open(Path(store).expanduser())
    return store


def window_starts(n: int, window: int, stride: int) -> np.ndarray:
    """(K,) int64 starts of the windows covering frames [0, n): every ``stride`` frames plus one
    window flush with the end, so the tail is seen; ``[0]`` when n <= window (one window, padded
    when n < window). The one window-start rule (training windows and sequence evaluation)."""
    if n <= window:
        return np.zeros(1, np.int64)
    starts = np.arange(0, n - window + 1, stride, dtype=np.int64)
    return np.unique(np.append(starts, n - window))


def mean_pose_from_store(store, data_cfg: DataConfig) -> tuple[float, ...]:
    """Mean 6D pose (J*6 floats) over the training frames (split + clip filters of ``data_cfg``),
    re-orthonormalised: the regression's start (or its no-visible-frame fallback)."""
    idx = store.split_sequences(data_cfg.train_split, clips=data_cfg.clips,
                                exclude_clips=data_cfg.exclude_clips)
    sums = sum(np.asarray(store.rotations[store.sequence_slice(i)], np.float64).sum(0) for i in idx)
    count = sum(store.sequences[i].length for i in idx)
    mean = npr.rotmat_to_sixd(npr.sixd_to_rotmat(sums / count))
    return tuple(float(v) for v in mean.reshape(-1))


class WindowSource:
    """grain random-access source over the (sequence, start) windows of a store.

    Windows of length ``window`` start every ``stride`` frames (plus one flush with the end of
    the sequence, so the tail is seen); a sequence shorter than ``window`` gives one window at 0
    if ``pad_short``. Element i is a dict: ``rot6d`` (L, J, 6) and ``root`` (L, 3) float32 of a
    span of L = min(context, sequence length) frames containing the window (``context`` >=
    window leaves room for time-warping faster than real time), ``offset`` = window start - span
    start, ``seq`` and ``start`` (sequence index and window start in it).

    Pickles without its arrays (each grain worker memory-maps the store's files itself), so a
    40-hour store is never copied between processes.
    """

    def __init__(self, store, split: str | Sequence[str], window: int, *, stride: int = 1,
                 pad_short: bool = True, context: int | None = None,
                 clips: Sequence[str] | None = None, exclude_clips: Sequence[str] = (),
                 sequence_filter: Callable[[Any], bool] | None = None):
        store = _open_store(store)
        self.window = int(window)
        self.context = max(int(context or window), self.window)
        seqs = store.split_sequences(split, clips=clips, exclude_clips=exclude_clips,
                                     sequence_filter=sequence_filter)
        seq_idx, starts = [], []
        for i in seqs:
            n = int(store.sequences[i].length)
            if n < self.window and not pad_short:
                continue
            st = window_starts(n, self.window, int(stride))
            seq_idx.append(np.full(len(st), i))
            starts.append(st)
        if not seq_idx:
            raise ValueError(f"{store.path}: split {split!r} has no sequence of at least "
                             f"{self.window} frames (pad_short=False)")
        self.seq_index = np.concatenate(seq_idx).astype(np.int64)
        self.starts = np.concatenate(starts).astype(np.int64)
        self.seq_start = np.array([s.start for s in store.sequences], np.int64)
        self.seq_length = np.array([s.length for s in store.sequences], np.int64)
        self.sequence_names = tuple(str(s.name) for s in store.sequences)
        self._path = str(store.path)
        self._arrays = (store.rotations, store.root_translation)

    def __getstate__(self):
        st = self.__dict__.copy()
        st["_arrays"] = None  # each process maps the files itself
        return st

    def _get_arrays(self):
        if self._arrays is None:
            p = Path(self._path)
            self._arrays = (np.load(p / "rotations.npy", mmap_mode="r"),
                            np.load(p / "root_translation.npy", mmap_mode="r"))
        return self._arrays

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, i: int) -> dict:
        i = int(i)
        s, start = int(self.seq_index[i]), int(self.starts[i])
        n = int(self.seq_length[s])
        L = min(self.context, n)
        a = min(start, n - L)  # the span [a, a + L) holds the window and up to L - T frames after
        rot, root = self._get_arrays()
        f0 = int(self.seq_start[s]) + a
        return {"rot6d": np.array(rot[f0:f0 + L], np.float32),
                "root": np.array(root[f0:f0 + L], np.float32),
                "offset": start - a, "seq": s, "start": start}

    def __repr__(self):
        return (f"WindowSource({self._path}, windows={len(self)}, "
                f"T={self.window}, context={self.context})")


# ============================================================================================
# batch draws: every window's augmentations and perturbations, and its frames

class WindowDraws:
    """Window indices (B,) of a `WindowSource` + the batch's generator -> what `BatchTransform`
    applies, for all B windows at once (`batch_sampling`; no loop over windows or frames).

    Each window's span, timing (time-warp speed, reversal), mirror, yaw, [camera placement],
    rotation noise + joint perturbation and frame mask are drawn from the one per-batch
    generator, and its source frames gathered with one fancy index into the store's arrays.
    Output (float32 unless noted):
      rot6d_0, rot6d_1 (B, T, J, 6) and w (B, T): frame t = slerp(rot6d_0[t], rot6d_1[t], w[t]);
      root (B, T, 3) root translation (already interpolated); valid (B, T), mask (B, T);
      mirror (B,) 1.0 = mirror this window; yaw (B,) angle (rad); camera (B, 3) depth, x2d, y2d
      of the placement (camera mode only); eps (B, T, J, 3) axis-angle perturbation, or None.
    """

    def __init__(self, source: WindowSource, aug_cfg: AugmentConfig, mask_cfg: MaskConfig, *,
                 num_joints: int, camera: bool = False, can_mirror: bool = True,
                 frame_step: int = 1):
        self.source = source
        self.T = source.window
        self.frame_step = int(frame_step)  # playback speed factor: every k-th frame
        self.J = int(num_joints)
        self.aug = aug_cfg
        self.mask_cfg = mask_cfg
        self.camera = camera
        self.can_mirror = can_mirror and aug_cfg.mirror

    def __call__(self, indices, rng: np.random.Generator) -> dict:
        T, a, src = self.T, self.aug, self.source
        idx = np.asarray(indices, np.int64).reshape(-1)
        B = idx.shape[0]
        s, start = src.seq_index[idx], src.starts[idx]
        n = src.seq_length[s]
        L = np.minimum(src.context, n)
        span0 = np.minimum(start, n - L)  # the span [span0, span0 + L) holds the window
        t0, speed, nvalid = bs.sample_times(rng, L, start - span0, T, a, self.frame_step)
        rev = (rng.random(B) < a.reverse_prob) if a.reverse else np.zeros(B, bool)
        i0, i1, w = bs.warp_and_reverse(t0, speed, L, nvalid, T, rev)
        f0 = (src.seq_start[s] + span0)[:, None]
        rot, root = src._get_arrays()
        r0 = np.asarray(root[f0 + i0], np.float32)
        r1 = np.asarray(root[f0 + i1], np.float32)
        out = {"rot6d_0": np.asarray(rot[f0 + i0], np.float32),
               "rot6d_1": np.asarray(rot[f0 + i1], np.float32), "w": w,
               "root": (r0 + w[..., None] * (r1 - r0)).astype(np.float32),
               "mirror": ((rng.random(B) < a.mirror_prob) if self.can_mirror
                          else np.zeros(B, bool)).astype(np.float32),
               "yaw": (np.deg2rad(rng.uniform(-a.yaw_range_deg, a.yaw_range_deg, B)) if a.yaw
                       else np.zeros(B)).astype(np.float32)}
        if self.camera:
            if a.random_placement:
                cam = np.concatenate([rng.uniform(a.depth_min, a.depth_max, (B, 1)),
                                      rng.uniform(-a.image_extent, a.image_extent, (B, 2))], 1)
            else:
                cam = np.tile([0.5 * (a.depth_min + a.depth_max), 0.0, 0.0], (B, 1))
            out["camera"] = cam.astype(np.float32)
        out["eps"] = bs.sample_eps(rng, B, T, self.J, self.mask_cfg)
        out["mask"] = bs.sample_masks(rng, nvalid, T, self.mask_cfg)
        out["valid"] = (np.arange(T)[None, :] < nvalid[:, None]).astype(np.float32)
        return out


class TrainBatch:
    """grain random map (callable(window indices, rng)): `WindowDraws` then `BatchTransform`
    with the one per-batch generator -> the final batch dict (picklable)."""

    def __init__(self, draws: WindowDraws, transform: "BatchTransform"):
        self.draws, self.transform = draws, transform

    def __call__(self, indices, rng: np.random.Generator) -> dict:
        return self.transform(self.draws(indices, rng), rng)

    random_map = __call__


# ============================================================================================
# representation encoder and the batch-level transform

class InputEncoder:
    """Rotations (..., T, J, 3, 3) + root (..., T, 3) -> model inputs (..., T, Din) for one
    representation of one skeleton (picklable; see `representations`).

    "rotations": 6D of every joint. "keypoints3d": FK joint positions -> `keypoints_to_input`
    (bone lengths normalised to the skeleton's rest lengths; canonical frame from the joint
    names). "keypoints3d+2d": that plus `project_to_2d` of the (camera-frame) joint positions.
    ``keypoint_noise`` (metres) is added to the FK positions before encoding.
    """

    def __init__(self, representation: str, skeleton, *, focal: float = DEFAULT_FOCAL,
                 image_size=DEFAULT_IMAGE_SIZE, canonical: rep.CanonicalSpec | None = None):
        if representation not in REPRESENTATIONS:
            raise ValueError(f"InputEncoder: unknown representation {representation!r}")
        self.representation = representation
        self.parents = tuple(int(p) for p in skeleton.parents)
        self.offsets = np.asarray(skeleton.offsets, np.float32)
        self.lengths = rep.bone_lengths(self.offsets)
        self.focal, self.image_size = float(focal), tuple(image_size)
        self.canonical = None
        if representation != "rotations":
            self.canonical = canonical or rep.canonical_spec(skeleton.names)

    def positions(self, rotmats, root) -> np.ndarray:
        return npr.forward_kinematics(np.asarray(rotmats, np.float32), self.offsets,
                                      self.parents, np.asarray(root, np.float32))[1]

    def __call__(self, rotmats, root, *, rng: np.random.Generator | None = None,
                 keypoint_noise: float = 0.0) -> np.ndarray:
        if self.representation == "rotations":
            return rep.rotations_to_input(rotmats)
        p = self.positions(rotmats, root)
        if keypoint_noise > 0 and rng is not None:
            p = mask_lib.keypoint_noise(rng, p, keypoint_noise)
        x = rep.keypoints_to_input(p, self.parents, self.lengths, self.canonical)
        if self.representation == "keypoints3d+2d":
            x = np.concatenate([x, rep.project_to_2d(p, self.focal, self.image_size)], -1)
        return x

    def transl_target(self, root) -> np.ndarray:
        """(x2d, y2d, log 1/z) of the root joint (offsets[0] + root), camera frame."""
        return rep.translation_target(np.asarray(root, np.float32) + self.offsets[0],
                                      self.focal, self.image_size)


class BatchTransform:
    """grain random map (callable(batch, rng)) on a batch of `WindowDraws` outputs: applies
    the drawn augmentations and perturbations vectorised over the batch -> the final batch dict.

    Order: slerp (time-warp) -> mirror -> yaw -> [camera placement] = clean targets;
    noisy = targets @ exp(eps) -> frames replaced by other sequences' poses -> encoded inputs
    (keypoint noise for keypoint representations) -> zeros on masked frames.
    """

    def __init__(self, encoder: InputEncoder, mask_cfg: MaskConfig, *, up_axis: str = "y",
                 mirror_spec: MirrorSpec | None = None, camera: bool = False,
                 aug_cfg: AugmentConfig | None = None):
        self.encoder = encoder
        self.mask_cfg = mask_cfg
        self.up_axis = up_axis
        self.mirror_spec = mirror_spec
        self.camera = camera
        self.min_depth = (aug_cfg or AugmentConfig()).min_depth

    def clean(self, b: dict) -> tuple[np.ndarray, np.ndarray]:
        """The augmented clean motion (targets) of a batch: (rotmats (B,T,J,3,3), root (B,T,3))."""
        off = self.encoder.offsets[0]
        B, T, J = b["rot6d_0"].shape[:3]
        rows = bm.sixd_rows(b["rot6d_0"])
        moving = b["w"] > 0  # frames between two source frames (time-warped windows only)
        if moving.any():
            cols = (np.flatnonzero(moving.reshape(-1))[:, None] * J + np.arange(J)).reshape(-1)
            rows[:, cols] = bm.slerp_rows(rows[:, cols], bm.sixd_rows(b["rot6d_1"][moving]),
                                          np.repeat(b["w"][moving], J))
        R = bm.from_rows(rows, (B, T, J))
        tr = b["root"]
        flip = b["mirror"] > 0
        if self.mirror_spec is not None and flip.any():
            R[flip], tr_m = aug_lib.mirror(R[flip], tr[flip], self.mirror_spec)
            tr = tr.copy()
            tr[flip] = tr_m
        if np.any(b["yaw"]):
            R, tr = aug_lib.yaw_rotate(R, tr, off, b["yaw"], self.up_axis)
        if self.camera:
            c = b["camera"]
            R, tr = aug_lib.place_in_camera(R, tr, off, depth=c[:, 0], image_xy=c[:, 1:],
                                            up_axis=self.up_axis, focal=self.encoder.focal,
                                            image_size=self.encoder.image_size,
                                            min_depth=self.min_depth)
        return np.ascontiguousarray(R, np.float32), np.ascontiguousarray(tr, np.float32)

    def __call__(self, batch: dict, rng: np.random.Generator) -> dict:
        m = self.mask_cfg
        R, tr = self.clean(batch)
        eps = batch["eps"]
        noisy = R
        if eps is not None:  # only the windows that drew a perturbation
            hit = np.flatnonzero(np.any(eps.reshape(len(eps), -1) != 0, axis=1))
            noisy = R.copy()
            Rh = R[hit]  # R @ exp(eps) (`masking.apply_rotation_noise`), as component rows
            noise = bm.rotvec_rows(np.ascontiguousarray(eps[hit].reshape(-1, 3).T))
            noisy[hit] = bm.from_rows(bm.matmul_rows(bm.to_rows(Rh), noise), Rh.shape[:-2])
        if m.random_pose:
            noisy, _ = mask_lib.replace_with_other_sequence(rng, noisy, m.random_pose_fraction)
        x = self.encoder(noisy, tr, rng=rng,
                         keypoint_noise=m.keypoint_noise_std if m.keypoint_noise else 0.0)
        mask = batch["mask"]
        out = {"inputs": np.ascontiguousarray(x * mask[..., None], np.float32),
               "mask": mask, "valid": batch["valid"], "target_rotmats": R, "target_root": tr}
        if self.camera:
            out["target_transl"] = self.encoder.transl_target(tr)
        return out

    random_map = __call__


# ============================================================================================
# datasets

def _up_axis(store, aug_cfg: AugmentConfig) -> str:
    if aug_cfg.up_axis is not None:
        return aug_cfg.up_axis
    up = store.manifest.get("up_axis", "y")
    if up not in AXES:
        raise ValueError(f"{store.path}: manifest up_axis {up!r} is not 'x', 'y' or 'z'")
    return up


def _mirror_spec(store, aug_cfg: AugmentConfig, up_axis: str) -> MirrorSpec | None:
    if not aug_cfg.mirror:
        return None
    sk = store.skeleton
    try:
        return MirrorSpec.from_skeleton(sk.names, sk.parents, sk.offsets, up_axis=up_axis,
                                        tolerance=aug_cfg.mirror_tolerance)
    except ValueError as e:
        log.warning("%s: mirroring disabled: %s", store.path, e)
        return None


class _PlainArrays:
    """Batch of (shared-memory) arrays -> batch of ordinary np.ndarray copies."""

    def __call__(self, batch: dict) -> dict:
        return {k: np.array(v) for k, v in batch.items()}


def _warn_if_all_padded(store, src: WindowSource, split) -> None:
    """A store whose every selected sequence is shorter than the window trains on padding only:
    say so (with the numbers) instead of training silently on mostly empty windows."""
    lengths = src.seq_length[np.unique(src.seq_index)]
    if lengths.max() < src.window:
        pad = 1.0 - float(np.minimum(lengths, src.window).mean()) / src.window
        log.warning("%s: every sequence of split %r is shorter than the window (longest %d < %d "
                    "frames): every training window is padded, %.0f%% of its frames on average; "
                    "use a smaller data.window or longer sequences", store.path, split,
                    int(lengths.max()), src.window, 100 * pad)


def window_source(cfg: Config, store, split, aug_cfg: AugmentConfig,
                  sequence_filter=None) -> WindowSource:
    """The training windows of `cfg` on `split`, with spans long enough for the fastest
    time-warp (the one construction of both feeds: this pipeline and `training.device_batches`)."""
    data_cfg, window = cfg.data, cfg.data.window
    context = int(math.ceil(aug_cfg.max_speed * data_cfg.frame_step * (window - 1))) + 1
    return WindowSource(store, split, window, stride=data_cfg.stride,
                        pad_short=data_cfg.pad_short, context=context, clips=data_cfg.clips,
                        exclude_clips=data_cfg.exclude_clips, sequence_filter=sequence_filter)


def up_axis_and_mirror(store, aug_cfg: AugmentConfig) -> tuple[str, MirrorSpec | None]:
    """The store's vertical axis and its mirror spec (None: mirroring off or impossible)."""
    up = _up_axis(store, aug_cfg)
    return up, _mirror_spec(store, aug_cfg, up)


def _train_batch(cfg: Config, store, split, aug_cfg: AugmentConfig,
                 sequence_filter=None) -> tuple[TrainBatch, WindowSource]:
    data_cfg = cfg.data
    camera = data_cfg.use_camera
    src = window_source(cfg, store, split, aug_cfg, sequence_filter)
    sk = store.skeleton
    up, mirror_spec = up_axis_and_mirror(store, aug_cfg)
    draws = WindowDraws(src, aug_cfg, cfg.mask, num_joints=sk.num_joints, camera=camera,
                        can_mirror=mirror_spec is not None, frame_step=data_cfg.frame_step)
    enc = InputEncoder(data_cfg.representation, sk, focal=data_cfg.focal,
                       image_size=data_cfg.image_size)
    bt = BatchTransform(enc, cfg.mask, up_axis=up, mirror_spec=mirror_spec, camera=camera,
                        aug_cfg=aug_cfg)
    return TrainBatch(draws, bt), src


def train_batch_fn(cfg: Config, store, split=None) -> tuple[TrainBatch, int]:
    """(TrainBatch, number of windows): the callable (window indices, rng) -> batch that
    `make_train_dataset(cfg, store, split)` maps over grain's batches of shuffled window indices
    (for feeding another framework the very same batches, e.g. a torch DataLoader)."""
    split = cfg.data.train_split if split is None else split
    fn, src = _train_batch(cfg, _open_store(store), split, cfg.augment)
    return fn, len(src)


class WindowBatches:
    """grain random-access source of shuffled window-index batches, vectorised: batch j holds the
    windows at stream positions j B .. j B + B - 1, position p being window perm_e[p mod n] of
    epoch e = p div n (perm_e a permutation of the n windows seeded by (seed, e); epochs follow
    each other without a gap, as `repeat().batch()` does). Element j = {"window" (B,) int32,
    "position" (B,) uint32 (p mod 2^32)}: the device feed keys each window's draws by its
    position, so they do not depend on the shards.

    Why not grain's own shuffle: it maps one index at a time (~10 us of Python each, ~0.4 ms
    per batch of 32); one NumPy slice per batch costs microseconds."""

    EPOCHS = 1 << 20  # the stream's length in epochs: for ever, as far as training goes

    def __init__(self, n: int, batch_size: int, seed: int):
        self.n, self.batch_size, self.seed = int(n), int(batch_size), int(seed)
        self._perms: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return self.EPOCHS * self.n // self.batch_size

    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perms:
            if len(self._perms) > 2:  # a stream reads epochs in order: keep the last few
                self._perms.pop(min(self._perms))
            rng = np.random.default_rng([self.seed, epoch])
            self._perms[epoch] = rng.permutation(self.n).astype(np.int32)
        return self._perms[epoch]

    def __getitem__(self, j: int) -> dict:
        pos = int(j) * self.batch_size + np.arange(self.batch_size, dtype=np.int64)
        epoch, k = np.divmod(pos, self.n)
        e0 = int(epoch[0])
        win = self._perm(e0)[k]
        if epoch[-1] != e0:  # the batch runs into the next epoch
            nxt = epoch != e0
            win[nxt] = self._perm(e0 + 1)[k[nxt]]
        return {"window": win, "position": (pos % (1 << 32)).astype(np.uint32)}

    def __getstate__(self):
        return {**self.__dict__, "_perms": {}}


def make_window_stream(cfg: Config, source: WindowSource, *, batch_size: int | None = None,
                       seed: int | None = None, shard_index: int = 0, shard_count: int = 1):
    """The infinite stream of shuffled window-index batches (`WindowBatches`) over `source`,
    without computing the batches: for `training.device_batches`, which builds them inside the
    jitted step. A grain IterDataset whose iterator state (a position) goes into the
    checkpoints; process p of P reads batches p, p + P, ... Read in the calling thread (a batch
    costs microseconds: a prefetch thread would cost more than it saves)."""
    import grain

    batch_size = cfg.train.batch_size if batch_size is None else batch_size
    seed = cfg.train.seed if seed is None else seed
    if batch_size < 1:
        raise ValueError(f"make_window_stream: batch_size must be >= 1, got {batch_size}")
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"make_window_stream: shard {shard_index} of {shard_count} does not exist")
    ds = grain.MapDataset.source(WindowBatches(len(source), batch_size, seed))
    if shard_count > 1:
        ds = ds[shard_index::shard_count]
    return ds.to_iter_dataset(grain.ReadOptions(num_threads=0, prefetch_buffer_size=0))


def make_train_dataset(cfg: Config, store, split: str | Sequence[str] | None = None, *,
                       batch_size: int | None = None, seed: int | None = None,
                       augment: bool = True, num_workers: int | None = None,
                       sequence_filter: Callable[[Any], bool] | None = None,
                       shard_index: int = 0, shard_count: int = 1):
    """The infinite training stream of batches (see the module docstring) as a grain IterDataset.

    ``iter(ds)`` gives an iterator with ``get_state()`` / ``set_state(state)``; the state is a
    small JSON-serialisable dict, so a resumed run sees exactly the batches it would have seen.
    cfg: the window (``cfg.data.window``) and the ``data``, ``mask`` and ``augment`` sections;
    the other arguments default to it: split ``cfg.data.train_split``, batch_size
    ``cfg.train.batch_size``, seed ``cfg.train.seed``, num_workers ``cfg.train.num_workers``.
    store: a folder path or an opened MotionStore (or any object with the same attributes).
    split: a split name or a list of names; ``cfg.data.clips`` / ``exclude_clips`` and
    ``sequence_filter`` (a predicate on SequenceInfo, applied once here) select sequences.
    augment=False: every random augmentation off (`no_augmentation`; validation batches).
    num_workers > 0 computes batches in that many grain worker processes (spawned: call from
    under ``if __name__ == "__main__":`` in scripts); the batches are identical to num_workers=0.
    shard_index / shard_count: this process's share when several read one stream (multi-host
    data parallelism, `posebert_jax.training.parallel`): batches shard_index, shard_index + shard_count, ...
    of the stream, so the processes read disjoint windows and together, at each step, exactly the
    windows of one batch_size * shard_count batch; (0, 1) is the whole stream.
    """
    import grain

    data_cfg = cfg.data
    aug_cfg = cfg.augment if augment else no_augmentation(cfg.augment)
    split = data_cfg.train_split if split is None else split
    batch_size = cfg.train.batch_size if batch_size is None else batch_size
    seed = cfg.train.seed if seed is None else seed
    num_workers = cfg.train.num_workers if num_workers is None else num_workers
    store = _open_store(store)
    if batch_size < 1:
        raise ValueError(f"make_train_dataset: batch_size must be >= 1, got {batch_size}")
    batch_fn, src = _train_batch(cfg, store, split, aug_cfg, sequence_filter)
    _warn_if_all_padded(store, src, split)
    # grain orders window indices; each batch's draws come from grain's per-batch generator
    ds = (grain.MapDataset.range(len(src)).seed(int(seed)).shuffle().repeat()
          .batch(int(batch_size), drop_remainder=True).random_map(batch_fn))
    if not 0 <= shard_index < shard_count:
        raise ValueError(f"make_train_dataset: shard {shard_index} of {shard_count} does not exist")
    if shard_count > 1:  # lazy: a process computes only its own batches
        ds = ds[shard_index::shard_count]
    ids = ds.to_iter_dataset(grain.ReadOptions(num_threads=max(0, data_cfg.read_threads),
                                               prefetch_buffer_size=max(0, data_cfg.prefetch_batches)))
    if num_workers > 0:
        ids = ids.mp_prefetch(grain.MultiprocessingOptions(
            num_workers=int(num_workers), per_worker_buffer_size=max(1, data_cfg.prefetch_batches)))
        # worker batches arrive as views of shared memory; plain copies free it at once (and
        # avoid grain's noisy shared-memory clean-up at interpreter exit)
        ids = ids.map(_PlainArrays())
    return ids
