"""Every section of a run's configuration, in one place: frozen dataclasses that check their own
values in `__post_init__` (a bad value raises ValueError naming the field; `config.loading` turns
it into a ConfigError naming the key). NumPy only, so the data side and grain workers import it.

    Config(model=PoseBERTConfig, data=DataConfig, mask=MaskConfig, augment=AugmentConfig,
           optim=OptimConfig, train=TrainConfig, ckpt=CkptConfig, name)
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal, Mapping

import numpy as np

_FILE = "posebert_jax/config/sections.py"
# The virtual camera of the camera-centric variant (focal length in pixels, image (W, H)).
DEFAULT_FOCAL = 1500.0
DEFAULT_IMAGE_SIZE = (1024, 1024)

_POS_ENCODINGS = ("learned", "sine", "none")
_INIT_FROM = ("mean", "input")
_INIT_FILLS = ("nearest", "linear")
_DTYPES = ("float32", "bfloat16", "float16")
_ARCHS = ("posebert", "bigru")


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _check_positive(section, *names):
    for n in names:
        if getattr(section, n) <= 0:
            raise ValueError(f"{n} must be > 0, got {getattr(section, n)!r}")


def _check_non_negative(section, *names):
    for n in names:
        if getattr(section, n) < 0:
            raise ValueError(f"{n} must be >= 0, got {getattr(section, n)!r}")


# -------------------------------------------------------------------------------------- model
@dataclasses.dataclass(frozen=True)
class PoseBERTConfig:
    """Hyper-parameters of one PoseBERT. Frozen and hashable (it is static model structure).

    input_dim: per-frame input size (6*J for rotations, 3K+6 for keypoints, +2K with 2D).
    num_joints: J, output joints; the model outputs J*6 (6D) and (J, 3, 3) rotations.
        (Defaults 144 / 24 = SMPL, so PoseBERTConfig() is the `smpl` preset; the train code
        replaces both with the data's sizes.)
    dim, depth, num_heads, head_dim, mlp_dim: D, L, heads, per-head size, feed-forward hidden
        (also the regressor's hidden size, as in the official code).
    dropout: rate for every dropout site (attention output, feed-forward, regressor hidden).
    max_len: rows of the learned PE table (sequence length T must be <= max_len).
    pos_encoding: "learned" (paper), "sine" (fixed sinusoids) or "none" (the paper's ablation).
    share_regressor: one regressor for all layers (paper) or one per layer.
    regressor_iters: regressor applications after each layer (paper: 1).
    regressor_at_end: ablation -- transformer first, then `regressor_iters` iterations at the end.
    init_from: "mean" (paper: start from the mean pose) or "input" (start from the input's own
        6D, inputs[..., :J*6], masked frames filled as `init_fill` says; requires a
        rotation input whose first J*6 entries are the same joints' 6D).
    init_fill: with init_from="input", how masked frames get their starting pose: "nearest"
        visible frame, or "linear" interpolation of the 6D between the previous and next
        visible frames (the nearest one beyond the ends).
    extrapolate: (init_from="input") damping lam in [0, 1) of a velocity extrapolation of the
        starting pose beyond the last (and before the first) visible frame: the frame s steps
        past the end e gets y[e] + lam (1 - lam^s) / (1 - lam) (y[e] - y[e -/+ 1]), after the
        fill and the start filter, so a missing future starts moving the way the motion went
        (damped: it stops after ~1 / (1 - lam) frames' worth of the last step) instead of
        freezing; 0 = off (the end frame held). 0.8 scored 62.7 mm against 73.0 for constant
        velocity and 85.6 for the held frame at 5 frames ahead on clean LAFAN1 test windows.
    start_filter: K > 0 (odd) adds a learnable temporal filter of K taps over the (filled)
        starting pose, weights = softmax of K learned logits shared by all channels, initialised
        to ~the identity (centre weight ~0.96). It gives the model a direct, cheap path to linear
        smoothing, which minutes of MoCap do not teach the attention layers quickly; 0 = off.
    start_filter_gate: blend the filtered and unfiltered start per window with a learned gate
        g = sigmoid(a * log(mean squared second difference of the start) + b), so the model
        can smooth noisy windows and leave clean ones alone (a = 0, b = -2 at init).
    noise_conditioning: add a learned embedding of the window's roughness (the same statistic,
        over runs of three visible frames) to every token, so the blocks and regressors know
        whether the visible frames are noisy or clean (cf. noise-level maps in image denoisers).
    visible_gate: (init_from="input") let clean visible frames pass through: every visible frame's
        output (and every `layers` entry) becomes input + g * (output - input), masked frames
        untouched, with one gate per window g = sigmoid(s * (r - c)), r = `channel_roughness` of
        the visible input (mean over channels of the log mean squared second difference, which
        separates fast clean motion from noise better than the mean over channels), learned
        (s, c) = (2, -7) at init (g < 0.1 for clean LAFAN1 windows, > 0.95 at 0.05 rad noise);
        g = 1 where the window has no run of three visible frames (no evidence either way). With
        g = 0 a visible frame's output is its input exactly; the model need not spend steps
        learning the identity on clean frames (the fill task).
    predict_translation: also regress (x2d, y2d, nearness) of the root, own regressor.
    mean_pose: (J*6,) 6D starting pose; None -> identity rotation per joint.
    mean_transl: (3,) starting (x2d, y2d, nearness); None -> zeros (image centre, z = 1).
    dtype: compute dtype of the Linear/LayerNorm layers ("bfloat16" for mixed precision);
        parameters, the pose estimate and the outputs stay float32.
    arch: "posebert" (the transformer) or "bigru" (the paper's bidirectional-GRU baseline,
        `bigru.BiGRU`, same contract and fields); `build_model` picks the class.
    """

    input_dim: int = 24 * 6
    num_joints: int = 24
    dim: int = 512
    depth: int = 4
    num_heads: int = 8
    head_dim: int = 64
    mlp_dim: int = 512
    dropout: float = 0.1
    max_len: int = 1024
    pos_encoding: str = "learned"
    share_regressor: bool = True
    regressor_iters: int = 1
    regressor_at_end: bool = False
    init_from: str = "mean"
    init_fill: str = "nearest"
    extrapolate: float = 0.0
    start_filter: int = 0
    start_filter_gate: bool = False
    noise_conditioning: bool = False
    visible_gate: bool = False
    predict_translation: bool = False
    mean_pose: tuple[float, ...] | None = None
    mean_transl: tuple[float, ...] | None = None
    dtype: str = "float32"
    arch: str = "posebert"

    def __post_init__(self):
        def bad(msg):
            raise ValueError(f"{_FILE}: PoseBERTConfig: {msg}")

        for name in ("input_dim", "num_joints", "dim", "depth", "num_heads", "head_dim",
                     "mlp_dim", "max_len", "regressor_iters"):
            v = getattr(self, name)
            if not _is_int(v) or v < 1:
                bad(f"{name} must be a positive integer, got {v!r}")
        for name in ("share_regressor", "regressor_at_end", "predict_translation"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                bad(f"{name} must be a bool, got {getattr(self, name)!r}")
        if not isinstance(self.dropout, (int, float)) or not 0.0 <= float(self.dropout) < 1.0:
            bad(f"dropout must be in [0, 1), got {self.dropout!r}")
        if self.pos_encoding not in _POS_ENCODINGS:
            bad(f"pos_encoding must be one of {_POS_ENCODINGS}, got {self.pos_encoding!r}")
        if self.pos_encoding == "sine" and self.dim % 2:
            bad(f"pos_encoding='sine' needs an even dim, got {self.dim}")
        if self.init_from not in _INIT_FROM:
            bad(f"init_from must be one of {_INIT_FROM}, got {self.init_from!r}")
        if self.init_fill not in _INIT_FILLS:
            bad(f"init_fill must be one of {_INIT_FILLS}, got {self.init_fill!r}")
        if not _is_int(self.start_filter) or self.start_filter < 0 or (
                self.start_filter and self.start_filter % 2 == 0):
            bad(f"start_filter must be 0 or an odd number of taps, got {self.start_filter!r}")
        if not isinstance(self.extrapolate, (int, float)) or not 0.0 <= float(self.extrapolate) < 1.0:
            bad(f"extrapolate must be a damping in [0, 1), got {self.extrapolate!r}")
        if self.extrapolate and self.init_from != "input":
            bad(f"extrapolate moves the input's end frames: it needs init_from='input', got "
                f"{self.init_from!r}")
        if self.visible_gate and self.init_from != "input":
            bad(f"visible_gate passes visible frames' inputs through: it needs init_from='input', "
                f"got {self.init_from!r}")
        if self.init_from == "input" and self.input_dim < 6 * self.num_joints:
            bad(f"init_from='input' starts from inputs[..., :6*num_joints] (a rotation input), "
                f"but input_dim={self.input_dim} < 6*num_joints={6 * self.num_joints}")
        if self.dtype not in _DTYPES:
            bad(f"dtype must be one of {_DTYPES}, got {self.dtype!r}")
        if self.arch not in _ARCHS:
            bad(f"arch must be one of {_ARCHS}, got {self.arch!r}")
        # JSON round trips give lists; store tuples of floats so the config stays hashable.
        for name, size in (("mean_pose", 6 * self.num_joints), ("mean_transl", 3)):
            v = getattr(self, name)
            if v is None:
                continue
            try:
                arr = np.asarray(v, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                bad(f"{name} must be a sequence of numbers, got {type(v).__name__}")
            if arr.size != size:
                bad(f"{name} must have {size} entries, got {arr.size}")
            if not np.all(np.isfinite(arr)):
                bad(f"{name} has non-finite entries")
            object.__setattr__(self, name, tuple(float(a) for a in arr))

    @property
    def output_dim(self) -> int:
        """J * 6: the regressed 6D vector per frame."""
        return 6 * self.num_joints

    @property
    def num_regressors(self) -> int:
        """Distinct regressor modules (per output branch)."""
        return 1 if (self.share_regressor or self.regressor_at_end) else self.depth

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PoseBERTConfig":
        """Inverse of to_dict; unknown keys are an error (a typo must not pass silently)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"{_FILE}: PoseBERTConfig: unknown keys {unknown}")
        return cls(**dict(d))


# --------------------------------------------------------------------------------------- data
REPRESENTATIONS = ("rotations", "keypoints3d", "keypoints3d+2d")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the windows come from and what the model sees.

    store: path of a prepared store folder. train_split: a split name or a tuple of names.
    clips / exclude_clips: fnmatch patterns on a sequence's source clip (``SequenceInfo.clip``) or
    its name; ``exclude_clips=("test2.bvh",)`` trains without any of test2.bvh, ``clips`` keeps
    only matching sequences (None = all).
    camera: the camera-centric variant (windows placed in front of a camera, ``target_transl`` in
    the batch); None = on exactly for representation "keypoints3d+2d".
    """
    store: str = ""
    train_split: str | tuple[str, ...] = "train"
    window: int = 16
    representation: Literal["rotations", "keypoints3d", "keypoints3d+2d"] = "rotations"
    stride: int = 1                       # window start stride within a sequence
    frame_step: int = 1                   # the model sees every k-th frame: store fps / k (the
                                          # paper's fps ablation; evaluation runs the k phases)
    pad_short: bool = True                # sequences shorter than window: pad (True) or skip
    clips: tuple[str, ...] | None = None
    exclude_clips: tuple[str, ...] = ()
    camera: bool | None = None
    focal: float = DEFAULT_FOCAL
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    read_threads: int = 2                 # grain threads computing batches in each process
                                          # (0: in the calling thread, no background work)
    prefetch_batches: int = 4             # batches buffered ahead (per process; 0 = none)

    def __post_init__(self):
        if self.representation not in REPRESENTATIONS:
            raise ValueError(f"DataConfig.representation must be one of {REPRESENTATIONS}, got "
                             f"{self.representation!r}")
        if self.window < 1 or self.stride < 1 or self.frame_step < 1:
            raise ValueError(f"DataConfig: window, stride and frame_step must be >= 1, got "
                             f"{self.window}, {self.stride}, {self.frame_step}")

    @property
    def use_camera(self) -> bool:
        return self.representation.endswith("+2d") if self.camera is None else bool(self.camera)


# ------------------------------------------------------------------------------- perturbations
@dataclasses.dataclass(frozen=True)
class MaskConfig:
    """Perturbations of the model inputs; every one is on/off independently.

    Defaults: the paper's best body setting (masking up to 25 % of the frames in blocks, i.e.
    ~12.5 % on average; 0.05 rad axis-angle noise; 10 % of the frames replaced by poses of another
    sequence of the batch); random-joint perturbation and keypoint noise off.
    """
    mask: bool = True
    mask_lower: float = 0.0          # fraction of the (valid) frames masked: U[lower, upper]
    mask_upper: float = 0.25
    mask_blocks: bool = True         # masked frames come in contiguous blocks
    block_min: int = 2               # block lengths drawn uniformly in [block_min, block_max]
    block_max: int = 8
    tail_prob: float = 0.0           # probability that a window also loses its last k frames,
                                     # k uniform in [block_min, block_max] (at least one frame
                                     # stays visible): a future to predict. Random blocks reach
                                     # the window's end only by chance (1 window in ~10 for
                                     # lafan_long), so future prediction is otherwise rare
    transition_prob: float = 0.0     # probability that a window's mask is an in-betweening one
                                     # instead (LAFAN1 benchmark shape): `transition_context`
                                     # visible frames at a random start, a gap of
                                     # transition_min..transition_max masked frames, one visible
                                     # target frame, every other frame masked
    transition_context: int = 10
    transition_min: int = 5
    transition_max: int = 30
    noise: bool = True
    noise_std: float = 0.05          # rad, Gaussian rotation vector per joint and frame
    noise_prob: float = 1.0          # probability that a window gets the noise at all (else clean:
                                     # teaches the model to leave clean visible frames alone)
    noise_std_min: float = 0.0       # > 0: each noisy window draws its std log-uniformly in
                                     # [noise_std_min, noise_std] (estimators' noise levels vary;
                                     # a model trained at one level mistakes lower ones for clean)
    random_pose: bool = True
    random_pose_fraction: float = 0.1  # probability that a frame shows another sequence's pose
    joint_perturb: bool = False
    joint_perturb_fraction: float = 0.1  # probability that a (frame, joint) is perturbed
    joint_perturb_std: float = 0.5       # rad, the perturbation of those joints
    keypoint_noise: bool = False     # keypoint representations only
    keypoint_noise_std: float = 0.01  # metres, Gaussian on every keypoint coordinate

    def __post_init__(self):
        if not 0.0 <= self.mask_lower <= self.mask_upper <= 1.0:
            raise ValueError(f"MaskConfig: need 0 <= mask_lower <= mask_upper <= 1, got "
                             f"{self.mask_lower}, {self.mask_upper}")
        if not 1 <= self.transition_min <= self.transition_max or self.transition_context < 1:
            raise ValueError(f"MaskConfig: need transition_context >= 1 and 1 <= transition_min "
                             f"<= transition_max, got {self.transition_context}, "
                             f"{self.transition_min}, {self.transition_max}")
        if not 1 <= self.block_min <= self.block_max:
            raise ValueError(f"MaskConfig: need 1 <= block_min <= block_max, got "
                             f"{self.block_min}, {self.block_max}")
        for f in ("random_pose_fraction", "joint_perturb_fraction", "noise_prob", "tail_prob",
                  "transition_prob"):
            if not 0.0 <= getattr(self, f) <= 1.0:
                raise ValueError(f"MaskConfig.{f} must be in [0, 1], got {getattr(self, f)}")
        for f in ("noise_std", "noise_std_min", "joint_perturb_std", "keypoint_noise_std"):
            if getattr(self, f) < 0:
                raise ValueError(f"MaskConfig.{f} must be >= 0, got {getattr(self, f)}")
        if self.noise_std_min > self.noise_std:
            raise ValueError(f"MaskConfig: need noise_std_min <= noise_std, got "
                             f"{self.noise_std_min} > {self.noise_std}")


# ------------------------------------------------------------------------------- augmentations
AXES = {"x": 0, "y": 1, "z": 2}


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Augmentations of the clean training windows (targets and inputs alike); each on/off.

    up_axis: the store's vertical axis ("x", "y" or "z"); None takes the store manifest's
      ``up_axis`` and else "y" (the LAFAN1 and BVH stores are Y-up, AMASS stores Z-up).
    """
    up_axis: str | None = None
    yaw: bool = True                     # random rotation about the vertical axis
    yaw_range_deg: float = 180.0         # angle ~ U[-range, range]
    mirror: bool = True                  # left-right mirroring with probability mirror_prob
    mirror_prob: float = 0.5
    mirror_tolerance: float = 0.05       # max rest asymmetry / mean bone length to allow mirroring
    time_warp: bool = True               # resample at a random speed (slerp) ...
    time_warp_prob: float = 0.5          # ... with this probability
    speed_min: float = 0.5               # speed ~ log-uniform in [speed_min, speed_max]
    speed_max: float = 2.0
    reverse: bool = True                 # play the window backwards with probability reverse_prob
    reverse_prob: float = 0.5
    # camera-centric variant only (DataConfig.camera): where the body is put in front of the camera
    random_placement: bool = True        # False: fixed placement at the middle of the ranges
    depth_min: float = 2.0               # metres, depth of the first frame's root
    depth_max: float = 8.0
    image_extent: float = 0.5            # first-frame root projects to U[-e, e]^2 (normalised 2D)
    min_depth: float = 0.5               # the root never comes closer to the camera than this

    def __post_init__(self):
        if self.up_axis is not None and self.up_axis not in AXES:
            raise ValueError(f"AugmentConfig.up_axis must be 'x', 'y', 'z' or None, got {self.up_axis!r}")
        if not 0 < self.speed_min <= self.speed_max:
            raise ValueError(f"AugmentConfig: need 0 < speed_min <= speed_max, got "
                             f"{self.speed_min}, {self.speed_max}")
        if not 0 < self.min_depth <= self.depth_min <= self.depth_max:
            raise ValueError(f"AugmentConfig: need 0 < min_depth <= depth_min <= depth_max, got "
                             f"{self.min_depth}, {self.depth_min}, {self.depth_max}")
        for f in ("mirror_prob", "time_warp_prob", "reverse_prob"):
            if not 0.0 <= getattr(self, f) <= 1.0:
                raise ValueError(f"AugmentConfig.{f} must be in [0, 1], got {getattr(self, f)}")

    @property
    def max_speed(self) -> float:
        """Largest speed a window can be played at (sizes the source windows)."""
        return self.speed_max if self.time_warp else 1.0


# ------------------------------------------------------------------------- optimizer, training
@dataclasses.dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-3                # Adam learning rate (the paper's)
    b1: float = 0.9
    b2: float = 0.999
    weight_decay: float = 0.0       # > 0 switches Adam to AdamW
    schedule: str = "constant"      # "constant" | "cosine" (decays to lr * final_lr_ratio)
    warmup_steps: int = 0
    decay_steps: int = 0            # cosine horizon; 0 = train.steps
    final_lr_ratio: float = 0.05
    clip_norm: float | None = None  # global-norm gradient clipping; None = off

    def __post_init__(self):
        _check_positive(self, "lr")
        _check_non_negative(self, "warmup_steps", "decay_steps", "weight_decay")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"optim.schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if self.clip_norm is not None and self.clip_norm <= 0:
            raise ValueError(f"optim.clip_norm must be > 0 or None, got {self.clip_norm}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    steps: int = 2000
    batch_size: int = 32
    seed: int = 0                   # drives init, dropout and the data order
    masked_weight: float = 1.0      # loss weight of masked frames (visible frames weigh 1)
    translation_weight: float = 1.0
    position_weight: float = 0.0    # > 0 adds a joint-position loss (FK, metres^2); 0 = the paper
    log_every: int = 50
    eval_every: int = 250           # validation every N steps (0 = never)
    eval_split: str = "val"
    early_stop_patience: int = 0    # stop after this many evals without improvement (0 = never)
    time_limit_s: float = 0.0       # stop after this many seconds of training (0 = no limit)
    num_workers: int = 0            # grain worker processes for the data pipeline
    devices: int = 0                # data-parallel devices (0 = all of every process); see parallel.py
    precision: str = "fp32"         # "fp32" | "bf16" (bf16 matmuls, f32 master weights) | "auto"
                                    # (bf16 only with bf16 hardware and a probe that finds it faster)

    def __post_init__(self):
        _check_positive(self, "steps", "batch_size", "log_every")
        if self.precision not in ("fp32", "bf16", "auto"):
            raise ValueError(f"precision must be 'fp32', 'bf16' or 'auto', got {self.precision!r}")
        _check_non_negative(self, "eval_every", "early_stop_patience", "time_limit_s",
                            "num_workers", "position_weight", "translation_weight", "masked_weight",
                            "devices")


@dataclasses.dataclass(frozen=True)
class CkptConfig:
    every: int = 1000               # save every N steps (and always at the end)
    keep: int = 3                   # keep the last k
    keep_best: bool = True          # also keep the best by validation loss in best/
    resume: bool = True             # continue from the latest checkpoint in the work dir

    def __post_init__(self):
        _check_positive(self, "every", "keep")


# ------------------------------------------------------------------------------------- the run
@dataclasses.dataclass(frozen=True)
class Config:
    model: PoseBERTConfig = dataclasses.field(default_factory=PoseBERTConfig)  # smpl sizes
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    mask: MaskConfig = dataclasses.field(default_factory=MaskConfig)
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    ckpt: CkptConfig = dataclasses.field(default_factory=CkptConfig)
    name: str = "custom"

    def __post_init__(self):
        _check_finite(self, "")
        m = self.model
        if getattr(m, "pos_encoding", None) == "learned" and self.data.window > m.max_len:
            raise ValueError(f"data.window={self.data.window} is longer than model.max_len="
                             f"{m.max_len}, the rows of the learned positional encoding")


def _check_finite(node, where: str) -> None:
    """Every float of every section (tuples included) must be finite: an inf or NaN learning
    rate, weight or probability would train on garbage without a word."""
    if dataclasses.is_dataclass(node):
        for f in dataclasses.fields(node):
            _check_finite(getattr(node, f.name), f"{where}.{f.name}" if where else f.name)
    elif isinstance(node, (tuple, list)):
        for i, v in enumerate(node):
            _check_finite(v, f"{where}[{i}]")
    elif isinstance(node, float) and not math.isfinite(node):
        raise ValueError(f"{where} must be a finite number, got {node!r}")
