"""Every section of a run's configuration, in one place: frozen dataclasses that check their own
values in `__post_init__`. NumPy only, so the data side and grain workers import it.

    Config(model=PoseBERTConfig, data=DataConfig, mask=MaskConfig, augment=AugmentConfig,
           optim=OptimConfig, train=TrainConfig, ckpt=CkptConfig, name)

One validation style for all of them: each field's annotation is its type check (`Literal[...]`
for the enumerations, `int`, `float` (finite), `bool`, `str`, a section, or `X | None`), run by
`check_types` before the section's own range and consistency checks; every refusal is a
ValueError "section.field <problem>, got <value>" (`config.loading` turns it into a ConfigError
naming the file or the override).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from typing import Any, ClassVar, Literal, Mapping

import numpy as np

# The virtual camera of the camera-centric variant (focal length in pixels, image (W, H)).
DEFAULT_FOCAL = 1500.0
DEFAULT_IMAGE_SIZE = (1024, 1024)

# The model fields that follow from the data store (`data.derived.resolve_model_config`).
DERIVED_FIELDS = ("input_dim", "num_joints", "mean_pose")

Representation = Literal["rotations", "keypoints3d", "keypoints3d+2d"]
REPRESENTATIONS = typing.get_args(Representation)
UpAxis = Literal["x", "y", "z"]
AXES = {a: i for i, a in enumerate(typing.get_args(UpAxis))}


# --------------------------------------------------------------------------------- validation
def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_finite_number(v) -> bool:
    return (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
            and math.isfinite(v))


def _is_bool(v) -> bool:
    return isinstance(v, (bool, np.bool_))


# annotation -> (what the message says it must be, the test)
_SCALARS = {int: ("an integer", _is_int), float: ("a finite number", _is_finite_number),
            bool: ("true or false", _is_bool), str: ("a string", lambda v: isinstance(v, str))}


def _fail(section, name: str, problem: str, *, shown: str | None = None):
    """Raises the one message form: 'section.field <problem>, got <value>' (`shown` replaces the
    value's repr where that would be long or beside the point)."""
    got = repr(getattr(section, name)) if shown is None else shown
    raise ValueError(f"{section.section_name}.{name} {problem}, got {got}")


def _type_problem(value, tp) -> str | None:
    """What `value` must be to fit annotation `tp` (None when it fits, or when `tp` is a sequence
    type, which its section checks itself)."""
    union = typing.get_origin(tp) in (typing.Union, types.UnionType)
    arms = typing.get_args(tp) if union else (tp,)
    optional = type(None) in arms
    if value is None and optional:
        return None
    wants = []
    for arm in arms:
        if arm is type(None):
            continue
        if typing.get_origin(arm) is Literal:
            if any(isinstance(value, type(a)) and value == a for a in typing.get_args(arm)):
                return None
            wants.append(f"one of {typing.get_args(arm)}")
        elif arm in _SCALARS:
            what, fits = _SCALARS[arm]
            if fits(value):
                return None
            wants.append(what)
        elif dataclasses.is_dataclass(arm):
            if isinstance(value, arm):
                return None
            wants.append(f"a {arm.__name__}")
        else:
            return None
    return "must be " + " or ".join(wants + (["None"] if optional else []))


@functools.cache
def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def check_types(section) -> None:
    """Every field of `section` against its annotation (the sections' first check)."""
    hints = _hints(type(section))
    for f in dataclasses.fields(section):
        problem = _type_problem(getattr(section, f.name), hints[f.name])
        if problem:
            _fail(section, f.name, problem)


def _positive(section, *names):
    for n in names:
        if getattr(section, n) <= 0:
            _fail(section, n, "must be > 0")


def _non_negative(section, *names):
    for n in names:
        if getattr(section, n) < 0:
            _fail(section, n, "must be >= 0")


def _fraction(section, *names, below_one: bool = False):
    """Each field in [0, 1] (or [0, 1) with below_one)."""
    for n in names:
        v = getattr(section, n)
        if not (0.0 <= v < 1.0 if below_one else 0.0 <= v <= 1.0):
            _fail(section, n, "must be in [0, 1)" if below_one else "must be in [0, 1]")


def _ordered(section, *names):
    """getattr(section, names[0]) <= names[1] <= ...; the first field out of order is named."""
    for lo, hi in zip(names, names[1:]):
        if getattr(section, lo) > getattr(section, hi):
            _fail(section, lo, f"must be <= {section.section_name}.{hi}="
                               f"{getattr(section, hi)!r}")


# -------------------------------------------------------------------------------------- model
@dataclasses.dataclass(frozen=True)
class PoseBERTConfig:
    """Hyper-parameters of one PoseBERT. Frozen and hashable (it is static model structure).

    Derived from the data store (`DERIVED_FIELDS`; `data.derived.resolve_model_config` fills
    them before training, and refuses a value set by hand that disagrees with the store):
    input_dim: per-frame input size (6*J for rotations, 3J+6 for keypoints, +2J with 2D).
    num_joints: J, output joints; the model outputs J*6 (6D) and (J, 3, 3) rotations.
        (Defaults 144 / 24 = SMPL, so PoseBERTConfig() is the `smpl` preset.)
    mean_pose: (J*6,) 6D starting pose; None -> the mean pose of the store's training frames
        (identity rotations when the model is built without a store). A given one of the right
        size is kept.

    Set by the user:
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
        freezing; 0 = off (the end frame held).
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
        (s, c) = (2, -7) at init, so the gate starts nearly shut on clean motion and open on
        noisy input; g = 1 where the window has no run of three visible frames (no evidence
        either way). With g = 0 a visible frame's output is its input exactly, so the model need
        not spend steps learning the identity on clean frames (the fill task).
    predict_translation: also regress (x2d, y2d, nearness) of the root, own regressor.
    mean_transl: (3,) starting (x2d, y2d, nearness); None -> zeros (image centre, z = 1).
    dtype: compute dtype of the Linear/LayerNorm layers ("bfloat16" for mixed precision);
        parameters, the pose estimate and the outputs stay float32.
    arch: "posebert" (the transformer) or "bigru" (the paper's bidirectional-GRU baseline,
        `bigru.BiGRU`, same contract and fields); `build_model` picks the class.
    """
    section_name: ClassVar[str] = "model"

    input_dim: int = 24 * 6
    num_joints: int = 24
    dim: int = 512
    depth: int = 4
    num_heads: int = 8
    head_dim: int = 64
    mlp_dim: int = 512
    dropout: float = 0.1
    max_len: int = 1024
    pos_encoding: Literal["learned", "sine", "none"] = "learned"
    share_regressor: bool = True
    regressor_iters: int = 1
    regressor_at_end: bool = False
    init_from: Literal["mean", "input"] = "mean"
    init_fill: Literal["nearest", "linear"] = "nearest"
    extrapolate: float = 0.0
    start_filter: int = 0
    start_filter_gate: bool = False
    noise_conditioning: bool = False
    visible_gate: bool = False
    predict_translation: bool = False
    mean_pose: tuple[float, ...] | None = None
    mean_transl: tuple[float, ...] | None = None
    dtype: Literal["float32", "bfloat16", "float16"] = "float32"
    arch: Literal["posebert", "bigru"] = "posebert"

    def __post_init__(self):
        check_types(self)
        _positive(self, "input_dim", "num_joints", "dim", "depth", "num_heads", "head_dim",
                  "mlp_dim", "max_len", "regressor_iters")
        _fraction(self, "dropout", "extrapolate", below_one=True)
        if self.pos_encoding == "sine" and self.dim % 2:
            _fail(self, "dim", "must be even for pos_encoding='sine'")
        if self.start_filter < 0 or (self.start_filter and self.start_filter % 2 == 0):
            _fail(self, "start_filter", "must be 0 or an odd number of taps")
        # These three read the input's own rotations.
        if self.extrapolate and self.init_from != "input":
            _fail(self, "extrapolate", "(moving the input's end frames) needs init_from='input'",
                  shown=f"init_from={self.init_from!r}")
        if self.visible_gate and self.init_from != "input":
            _fail(self, "visible_gate", "(passing visible frames' inputs through) needs "
                  "init_from='input'", shown=f"init_from={self.init_from!r}")
        if self.init_from == "input" and self.input_dim < 6 * self.num_joints:
            _fail(self, "input_dim", f"must be >= 6*num_joints={6 * self.num_joints} for "
                  f"init_from='input' (a rotation input, started from inputs[..., :6*num_joints])")
        # JSON round trips give lists; store tuples of floats so the config stays hashable.
        for name, size in (("mean_pose", 6 * self.num_joints), ("mean_transl", 3)):
            v = getattr(self, name)
            if v is None:
                continue
            try:
                arr = np.asarray(v, dtype=np.float64).reshape(-1)
            except (TypeError, ValueError):
                _fail(self, name, "must be a sequence of numbers", shown=type(v).__name__)
            if arr.size != size:
                _fail(self, name, f"must have {size} entries", shown=f"{arr.size}")
            if not np.all(np.isfinite(arr)):
                _fail(self, name, "must be finite",
                      shown=f"{arr[~np.isfinite(arr)][0]} at entry "
                            f"{int(np.flatnonzero(~np.isfinite(arr))[0])}")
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
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ValueError(f"{cls.section_name} has unknown keys {unknown}; valid keys: {names}")
        return cls(**dict(d))


# --------------------------------------------------------------------------------------- data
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
    section_name: ClassVar[str] = "data"

    store: str = ""
    train_split: str | tuple[str, ...] = "train"
    window: int = 16
    representation: Representation = "rotations"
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
    feed: Literal["auto", "device", "host"] = "auto"  # where the training batch is computed:
                                          # "device" = inside the jitted step from the store on
                                          # the device (the host sends window indices only),
                                          # "host" = the grain pipeline; "auto" = device for
                                          # rotation inputs without camera and a store that fits

    def __post_init__(self):
        check_types(self)
        _positive(self, "window", "stride", "frame_step")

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
    section_name: ClassVar[str] = "mask"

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
        check_types(self)
        _fraction(self, "mask_lower", "mask_upper", "random_pose_fraction",
                  "joint_perturb_fraction", "noise_prob", "tail_prob", "transition_prob")
        _ordered(self, "mask_lower", "mask_upper")
        _positive(self, "transition_context", "transition_min", "block_min")
        _ordered(self, "transition_min", "transition_max")
        _ordered(self, "block_min", "block_max")
        _non_negative(self, "noise_std", "noise_std_min", "joint_perturb_std",
                      "keypoint_noise_std")
        _ordered(self, "noise_std_min", "noise_std")


# ------------------------------------------------------------------------------- augmentations
@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Augmentations of the clean training windows (targets and inputs alike); each on/off.

    up_axis: the store's vertical axis ("x", "y" or "z"); None takes the store manifest's
      ``up_axis`` and else "y" (the LAFAN1 and BVH stores are Y-up, AMASS stores Z-up).
    """
    section_name: ClassVar[str] = "augment"

    up_axis: UpAxis | None = None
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
        check_types(self)
        _positive(self, "speed_min", "min_depth")
        _ordered(self, "speed_min", "speed_max")
        _ordered(self, "min_depth", "depth_min", "depth_max")
        _fraction(self, "mirror_prob", "time_warp_prob", "reverse_prob")

    @property
    def max_speed(self) -> float:
        """Largest speed a window can be played at (sizes the source windows)."""
        return self.speed_max if self.time_warp else 1.0


# ------------------------------------------------------------------------- optimizer, training
@dataclasses.dataclass(frozen=True)
class OptimConfig:
    section_name: ClassVar[str] = "optim"

    lr: float = 1e-3                # Adam learning rate (the paper's)
    b1: float = 0.9
    b2: float = 0.999
    weight_decay: float = 0.0       # > 0 switches Adam to AdamW
    schedule: Literal["constant", "cosine"] = "constant"  # cosine decays to lr * final_lr_ratio
    warmup_steps: int = 0
    decay_steps: int = 0            # cosine horizon; 0 = train.steps
    final_lr_ratio: float = 0.05
    clip_norm: float | None = None  # global-norm gradient clipping; None = off

    def __post_init__(self):
        check_types(self)
        _positive(self, "lr")
        _non_negative(self, "warmup_steps", "decay_steps", "weight_decay")
        if self.clip_norm is not None:
            _positive(self, "clip_norm")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    section_name: ClassVar[str] = "train"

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
    # "bf16": bf16 matmuls, f32 master weights; "auto": bf16 only with bf16 hardware and a probe
    # that finds it faster
    precision: Literal["fp32", "bf16", "auto"] = "fp32"

    def __post_init__(self):
        check_types(self)
        _positive(self, "steps", "batch_size", "log_every")
        _non_negative(self, "eval_every", "early_stop_patience", "time_limit_s",
                      "num_workers", "position_weight", "translation_weight", "masked_weight",
                      "devices")


@dataclasses.dataclass(frozen=True)
class CkptConfig:
    section_name: ClassVar[str] = "ckpt"

    every: int = 1000               # save every N steps (and always at the end)
    keep: int = 3                   # keep the last k
    keep_best: bool = True          # also keep the best by validation loss in best/
    resume: bool = True             # continue from the latest checkpoint in the work dir
    # Write checkpoints on a thread while training goes on (one process): "auto" does on an
    # accelerator, not on a CPU, where the writer took the cores the step runs on (2-core EPYC:
    # loop 0.92x with it, 0.98x without, against a run without validation or checkpoints).
    background: Literal["auto", "on", "off"] = "auto"

    def __post_init__(self):
        check_types(self)
        _positive(self, "every", "keep")


# ------------------------------------------------------------------------------------- the run
@dataclasses.dataclass(frozen=True)
class Config:
    section_name: ClassVar[str] = "config"

    model: PoseBERTConfig = dataclasses.field(default_factory=PoseBERTConfig)  # smpl sizes
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    mask: MaskConfig = dataclasses.field(default_factory=MaskConfig)
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    ckpt: CkptConfig = dataclasses.field(default_factory=CkptConfig)
    name: str = "custom"

    def __post_init__(self):
        check_types(self)  # each section checked its own fields when it was built
        if self.model.pos_encoding == "learned" and self.data.window > self.model.max_len:
            raise ValueError(f"data.window must be <= model.max_len={self.model.max_len} (the "
                             f"rows of the learned positional encoding), got {self.data.window}")
