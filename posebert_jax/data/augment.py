"""Random augmentations that keep motion valid: yaw, left-right mirroring, time-warp, reversal,
and placement in front of the camera. Pure vectorised NumPy (no per-frame loops).

Why: our real MoCap is minutes, not AMASS's 40+ hours, and a PoseBERT trained on one LAFAN1 clip
memorises it. Every augmentation below produces another physically valid
motion of the same skeleton, so they multiply the data at no labelling cost; they are on by
default.

Motion convention (the store's): local rotations ``rotmats`` (..., T, J, 3, 3), root translation
``root`` (..., T, 3) in metres, and forward kinematics puts the root joint at
``offsets[0] + root`` (``np_rotations.forward_kinematics``). Transforms that move the body
as a whole (yaw, mirror, camera placement) therefore act on the root *joint position*
``offsets[0] + root`` and change the root's rotation only; all other local rotations are
untouched (yaw, camera) or reflected (mirror).

Mirroring, and when it is valid
-------------------------------
Reflect the world across a vertical plane, ``M_w = diag`` with -1 on a horizontal axis, and swap
left and right joints (permutation ``s``). If the skeleton is symmetric in its rest frame, i.e.
there is a reflection ``M_r`` (-1 on one axis) with ``M_r @ offsets[j] == offsets[s(j)]`` for
every non-root joint, and ``s`` maps the tree onto itself (``parents[s(j)] == s(parents[j])``),
then the motion with

    R'_j = M_r R_s(j) M_r          (non-root joints)
    R'_0 = M_w R_0 M_r             (root: world reflection on the left, rest on the right)
    offsets[0] + root' = M_w (offsets[0] + root)

has FK positions ``p'_j = M_w p_s(j)`` (the mirror image) and every R' is a proper rotation.
For a T-pose skeleton with Y up and X lateral (SMPL) ``M_r = M_w = diag(-1, 1, 1)``; LAFAN1's rest
bones point along local X with Z lateral, so there ``M_r = diag(1, 1, -1)`` (found automatically
by `MirrorSpec.from_skeleton`). A skeleton that is only approximately symmetric gives an
approximately mirrored motion (error bounded by its asymmetry, checked against a tolerance);
one with no left/right pairs (a single hand) cannot be mirrored and the pipeline disables it.
Mirroring twice is the identity.
"""
from __future__ import annotations

import dataclasses
import re
from typing import Sequence

import numpy as np

from posebert_jax.maths.np_rotations import axis_angle_rotmat
from posebert_jax.config.sections import AXES, AugmentConfig, DEFAULT_FOCAL, DEFAULT_IMAGE_SIZE

__all__ = [ "mirror_pairs", "MirrorSpec", "mirror", "yaw_rotate",
           "warp_indices", "time_reverse", "camera_rotation", "place_in_camera",
           "random_camera_placement", "rigid_transform"]

# ============================================================================================
# rigid motion of the whole body

def rigid_transform(rotmats: np.ndarray, root: np.ndarray, root_offset: np.ndarray,
                    Q: np.ndarray, d: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Apply x -> Q x + d to the whole motion: R_0 -> Q R_0, root joint p -> Q p + d.

    rotmats (..., T, J, 3, 3), root (..., T, 3), Q (..., 3, 3) (one per window), d (..., 3).
    Returns new arrays; only joint 0 changes among the rotations.
    """
    rotmats = np.array(rotmats, dtype=np.float32)
    Q = np.asarray(Q, np.float32)
    off = np.asarray(root_offset, np.float32)
    rotmats[..., 0, :, :] = Q[..., None, :, :] @ rotmats[..., 0, :, :]
    p = np.asarray(root, np.float32) + off
    p = np.einsum("...ab,...tb->...ta", Q, p) + np.asarray(d, np.float32)[..., None, :]
    return rotmats, (p - off).astype(np.float32)


def yaw_rotate(rotmats: np.ndarray, root: np.ndarray, root_offset: np.ndarray, angle,
               up_axis: str = "y") -> tuple[np.ndarray, np.ndarray]:
    """Rotate a window (..., T, J, 3, 3) / (..., T, 3) by ``angle`` (...) rad about the vertical
    axis through its first frame's root joint (so the window stays where it was)."""
    up = AXES[up_axis]
    Q = axis_angle_rotmat(np.asarray(angle, np.float32), up)
    pivot = np.asarray(root, np.float32)[..., 0, :] + np.asarray(root_offset, np.float32)
    pivot = pivot.copy()
    pivot[..., up] = 0.0  # a vertical axis: only the horizontal position of the pivot matters
    d = pivot - np.einsum("...ab,...b->...a", Q, pivot)
    return rigid_transform(rotmats, root, root_offset, Q, d)


# ============================================================================================
# mirroring

def _both(pat: str, a: str, b: str) -> list[tuple[str, str]]:
    """The rule replacing `a` by `b` where `pat` (with {} for the side marker) matches, both ways."""
    return [(pat.format(a), b), (pat.format(b), a)]


_PAIR_RULES = (  # (regex, replacement), tried in order; the first existing counterpart wins
    _both("{}", "Left", "Right") + _both("{}", "left", "right") + _both("{}", "LEFT", "RIGHT")
    + _both(r"^{}(?=[A-Z_.\-])", "L", "R")                  # LHipJoint, L_Arm
    + _both(r"^{}(?=[a-z])", "l", "r")                       # CMU ASF: lhumerus
    + _both(r"(?<=[_.\-:]){}(?=[A-Z_.\-]|$)", "L", "R")      # Bip01_L_Arm, arm.L, rig:LArm
    + _both(r"(?<=[_.\-:]){}(?=[_.\-]|$)", "l", "r")         # arm_l, arm.l
    + _both(r"(?<=[a-z]){}$", "L", "R")                      # ArmL
)


def _swap_candidates(name: str) -> list[str]:
    out = []
    for pat, rep in _PAIR_RULES:
        c = re.sub(pat, rep, name, count=1)
        if c != name:
            out.append(c)
    return out


def mirror_pairs(names: Sequence[str]) -> np.ndarray:
    """Left/right permutation (J,) from joint names: perm[j] = the counterpart of j (or j).

    Recognises ``Left``/``Right`` anywhere (LAFAN1, Mixamo ``mixamorig:LeftArm``), ``left_``/
    ``right_`` (SMPL), an ``L``/``R`` or ``l``/``r`` prefix (``LHipJoint``, CMU ``lhumerus``), and
    ``_L``/``_R``, ``.l``/``.r`` style markers. A pair is only made when the counterpart name exists,
    so ``lowerback`` stays unpaired. The result is an involution (perm[perm] == identity).
    """
    names = list(names)
    where = {n: i for i, n in enumerate(names)}
    perm = np.arange(len(names))
    for i, n in enumerate(names):
        for c in _swap_candidates(n):
            j = where.get(c)
            if j is not None and j != i:
                perm[i] = j
                break
    bad = [names[i] for i in range(len(names)) if perm[perm[i]] != i]
    if bad:
        raise ValueError(f"mirror_pairs: inconsistent left/right pairing for joints {bad}")
    return perm


@dataclasses.dataclass(frozen=True, eq=False)
class MirrorSpec:
    """What mirroring a skeleton's motion needs (see the module docstring).

    perm (J,) left/right permutation; world_sign / rest_sign (3,) the diagonals of M_w and M_r;
    root_offset (3,) = offsets[0]; asymmetry: max |M_r o_j - o_s(j)| over the bones (metres).
    """
    perm: np.ndarray
    world_sign: np.ndarray
    rest_sign: np.ndarray
    root_offset: np.ndarray
    asymmetry: float = 0.0

    @classmethod
    def from_skeleton(cls, names: Sequence[str], parents: Sequence[int], offsets: np.ndarray, *,
                      up_axis: str = "y", lateral_axis: str | None = None,
                      tolerance: float = 0.05) -> "MirrorSpec":
        """Find pairs from names and the rest reflection axis from the offsets.

        lateral_axis: the world axis flipped (default: the first horizontal axis, x for Y-up and
        Z-up). The rest axis is the coordinate axis whose reflection best maps every bone onto its
        counterpart. Raises ValueError when no left/right pairs exist, the pairing is not a tree
        automorphism, or the rest asymmetry exceeds ``tolerance`` x the mean bone length.
        """
        offsets = np.asarray(offsets, np.float64)
        parents = [int(p) for p in parents]
        perm = mirror_pairs(names)
        if np.all(perm == np.arange(len(perm))):
            raise ValueError("MirrorSpec: no left/right joint pairs found in the joint names "
                             f"{list(names)[:8]}...; this skeleton cannot be mirrored")
        for j, p in enumerate(parents):
            if p >= 0 and parents[perm[j]] != perm[p]:
                raise ValueError(f"MirrorSpec: left/right pairing does not preserve the tree "
                                 f"(joint {names[j]!r} -> {names[perm[j]]!r}, parents differ)")
        up = AXES[up_axis]
        lat = AXES[lateral_axis] if lateral_axis is not None else [a for a in range(3) if a != up][0]
        if lat == up:
            raise ValueError("MirrorSpec: the lateral axis must be horizontal (not the up axis)")
        world = np.ones(3)
        world[lat] = -1.0
        bones = offsets[1:]
        target = offsets[perm][1:]
        res = []
        for a in range(3):
            s = np.ones(3)
            s[a] = -1.0
            res.append(np.abs(bones * s - target).max())
        a = int(np.argmin(res))
        rest = np.ones(3)
        rest[a] = -1.0
        scale = float(np.mean(np.linalg.norm(bones, axis=-1))) or 1.0
        if res[a] > tolerance * scale:
            raise ValueError(f"MirrorSpec: the skeleton is not left/right symmetric (best rest "
                             f"reflection axis {'xyz'[a]} leaves {res[a]:.4g} of offset mismatch, "
                             f"> {tolerance} x mean bone {scale:.4g}); mirroring would distort it")
        return cls(perm, world.astype(np.float32), rest.astype(np.float32),
                   offsets[0].astype(np.float32), float(res[a]))


def mirror(rotmats: np.ndarray, root: np.ndarray, spec: MirrorSpec) -> tuple[np.ndarray, np.ndarray]:
    """Left-right mirror image of a motion (..., T, J, 3, 3) / (..., T, 3) (new arrays).

    Joints are swapped by ``spec.perm`` and rotations reflected: M_r R M_r (non-root) and
    M_w R M_r (root); the root joint position is reflected by M_w. Diagonal reflections make this
    an element-wise sign flip, so it costs one gather and one multiply.
    """
    rotmats = np.asarray(rotmats)
    out = rotmats[..., spec.perm, :, :] * (spec.rest_sign[:, None] * spec.rest_sign[None, :])
    out[..., 0, :, :] = rotmats[..., spec.perm[0], :, :] * (spec.world_sign[:, None]
                                                              * spec.rest_sign[None, :])
    p = (np.asarray(root) + spec.root_offset) * spec.world_sign
    return out.astype(np.float32, copy=False), (p - spec.root_offset).astype(np.float32)


# ============================================================================================
# time

def warp_indices(T: int, speed: float, start: float, N: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source frames and weights for ``T`` frames at times ``start + speed * t`` of an N-frame
    window (times clipped to [0, N - 1]): (i0 (T,) int64, i1 (T,) int64, w (T,) float32), frame t
    = slerp(src[i0], src[i1], w)."""
    times = np.clip(start + speed * np.arange(T, dtype=np.float64), 0.0, N - 1)
    i0 = np.floor(times).astype(np.int64)
    i1 = np.minimum(i0 + 1, N - 1)
    return i0, i1, (times - i0).astype(np.float32)


def time_reverse(x: np.ndarray, num_valid: int | None = None) -> np.ndarray:
    """Play a window backwards along axis 0. With ``num_valid`` < len only the first num_valid
    (real) frames are reversed and the padding after them repeats the new last real frame."""
    x = np.asarray(x)
    n = x.shape[0] if num_valid is None else int(num_valid)
    idx = np.clip(n - 1 - np.arange(x.shape[0]), 0, None)
    return x[idx]


# ============================================================================================
# camera placement (camera-centric variant)

def camera_rotation(up_axis: str = "y") -> np.ndarray:
    """World -> camera rotation C (3, 3): world up goes to camera -y (image up, y is down), the
    first horizontal world axis to camera x, and camera z (forward) is horizontal."""
    up = AXES[up_axis]
    h = [a for a in range(3) if a != up]
    C = np.zeros((3, 3), np.float32)
    C[0, h[0]] = 1.0
    C[1, up] = -1.0
    C[2] = np.cross(C[0], C[1])  # right-handed: z = x cross y
    return C


def place_in_camera(rotmats, root, root_offset, *, depth, image_xy=(0.0, 0.0),
                    up_axis: str = "y", focal: float = DEFAULT_FOCAL,
                    image_size=DEFAULT_IMAGE_SIZE, min_depth: float = 0.5):
    """Move world-frame windows (..., T, J, 3, 3) / (..., T, 3) into the camera frame (x right,
    y down, z forward) so that each window's first-frame root joint is at ``depth`` (...) and
    projects to ``image_xy`` (..., 2) (normalised, see representations.project_to_2d); a window
    whose root later comes closer than ``min_depth`` is pushed back along z.
    Returns (rotmats, root) in camera coordinates."""
    C = camera_rotation(up_axis)
    off = np.asarray(root_offset, np.float32)
    root = np.asarray(root, np.float32)
    pc = (root + off) @ C.T                                   # (..., T, 3) root joint, camera axes
    depth = np.asarray(depth, np.float32)
    xy = np.broadcast_to(np.asarray(image_xy, np.float32), depth.shape + (2,))
    scale = depth * (0.5 * max(image_size) / focal)
    want = np.concatenate([xy * scale[..., None], depth[..., None]], -1)
    d = want - pc[..., 0, :]
    push = np.maximum(0.0, min_depth - (pc[..., 2] + d[..., 2:3]).min(-1))
    d[..., 2] += push
    Q = np.broadcast_to(C, d.shape[:-1] + (3, 3))
    return rigid_transform(rotmats, root, root_offset, Q, d)


def random_camera_placement(rng: np.random.Generator, rotmats, root, root_offset,
                            cfg: AugmentConfig, *, up_axis: str = "y", focal: float = DEFAULT_FOCAL,
                            image_size=DEFAULT_IMAGE_SIZE):
    """`place_in_camera` at a random depth ~ U[depth_min, depth_max] and image point
    ~ U[-image_extent, image_extent]^2 (or the middle of those ranges if not cfg.random_placement)."""
    lead = np.shape(root)[:-2]  # one placement per window
    if cfg.random_placement:
        depth = rng.uniform(cfg.depth_min, cfg.depth_max, size=lead)
        xy = rng.uniform(-cfg.image_extent, cfg.image_extent, size=lead + (2,))
    else:
        depth = np.full(lead, 0.5 * (cfg.depth_min + cfg.depth_max))
        xy = np.zeros(lead + (2,))
    return place_in_camera(rotmats, root, root_offset, depth=depth, image_xy=xy, up_axis=up_axis,
                           focal=focal, image_size=image_size, min_depth=cfg.min_depth)
