"""Static kinematic trees: a generic `Skeleton` plus the SMPL (24) and MANO (16/21) trees.

A skeleton is static (hashable) data so it can be closed over by `jax.jit`:
joint names, `parents` (a tuple, parents[root] = -1, every parent index smaller than its
child's) and rest `offsets` (J, 3) of each joint from its parent (offsets[root] is the
root's rest position).
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class Skeleton:
    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: np.ndarray  # (J, 3) float, rest offset of each joint from its parent
    units: str = "m"  # "m" or "cm": the unit of `offsets` (and of any translation with it)

    def __post_init__(self):
        names, parents = tuple(self.names), tuple(int(p) for p in self.parents)
        offsets = np.asarray(self.offsets, dtype=np.float64)
        if len(names) != len(parents) or offsets.shape != (len(parents), 3):
            raise ValueError(
                f"Skeleton: {len(names)} names, {len(parents)} parents and offsets of shape "
                f"{offsets.shape} do not describe the same J joints (expected offsets (J, 3))")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:  # names identify joints (mirror pairs, canonical frames, BVH export): one each
            raise ValueError(f"Skeleton: duplicate joint names {dup}")
        for j, p in enumerate(parents):
            if not (p == -1 and j == 0) and not (0 <= p < j):
                raise ValueError(f"Skeleton: joint {j} ({names[j]!r}) has parent {p}; parents must "
                                 "precede their children and only joint 0 may be the root (-1)")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "offsets", offsets)

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    def scaled(self, factor: float, units: str) -> "Skeleton":
        return Skeleton(self.names, self.parents, self.offsets * factor, units)

    def to_dict(self) -> dict:
        return {"names": list(self.names), "parents": list(self.parents),
                "offsets": self.offsets.tolist(), "units": self.units}

    @classmethod
    def from_dict(cls, d: dict) -> "Skeleton":
        return cls(tuple(d["names"]), tuple(d["parents"]), np.asarray(d["offsets"]), d.get("units", "m"))

    def __eq__(self, other):
        return (isinstance(other, Skeleton) and self.names == other.names
                and self.parents == other.parents and self.units == other.units
                and np.array_equal(self.offsets, other.offsets))

    def __hash__(self):
        return hash((self.names, self.parents, self.units, self.offsets.tobytes()))


# --------------------------------------------------------------------------------------------
# SMPL: 24 joints. Order and tree of the official SMPL `kintree_table` (row 0 = parents).
SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)
SMPL_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21,
)

# MANO: 16 joints (wrist + 3 per finger), in the order of MANO's own `kintree_table`
# (the finger order is index, middle, pinky, ring, thumb: MANO's, not anatomical).
MANO_JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "index1", "index2", "index3",
    "middle1", "middle2", "middle3",
    "pinky1", "pinky2", "pinky3",
    "ring1", "ring2", "ring3",
    "thumb1", "thumb2", "thumb3",
)
MANO_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)

# The 21 hand keypoints of `body_model.mano_keypoints`: the 16 MANO joints in MANO order
# (indices 0-15), then the 5 fingertip vertices in the order thumb, index, middle, ring, pinky
# (indices 16-20; the smplx convention). MANO_KEYPOINT_PARENTS extends the tree so that each tip
# hangs off the last joint of its finger (useful for bone-length normalisation).
MANO_KEYPOINT_NAMES: tuple[str, ...] = MANO_JOINT_NAMES + (
    "thumb_tip", "index_tip", "middle_tip", "ring_tip", "pinky_tip",
)
MANO_KEYPOINT_PARENTS: tuple[int, ...] = MANO_PARENTS + (15, 3, 6, 12, 9)

# Permutation from our 21-keypoint order to the OpenPose / FreiHAND / DexYCB order
# (wrist, thumb 1-4, index 1-4, middle 1-4, ring 1-4, pinky 1-4):
# keypoints_openpose = keypoints[..., MANO_KEYPOINTS_TO_OPENPOSE, :].
MANO_KEYPOINTS_TO_OPENPOSE: tuple[int, ...] = (
    0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20,
)


def offsets_from_joints(joints, parents) -> np.ndarray:
    """Rest joint positions (J, 3) -> offsets (J, 3) from each joint's parent.

    offsets[root] is the root's rest position, as `Skeleton` and forward kinematics expect.
    """
    joints = np.asarray(joints, dtype=np.float64)
    parents = np.asarray(parents)
    offsets = joints.copy()
    offsets[1:] -= joints[parents[1:]]
    return offsets


def smpl_skeleton(offsets, units: str = "m") -> Skeleton:
    """The SMPL 24-joint tree with the given rest offsets (24, 3) (see `offsets_from_joints`)."""
    return Skeleton(SMPL_JOINT_NAMES, SMPL_PARENTS, offsets, units)

