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

The module also holds the small NumPy rotation helpers the pipeline needs (6D, axis-angle,
quaternions, slerp, forward kinematics); conventions match ``posebert_jax.rotations``:
column vectors (``x_world = R @ x_local``), quaternions scalar-last (x, y, z, w).
"""
from __future__ import annotations

import dataclasses
import re
from typing import Sequence

import numpy as np

__all__ = [
    # rotation helpers (NumPy twins of posebert_jax.rotations)
    "rotmat_to_sixd_np", "sixd_to_rotmat_np", "rotvec_to_rotmat_np", "rotmat_to_quat_np",
    "quat_to_rotmat_np", "slerp_rotmat_np", "axis_angle_rotmat_np", "forward_kinematics_np",
    # representations
    "rotations_to_input", "input_to_rotmats",
    "CanonicalSpec", "canonical_spec", "SMPL_CANONICAL", "MANO_CANONICAL",
    "bone_lengths", "normalise_bone_lengths", "canonical_rotation",
    "keypoints_to_input", "input_to_keypoints",
    "project_to_2d", "translation_target", "translation_from_target",
    "DEFAULT_FOCAL", "DEFAULT_IMAGE_SIZE",
]

DEFAULT_FOCAL = 1500.0
DEFAULT_IMAGE_SIZE = (1024, 1024)  # (W, H) pixels
_EPS = 1e-8


def _f32(x) -> np.ndarray:
    x = np.asarray(x)
    return x if x.dtype == np.float32 else x.astype(np.float32)


# ============================================================================================
# NumPy rotation helpers

def rotmat_to_sixd_np(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): first two columns flattened row-major (official PoseBERT layout)."""
    R = np.asarray(R)
    return R[..., :, :2].reshape(*R.shape[:-2], 6)


def sixd_to_rotmat_np(x: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3): reshape to (..., 3, 2), Gram-Schmidt on the 2 columns, 3rd = cross.

    Exact inverse of `rotmat_to_sixd_np` on rotation matrices; any 6 numbers with two independent
    columns give a rotation (degenerate inputs are guarded by a tiny epsilon, never NaN).
    """
    x = np.asarray(x)
    if x.shape[-1] != 6:
        raise ValueError(f"representations.sixd_to_rotmat_np: expected (..., 6), got {x.shape}")
    x = x.reshape(*x.shape[:-1], 3, 2)
    a, b = x[..., 0], x[..., 1]
    c0 = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), _EPS)
    b = b - np.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), _EPS)
    c2 = np.cross(c0, c1)
    return np.stack([c0, c1, c2], axis=-1)


def rotvec_to_rotmat_np(v: np.ndarray) -> np.ndarray:
    """Axis-angle (..., 3) (radians) -> (..., 3, 3), Rodrigues; Taylor series near angle 0.

    R = I + a [v]x + b [v]x^2 with a = sin(t)/t, b = (1 - cos t)/t^2, written out per element.
    """
    v = np.asarray(v)
    if v.dtype.kind != "f":
        v = v.astype(np.float32)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    xx, yy, zz = x * x, y * y, z * z
    th2 = xx + yy + zz
    small = th2 < 1e-6
    th = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / (th * th))
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    ax, ay, az = a * x, a * y, a * z
    R = np.stack([1.0 - b * (yy + zz), bxy - az, bxz + ay,
                  bxy + az, 1.0 - b * (xx + zz), byz - ax,
                  bxz - ay, byz + ax, 1.0 - b * (xx + yy)], axis=-1)
    return R.reshape(*v.shape[:-1], 3, 3).astype(v.dtype, copy=False)


def axis_angle_rotmat_np(angle: np.ndarray, axis: int) -> np.ndarray:
    """Rotations (..., 3, 3) by ``angle`` (...) radians about coordinate axis 0, 1 or 2."""
    angle = np.asarray(angle, dtype=np.float32)
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]  # the plane that rotates (right-handed)
    R = np.zeros((*angle.shape, 3, 3), np.float32)
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def rotmat_to_quat_np(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> unit quaternions (..., 4) (x, y, z, w), w >= 0 (Shepperd's method)."""
    R = np.asarray(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # four candidate formulas; use the one with the largest pivot (numerically stable)
    cand = np.stack([
        np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1], 1.0 + tr], -1),
        np.stack([1.0 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0],
                  R[..., 0, 2] + R[..., 2, 0], R[..., 2, 1] - R[..., 1, 2]], -1),
        np.stack([R[..., 0, 1] + R[..., 1, 0], 1.0 - m00 + m11 - m22,
                  R[..., 1, 2] + R[..., 2, 1], R[..., 0, 2] - R[..., 2, 0]], -1),
        np.stack([R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1],
                  1.0 - m00 - m11 + m22, R[..., 1, 0] - R[..., 0, 1]], -1),
    ], axis=-2)  # (..., 4 candidates, 4)
    pivot = np.stack([tr, m00, m11, m22], -1)
    best = np.argmax(pivot, axis=-1)[..., None, None]
    q = np.take_along_axis(cand, np.broadcast_to(best, (*best.shape[:-2], 1, 4)), axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_to_rotmat_np(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) (x, y, z, w), normalised here -> (..., 3, 3)."""
    q = np.asarray(q)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], axis=-1).reshape(*q.shape[:-1], 3, 3)


def _slerp_quat(R0: np.ndarray, R1: np.ndarray, t: np.ndarray) -> np.ndarray:
    q0, q1 = rotmat_to_quat_np(R0), rotmat_to_quat_np(R1)
    d = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    th = np.arccos(np.clip(np.abs(d), 0.0, 1.0))
    s = np.sin(th)
    tt = t[..., None]
    lin = s < 1e-4  # nearly equal rotations: normalised lerp is exact to float precision
    safe = np.where(lin, 1.0, s)
    w0 = np.where(lin, 1.0 - tt, np.sin((1.0 - tt) * th) / safe)
    w1 = np.where(lin, tt, np.sin(tt * th) / safe)
    return quat_to_rotmat_np(w0 * q0 + w1 * q1)


def slerp_rotmat_np(R0: np.ndarray, R1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation (shortest path) from R0 (t=0) to R1 (t=1): R0 @ exp(t log(R0^T R1)).

    R0, R1 (..., 3, 3); t broadcastable to the leading dims ``...``. Where t == 0 exactly the
    result is R0 itself (bit-exact), so resampling at integer times copies frames. The relative
    rotation's log comes from its skew part and trace (cheap, exact below ~150 degrees); the
    rare pairs farther apart go through quaternions, which stay accurate up to 180 degrees.
    """
    R0, R1 = np.asarray(R0), np.asarray(R1)
    dtype = R0.dtype if R0.dtype.kind == "f" else np.float32
    t = np.broadcast_to(np.asarray(t, dtype), R0.shape[:-2])
    Rr = np.swapaxes(R0, -1, -2) @ R1
    v = 0.5 * np.stack([Rr[..., 2, 1] - Rr[..., 1, 2], Rr[..., 0, 2] - Rr[..., 2, 0],
                        Rr[..., 1, 0] - Rr[..., 0, 1]], axis=-1)          # sin(th) * axis
    s = np.sqrt(np.sum(v * v, axis=-1))
    c = 0.5 * (Rr[..., 0, 0] + Rr[..., 1, 1] + Rr[..., 2, 2] - 1.0)   # cos(th)
    th = np.arctan2(s, c)
    scale = np.where(s > 1e-12, th / np.maximum(s, 1e-12), 1.0)  # th / sin(th), -> 1 at th = 0
    out = R0 @ rotvec_to_rotmat_np((v * (scale * t)[..., None]).astype(dtype))
    far = c < -0.85  # beyond ~148 degrees the skew part loses the axis: use quaternions
    if np.any(far):
        out[far] = _slerp_quat(R0[far], R1[far], t[far])
    return np.where((t == 0)[..., None, None], R0, out).astype(dtype, copy=False)


def forward_kinematics_np(rotmats: np.ndarray, offsets: np.ndarray, parents: Sequence[int],
                          root_translation: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (..., J, 3, 3) -> (global rotations (..., J, 3, 3), positions (..., J, 3)).

    Same convention as ``kinematics.forward_kinematics``: the root sits at
    ``offsets[0] + root_translation`` and ``pos[j] = pos[parent] + G[parent] @ offsets[j]``.
    A Python loop over the J joints (not frames), vectorised over all leading dims.
    """
    rotmats = np.asarray(rotmats)
    offsets = np.asarray(offsets, dtype=rotmats.dtype)
    J = rotmats.shape[-3]
    if offsets.shape != (J, 3) or len(parents) != J:
        raise ValueError(f"representations.forward_kinematics_np: rotmats {rotmats.shape}, offsets "
                         f"{offsets.shape} and {len(parents)} parents disagree on J")
    g = [None] * J
    p = [None] * J
    for j, par in enumerate(parents):
        if par < 0:
            g[j] = rotmats[..., j, :, :]
            base = np.broadcast_to(offsets[j], rotmats.shape[:-3] + (3,))
            p[j] = base + (0.0 if root_translation is None else np.asarray(root_translation))
        else:
            g[j] = g[par] @ rotmats[..., j, :, :]
            p[j] = p[par] + g[par] @ offsets[j]
    return np.stack(g, axis=-3), np.stack(p, axis=-2).astype(rotmats.dtype)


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
    return _f32(sixd_to_rotmat_np(x.reshape(*x.shape[:-1], x.shape[-1] // 6, 6)))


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
    return _f32(np.concatenate([canon.reshape(*p.shape[:-2], 3 * K), rotmat_to_sixd_np(R)], -1))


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
    R = sixd_to_rotmat_np(x[..., 3 * K:])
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
