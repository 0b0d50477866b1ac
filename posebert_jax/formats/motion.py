"""What both MoCap readers (`posebert_jax.formats.bvh`, `posebert_jax.formats.asf`) return and share: the
`Motion` type, the `MocapFormatError` / `MocapWarning` they raise, length units, and the Euler
conversion of their channels (NumPy: readers run where JAX is not imported).

The readers return a static skeleton (names, parents, rest offsets) and per-frame local
rotations such that

    np_rotations.forward_kinematics(motion.rotmats, skeleton.offsets, skeleton.parents,
                                    motion.root_translation)

(pos_j = pos_parent + G_parent @ offset_j, G_j = G_parent @ R_j, root at
offsets[0] + root_translation) reproduces the joint positions the file describes.

Conventions (the same for both formats)
---------------------------------------
* Root: ``skeleton.offsets[0]`` is always zero and ``motion.root_translation`` is the root's
  absolute position per frame. For BVH that is the root's position channels (the channels
  replace the root OFFSET, as every BVH reader does; an axis without a channel keeps the
  OFFSET value, so a rotation-only root sits at its OFFSET). For AMC it is the root's TX TY TZ
  values (an axis without a channel keeps the ASF ``position``).
* End Sites (BVH) / ends of leaf bones (ASF) are dropped by default: they carry no rotation of
  their own. ``include_end_sites=True`` keeps them as leaf joints (identity rotation) named
  ``<parent>_end`` (``_end1``, ``_end2``... if a joint has several).
* Units are kept (``skeleton.units``: "m", "cm", "mm", "inches", "inches/0.45"...). For BVH,
  pass ``units=`` if you know them; otherwise `guess_units` looks at the rest-pose extent
  (< 10 -> "m", < 1000 -> "cm", else "mm"; LAFAN1, MocapBank and Mixamo clips are cm).
  ``to_metres=True`` scales offsets and root translation to metres and sets units "m".
* Rotations: every joint's own channel order is honoured (BVH ``Zrotation Xrotation
  Yrotation`` -> R = Rz Rx Ry, intrinsic). Joints with 1 or 2 rotation channels are fine;
  joints without rotation channels get the identity.
* Frame rate: BVH ``Frame Time`` is printed rounded, so ``1 / frame_time`` is snapped to the
  nearest integer when that integer's frame time matches the printed value to its last digit
  (0.033333 -> 30.0, 0.0416667 -> 24.0); otherwise it is kept as is (29.97...). AMC files do not
  store a rate: pass ``fps`` (CMU captures are 120).

Numeric blocks are parsed in bulk (`np.loadtxt` for BVH, one conversion per bone for AMC) and
all maths is vectorised over frames. Malformed files raise `MocapFormatError` (a ValueError)
naming the file, the line and the problem; recoverable oddities emit `MocapWarning`."""
from __future__ import annotations

import dataclasses
import os

import numpy as np

from posebert_jax.maths.np_rotations import euler_to_rotmat, rest_positions
from posebert_jax.maths.skeleton import Skeleton

__all__ = ["Motion", "MocapFormatError", "MocapWarning", "guess_units", "units_to_metres",
           "euler_rotmats", "to_metres_if", "is_float"]


class MocapFormatError(ValueError):
    """A BVH/ASF/AMC file that cannot be read; the message names the file and the line."""

    def __init__(self, path, problem: str, line: int | None = None):
        where = f"{os.fspath(path)}" + (f", line {line}" if line is not None else "")
        super().__init__(f"{where}: {problem}")
        self.path, self.line, self.problem = os.fspath(path), line, problem


class MocapWarning(UserWarning):
    """Something in a MoCap file was odd but loading went on (e.g. a stretching joint)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Motion:
    """A clip on a static skeleton.

    rotmats: (N, J, 3, 3) float32 local joint rotations (column-vector convention).
    root_translation: (N, 3) float32 absolute root position, in the skeleton's units.
    fps: frames per second.
    """
    rotmats: np.ndarray
    root_translation: np.ndarray
    fps: float

    def __post_init__(self):
        R = np.asarray(self.rotmats, dtype=np.float32)
        t = np.asarray(self.root_translation, dtype=np.float32)
        if R.ndim != 4 or R.shape[-2:] != (3, 3) or t.shape != (R.shape[0], 3):
            raise ValueError(f"Motion: rotmats must be (N, J, 3, 3) and root_translation (N, 3), "
                             f"got {R.shape} and {t.shape}")
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"Motion: fps must be a positive number, got {self.fps}")
        object.__setattr__(self, "rotmats", R)
        object.__setattr__(self, "root_translation", t)
        object.__setattr__(self, "fps", float(self.fps))

    @property
    def num_frames(self) -> int:
        return self.rotmats.shape[0]

    @property
    def num_joints(self) -> int:
        return self.rotmats.shape[1]


# ----------------------------------------------------------------------------------- units

_METRES_PER_UNIT = {"m": 1.0, "metre": 1.0, "meter": 1.0, "metres": 1.0, "meters": 1.0,
                    "cm": 0.01, "mm": 0.001, "dm": 0.1, "in": 0.0254, "inch": 0.0254,
                    "inches": 0.0254, "ft": 0.3048, "feet": 0.3048}


def units_to_metres(units: str) -> float:
    """Metres per unit for "m", "cm", "mm", "inches", "ft"... or "<unit>/<number>".

    "<unit>/<k>" means 1 file unit = (1/k) <unit>: the Acclaim convention, where ASF
    ``:units length 0.45`` (CMU) reports "inches/0.45", i.e. (1/0.45) * 0.0254 m per unit.
    """
    u = str(units).strip().lower()
    base, _, div = u.partition("/")
    if base not in _METRES_PER_UNIT:
        raise ValueError(f"unknown length unit {units!r} (known: {sorted(_METRES_PER_UNIT)}, "
                         "optionally '/<number>')")
    factor = _METRES_PER_UNIT[base]
    if div:
        try:
            k = float(div)
        except ValueError:
            raise ValueError(f"unknown length unit {units!r}: {div!r} is not a number") from None
        if not (np.isfinite(k) and k > 0):
            raise ValueError(f"unknown length unit {units!r}: divisor must be > 0")
        factor /= k
    return factor



def guess_units(offsets: np.ndarray, parents) -> str:
    """Guess "m" / "cm" / "mm" from the largest extent of the rest pose (a human is ~1.7 m).

    < 10 -> "m", < 1000 -> "cm", otherwise "mm". Pass the units explicitly when known:
    an inch-based skeleton (~67) reads as "cm" here.
    """
    pos = rest_positions(offsets, parents)
    extent = float(np.max(pos.max(0) - pos.min(0))) if len(pos) else 0.0
    if extent < 10.0:
        return "m"
    return "cm" if extent < 1000.0 else "mm"


def is_float(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def euler_rotmats(angles: np.ndarray, order: str, degrees: bool) -> np.ndarray:
    """Channel angles (..., k) -> rotations (..., 3, 3) float32 (`np_rotations.euler_to_rotmat`,
    computed in float64 and rounded once)."""
    return euler_to_rotmat(np.asarray(angles, np.float64), order, degrees=degrees).astype(np.float32)


def to_metres_if(skel: Skeleton, motion: Motion, to_metres: bool):
    """(skeleton, motion) scaled to metres when ``to_metres`` (units "m"), else unchanged."""
    if not to_metres or skel.units == "m":
        return skel, motion
    f = units_to_metres(skel.units)
    return (skel.scaled(f, "m"),
            Motion(motion.rotmats, motion.root_translation.astype(np.float64) * f, motion.fps))
