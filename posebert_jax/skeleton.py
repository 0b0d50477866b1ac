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
