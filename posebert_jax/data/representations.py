"""What the model sees: pose -> per-frame input vectors, as pure NumPy functions (with inverses).

The data pipeline runs in grain worker processes, so everything here is NumPy (no JAX import):
small vectorised functions over any leading dimensions ``...``, float32 in, float32 out.

Representations (the paper's "Input ... representation" paragraphs):

* **rotations** -- per-frame 6D of all J joints, root orientation included: ``J * 6`` numbers.
  6D is the official PoseBERT layout, the first two columns of R flattened row-major
  (``R[..., :, :2].reshape(..., 6)``, == ``rotations.rotmat_to_sixd``); the inverse is
  Gram-Schmidt on those two columns (== ``rotations.sixd_to_rotmat``).
* **keypoints3d** -- K joint positions, bone lengths normalised along the tree from the root to
  reference (mean) bone lengths, root moved to the origin, rotated into a canonical frame
  (body: root -> spine/neck on +Y, right -> left shoulder on +X; hand: wrist -> middle-finger base
  on +Y, pinky -> index base on +X), concatenated with the 6D of that canonical rotation:
  ``3K + 6`` numbers.
* **2D keypoints** -- pinhole projection by a fixed camera at the origin (focal 1500, principal
  point at the image centre), normalised to [-1, 1]: ``2K`` numbers.
* **translation target** -- ``(x2d, y2d, nearness = log(1/z))`` of the root, with its inverse.

Camera frame: OpenCV-like, x right, y down, z forward (depth > 0). Image normalisation divides
by half the *larger* image side so that both axes keep the same scale (square pixels stay
square): ``x_n = (f * x / z) / (S / 2)`` with ``S = max(W, H)``; a point on the optical axis maps
to (0, 0), and the image spans [-W/S, W/S] x [-H/S, H/S] (so [-1, 1] on the larger side).

The NumPy rotation maths (6D, axis-angle, quaternions, slerp, forward kinematics) lives in
``posebert_jax.maths.np_rotations``.
"""
from __future__ import annotations

import dataclasses
import re
from typing import Sequence

import numpy as np

from posebert_jax.config.sections import DEFAULT_FOCAL, DEFAULT_IMAGE_SIZE
from posebert_jax.maths.np_rotations import rotmat_to_sixd, sixd_to_rotmat

__all__ = [
    "rotations_to_input", "input_to_rotmats",
    "CanonicalSpec", "canonical_spec", "SMPL_CANONICAL", "MANO_CANONICAL",
    "bone_lengths", "normalise_bone_lengths", "canonical_rotation",
    "keypoints_to_input", "input_to_keypoints",
    "project_to_2d", "translation_target", "translation_from_target",
    "DEFAULT_FOCAL", "DEFAULT_IMAGE_SIZE",
]

_EPS = 1e-8


def _f32(x) -> np.ndarray:
    x = np.asarray(x)
    return x if x.dtype == np.float32 else x.astype(np.float32)


# ============================================================================================
# rotations representation

def rotations_to_input(rotmats: np.ndarray) -> np.ndarray:
    """Local rotations (..., J, 3, 3) -> model input (..., J * 6), 6D of every joint (root first)."""
    rotmats = np.asarray(rotmats)
    if rotmats.ndim < 3 or rotmats.shape[-2:] != (3, 3):
        raise ValueError(f"representations.rotations_to_input: expected (..., J, 3, 3), got "
                         f"{rotmats.shape}")
    J = rotmats.shape[-3]
    return _f32(rotmats[..., :, :2].reshape(*rotmats.shape[:-3], J * 6))


def input_to_rotmats(x: np.ndarray) -> np.ndarray:
    """Inverse of `rotations_to_input`: (..., J * 6) -> (..., J, 3, 3) by Gram-Schmidt."""
    x = np.asarray(x)
    if x.shape[-1] % 6:
        raise ValueError(f"representations.input_to_rotmats: last dim {x.shape[-1]} is not J * 6")
    return _f32(sixd_to_rotmat(x.reshape(*x.shape[:-1], x.shape[-1] // 6, 6)))


# ============================================================================================
# keypoints representation

@dataclasses.dataclass(frozen=True)
class CanonicalSpec:
    """Joints defining the canonical frame of a keypoint set.

    The frame's origin is ``origin``; +Y points from ``origin`` to ``y_joint``; +X is the part of
    ``x_pos - x_neg`` orthogonal to Y; Z = X x Y (right-handed).
    Body: origin = root (pelvis / Hips), y_joint = neck (top of the spine), x_pos / x_neg = left /
    right shoulder (so a person facing +Z with Y up has its left side on +X, as SMPL's rest pose).
    Hand: origin = wrist, y_joint = middle-finger base, x_pos / x_neg = index / pinky base.
    """
    origin: int
    y_joint: int
    x_pos: int
    x_neg: int
    kind: str = "body"

    def check(self, num_keypoints: int) -> None:
        for f in ("origin", "y_joint", "x_pos", "x_neg"):
            v = getattr(self, f)
            if not 0 <= v < num_keypoints:
                raise ValueError(f"CanonicalSpec.{f} = {v} is not a keypoint index < {num_keypoints}")


# SMPL: pelvis 0, neck 12, left_shoulder 16, right_shoulder 17 (skeleton.SMPL_JOINT_NAMES).
SMPL_CANONICAL = CanonicalSpec(origin=0, y_joint=12, x_pos=16, x_neg=17, kind="body")
# MANO (16 joints or the 21 keypoints of skeleton.MANO_KEYPOINT_NAMES): wrist 0, index1 1,
# middle1 4, pinky1 7.
MANO_CANONICAL = CanonicalSpec(origin=0, y_joint=4, x_pos=1, x_neg=7, kind="hand")


def _norm_name(n: str) -> str:
    n = n.split(":")[-1].split("|")[-1]  # mixamorig:LeftArm, namespaces
    return re.sub(r"[^a-z0-9]", "", n.lower())


def _find(names_n: list[str], candidates: Sequence[str]) -> int | None:
    for c in candidates:
        if c in names_n:
            return names_n.index(c)
    return None


def canonical_spec(names: Sequence[str]) -> CanonicalSpec:
    """The canonical-frame joints of a skeleton, found from its joint names.

    Knows SMPL (``pelvis``/``neck``/``left_shoulder``...), MANO (``wrist``/``middle1``/``index1``/
    ``pinky1``), LAFAN1/Mixamo-like BVH (``Hips``, ``Neck`` or the last ``Spine*``, ``LeftArm``/
    ``RightArm`` or ``LeftShoulder``/``RightShoulder``) and CMU ASF (``root``, ``lowerneck``/
    ``thorax``, ``lhumerus``/``rhumerus``). Raises ValueError listing the names otherwise.
    """
    n = [_norm_name(x) for x in names]
    hand = _find(n, ["wrist"])
    if hand is not None and _find(n, ["middle1"]) is not None:
        idx, pinky = _find(n, ["index1"]), _find(n, ["pinky1"])
        spec = CanonicalSpec(hand, _find(n, ["middle1"]), -1 if idx is None else idx,
                             -1 if pinky is None else pinky, kind="hand")
        spec.check(len(n))
        return spec
    origin = _find(n, ["pelvis", "hips", "hip", "root"])
    if origin is None:
        origin = 0
    y = _find(n, ["neck", "neck1", "lowerneck", "upperneck", "thorax"])
    if y is None:  # the last spine joint
        spines = [i for i, x in enumerate(n) if x.startswith("spine") or x.startswith("chest")]
        y = spines[-1] if spines else None
    xp = _find(n, ["leftshoulder", "leftarm", "lhumerus", "lshoulder", "leftupperarm"])
    xn = _find(n, ["rightshoulder", "rightarm", "rhumerus", "rshoulder", "rightupperarm"])
    # In SMPL "left_shoulder" is the gleno-humeral joint; in BVH rigs LeftShoulder is the clavicle
    # and LeftArm the shoulder joint proper: prefer it when both exist.
    if "leftarm" in n and "rightarm" in n and "leftcollar" not in n:
        xp, xn = n.index("leftarm"), n.index("rightarm")
    if y is None or xp is None or xn is None:
        raise ValueError(f"canonical_spec: cannot find the spine/neck and left/right shoulder joints "
                         f"among the joint names {list(names)}; pass a CanonicalSpec explicitly")
    return CanonicalSpec(origin, y, xp, xn, kind="body")


def bone_lengths(offsets: np.ndarray) -> np.ndarray:
    """Rest bone lengths (J,) from skeleton offsets (J, 3); the root's entry is 0."""
    L = np.linalg.norm(np.asarray(offsets, np.float64), axis=-1)
    L[0] = 0.0
    return L.astype(np.float32)


def _ancestor_matrix(parents: Sequence[int]) -> np.ndarray:
    """A (K, K): A[j, k] = 1 where bone k (joint k != root, ending at k) lies on root -> j."""
    K = len(parents)
    A = np.zeros((K, K), np.float32)
    for j in range(K):
        k = j
        while parents[k] >= 0:
            A[j, k] = 1.0
            k = parents[k]
    return A


def normalise_bone_lengths(positions: np.ndarray, parents: Sequence[int],
                           lengths: np.ndarray) -> np.ndarray:
    """Rescale every bone to ``lengths`` keeping its direction, walking from the root outwards.

    positions (..., K, 3) -> (..., K, 3) with the root at the origin and
    ``|p[j] - p[parent[j]]| == lengths[j]``. A zero-length bone has no direction and stays zero
    (its child keypoint sits on its parent). Vectorised as one matmul with the ancestor matrix.
    """
    positions = np.asarray(positions)
    parents = tuple(int(p) for p in parents)
    par = np.array([max(p, 0) for p in parents])
    bones = positions - positions[..., par, :]                        # root row is 0
    norm = np.linalg.norm(bones, axis=-1, keepdims=True)
    unit = np.where(norm > _EPS, bones / np.maximum(norm, _EPS), 0.0)
    scaled = unit * np.asarray(lengths, positions.dtype)[:, None]
    return (_ancestor_matrix(parents) @ scaled).astype(positions.dtype, copy=False)


def canonical_rotation(positions: np.ndarray, spec: CanonicalSpec) -> np.ndarray:
    """World-from-canonical rotation (..., 3, 3) of keypoints (..., K, 3): columns X, Y, Z.

    Y = unit(p[y_joint] - p[origin]); X = unit(p[x_pos] - p[x_neg] minus its Y part); Z = X x Y.
    Canonical coordinates are ``R^T (p - p[origin])``.
    """
    p = np.asarray(positions)
    y = p[..., spec.y_joint, :] - p[..., spec.origin, :]
    x = p[..., spec.x_pos, :] - p[..., spec.x_neg, :]
    y = y / np.maximum(np.linalg.norm(y, axis=-1, keepdims=True), _EPS)
    x = x - np.sum(x * y, -1, keepdims=True) * y
    x = x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), _EPS)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def keypoints_to_input(positions: np.ndarray, parents: Sequence[int], mean_bone_lengths: np.ndarray,
                       spec: CanonicalSpec) -> np.ndarray:
    """3D keypoints (..., K, 3) -> model input (..., 3K + 6).

    1. bone lengths normalised to ``mean_bone_lengths`` (K,) from the root outwards
       (`normalise_bone_lengths`), root at the origin;
    2. canonical rotation R of the normalised keypoints (`canonical_rotation`);
    3. output = concat(flatten(R^T p) (3K), 6D of R (6)), 6D = R[:, :2] row-major.
    The 3K part is therefore invariant to the global position and orientation of the body, which
    the 6D part carries. `input_to_keypoints` inverts steps 2-3 exactly (and 1 up to bone lengths).
    """
    positions = np.asarray(positions)
    K = positions.shape[-2]
    spec.check(K)
    if len(parents) != K or np.shape(mean_bone_lengths) != (K,):
        raise ValueError(f"representations.keypoints_to_input: {K} keypoints but {len(parents)} "
                         f"parents and mean_bone_lengths of shape {np.shape(mean_bone_lengths)}")
    p = normalise_bone_lengths(positions, parents, mean_bone_lengths)
    p = p - p[..., spec.origin:spec.origin + 1, :]  # origin joint at 0 (the root already is)
    R = canonical_rotation(p, spec)
    canon = p @ R                                   # rows: (R^T p_k)^T for every keypoint
    return _f32(np.concatenate([canon.reshape(*p.shape[:-2], 3 * K), rotmat_to_sixd(R)], -1))


def input_to_keypoints(x: np.ndarray, parents: Sequence[int] | None = None,
                       bone_lengths_: np.ndarray | None = None) -> np.ndarray:
    """Inverse of `keypoints_to_input`: (..., 3K + 6) -> keypoints (..., K, 3), origin at 0.

    Rotates the canonical keypoints back by the (Gram-Schmidt of the) stored 6D rotation. With
    ``parents`` and ``bone_lengths_`` the bones are rescaled to those lengths (e.g. a subject's own
    bone lengths); without, the normalised (mean) bone lengths remain.
    """
    x = np.asarray(x)
    if (x.shape[-1] - 6) % 3 or x.shape[-1] < 9:
        raise ValueError(f"representations.input_to_keypoints: last dim {x.shape[-1]} is not 3K + 6")
    K = (x.shape[-1] - 6) // 3
    canon = x[..., :3 * K].reshape(*x.shape[:-1], K, 3)
    R = sixd_to_rotmat(x[..., 3 * K:])
    p = canon @ np.swapaxes(R, -1, -2)              # rows: (R c_k)^T
    if bone_lengths_ is not None:
        if parents is None:
            raise ValueError("representations.input_to_keypoints: bone_lengths_ needs parents")
        p = normalise_bone_lengths(p, parents, bone_lengths_)
    return _f32(p)


# ============================================================================================
# camera: 2D keypoints and the translation target

def _half_side(image_size) -> float:
    W, H = image_size
    if W <= 0 or H <= 0:
        raise ValueError(f"representations: image_size must be positive (W, H), got {image_size}")
    return 0.5 * float(max(W, H))


def project_to_2d(positions: np.ndarray, focal: float = DEFAULT_FOCAL,
                  image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                  min_depth: float = 1e-3) -> np.ndarray:
    """Camera-frame points (..., K, 3) -> normalised image coordinates (..., 2K) in [-1, 1].

    Pinhole camera at the origin looking along +z, principal point at the image centre:
    ``(x_n, y_n) = focal * (x, y) / z / (max(W, H) / 2)``. Depth is clamped to ``min_depth`` so
    points behind the camera never divide by zero (they are invalid for this camera anyway).
    """
    p = np.asarray(positions)
    z = np.maximum(p[..., 2:3], min_depth)
    uv = p[..., :2] / z * (focal / _half_side(image_size))
    return _f32(uv.reshape(*p.shape[:-2], 2 * p.shape[-2]))


def translation_target(root_position: np.ndarray, focal: float = DEFAULT_FOCAL,
                       image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                       min_depth: float = 1e-3) -> np.ndarray:
    """Camera-frame root position (..., 3) -> (x2d, y2d, nearness = log(1 / z)) (..., 3)."""
    p = np.asarray(root_position)
    z = np.maximum(p[..., 2:3], min_depth)
    uv = p[..., :2] / z * (focal / _half_side(image_size))
    return _f32(np.concatenate([uv, -np.log(z)], axis=-1))


def translation_from_target(target: np.ndarray, focal: float = DEFAULT_FOCAL,
                            image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE) -> np.ndarray:
    """Inverse of `translation_target`: (x2d, y2d, nearness) (..., 3) -> camera (x, y, z) (..., 3)."""
    t = np.asarray(target)
    z = np.exp(-t[..., 2:3])
    xy = t[..., :2] * (_half_side(image_size) / focal) * z
    return _f32(np.concatenate([xy, z], axis=-1))
