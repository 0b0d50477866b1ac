"""Motion-capture loaders: BVH and Acclaim ASF/AMC -> (`Skeleton`, `Motion`).

Both loaders return a static skeleton (names, parents, rest offsets) and per-frame local
rotations such that

    forward_kinematics(motion.rotmats, skeleton.offsets, skeleton.parents,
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
naming the file, the line and the problem; recoverable oddities emit `MocapWarning`.
"""
from __future__ import annotations

import dataclasses
import io
import os
import re
import warnings

import numpy as np

from posebert_jax.rotations import euler_to_rotmat
from posebert_jax.skeleton import Skeleton

__all__ = [
    "Motion", "MocapFormatError", "MocapWarning", "load_bvh", "load_asf_amc",
    "guess_units", "units_to_metres", "rest_positions",
]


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


def rest_positions(offsets: np.ndarray, parents) -> np.ndarray:
    """Joint positions (J, 3) of the rest pose (all rotations identity): cumulative offsets."""
    offsets = np.asarray(offsets, dtype=np.float64)
    pos = np.zeros_like(offsets)
    for j, p in enumerate(parents):  # over joints, once per file: not per frame
        pos[j] = offsets[j] + (pos[p] if p >= 0 else 0.0)
    return pos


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


def _fps_from_frame_time(text: str) -> float:
    """1 / frame_time, snapped to an integer rate when the printed value is that rate rounded."""
    ft = float(text)
    fps = 1.0 / ft
    r = round(fps)
    m = re.fullmatch(r"[+]?\d*\.(\d+)", text.strip())
    if r >= 1 and m:
        ulp = 10.0 ** -len(m.group(1))
        if abs(1.0 / r - ft) <= 1.01 * ulp:  # equal up to the last printed digit (+-1)
            return float(r)
    return fps


# ------------------------------------------------------------------------------------- BVH

_AXES = "XYZ"


@dataclasses.dataclass
class _BvhNode:
    name: str
    parent: int  # index into the node list, -1 for the root
    line: int
    end_site: bool = False
    offset: np.ndarray | None = None
    channels: tuple[str, ...] = ()  # normalised: "Xposition", "Zrotation", ...
    first_column: int = 0


def _normalise_channel(tok: str) -> str | None:
    t = tok.lower()
    if len(t) == 9 and t[0] in "xyz" and t[1:] == "position":
        return t[0].upper() + "position"
    if len(t) == 9 and t[0] in "xyz" and t[1:] == "rotation":
        return t[0].upper() + "rotation"
    return None


def _bvh_tokens(lines: list[str], start: int, stop: int):
    """(token, 1-based line) pairs for lines[start:stop], braces split off as their own tokens."""
    out = []
    for i in range(start, stop):
        for tok in lines[i].replace("{", " { ").replace("}", " } ").split():
            out.append((tok, i + 1))
    return out


def _parse_bvh_hierarchy(path, lines: list[str], stop: int) -> list[_BvhNode]:
    toks = _bvh_tokens(lines, 0, stop)
    if not toks:
        raise MocapFormatError(path, "empty file (no HIERARCHY)")
    if toks[0][0].upper() != "HIERARCHY":
        raise MocapFormatError(path, f"expected 'HIERARCHY', found {toks[0][0]!r}", toks[0][1])
    nodes: list[_BvhNode] = []
    stack: list[int] = []  # open braces: node indices
    pending: int | None = None  # node declared, waiting for its "{"
    i, n = 1, len(toks)

    def need(k: int, what: str, line: int):
        if i + k > n:
            raise MocapFormatError(path, f"file ends inside {what} (truncated?)", line)

    while i < n:
        tok, line = toks[i]
        key = tok.upper()
        if key in ("ROOT", "JOINT", "END"):
            if pending is not None:
                raise MocapFormatError(path, f"expected '{{' after {nodes[pending].name!r}", line)
            if key == "ROOT" and (nodes or stack):
                raise MocapFormatError(path, "a second ROOT (several skeletons per file are not "
                                       "supported)", line)
            if key != "ROOT" and not stack:
                raise MocapFormatError(path, f"{tok} outside any joint's braces", line)
            if key == "END" and stack and nodes[stack[-1]].end_site:
                raise MocapFormatError(path, "End Site inside an End Site", line)
            j = i + 1
            name_toks = []
            while j < n and toks[j][1] == line and toks[j][0] not in "{}":
                name_toks.append(toks[j][0])
                j += 1
            if key == "END":
                if not name_toks or name_toks[0].upper() != "SITE":
                    raise MocapFormatError(path, f"expected 'End Site', found 'End "
                                           f"{' '.join(name_toks)}'", line)
                name = ""
            else:
                if not name_toks:
                    raise MocapFormatError(path, f"{tok} without a name", line)
                name = " ".join(name_toks)
            nodes.append(_BvhNode(name, stack[-1] if stack else -1, line, end_site=key == "END"))
            pending = len(nodes) - 1
            i = j
        elif tok == "{":
            if pending is None:
                raise MocapFormatError(path, "unexpected '{'", line)
            stack.append(pending)
            pending = None
            i += 1
        elif tok == "}":
            if not stack:
                raise MocapFormatError(path, "unbalanced '}'", line)
            node = nodes[stack.pop()]
            if node.offset is None:
                raise MocapFormatError(path, f"joint {node.name or 'End Site'!r} (line "
                                       f"{node.line}) has no OFFSET", line)
            i += 1
        elif key == "OFFSET":
            if not stack or pending is not None:
                raise MocapFormatError(path, "OFFSET outside a joint's braces", line)
            need(4, "OFFSET", line)
            try:
                off = np.array([float(t) for t, _ in toks[i + 1:i + 4]])
            except ValueError:
                raise MocapFormatError(path, "OFFSET needs 3 numbers, got "
                                       f"{' '.join(t for t, _ in toks[i + 1:i + 4])!r}", line) from None
            if not np.isfinite(off).all():
                raise MocapFormatError(path, "OFFSET holds NaN/inf", line)
            nodes[stack[-1]].offset = off
            i += 4
        elif key == "CHANNELS":
            if not stack or pending is not None:
                raise MocapFormatError(path, "CHANNELS outside a joint's braces", line)
            node = nodes[stack[-1]]
            if node.end_site:
                raise MocapFormatError(path, "an End Site cannot have CHANNELS", line)
            need(2, "CHANNELS", line)
            try:
                k = int(toks[i + 1][0])
            except ValueError:
                raise MocapFormatError(path, f"CHANNELS count {toks[i + 1][0]!r} is not an "
                                       "integer", line) from None
            if k < 0:
                raise MocapFormatError(path, f"CHANNELS count {k} < 0", line)
            need(2 + k, "CHANNELS", line)
            chans = []
            for t, ln in toks[i + 2:i + 2 + k]:
                c = _normalise_channel(t)
                if c is None:
                    raise MocapFormatError(path, f"unknown channel name {t!r} in joint "
                                           f"{node.name!r} (CHANNELS {k} declared; expected "
                                           "Xposition..Zposition / Xrotation..Zrotation)", ln)
                chans.append(c)
            if len(set(chans)) != len(chans):
                raise MocapFormatError(path, f"joint {node.name!r} repeats a channel: {chans}", line)
            node.channels = tuple(chans)
            i += 2 + k
        else:
            raise MocapFormatError(path, f"unexpected {tok!r} in HIERARCHY", line)
    if pending is not None or stack:
        raise MocapFormatError(path, "file ends inside the HIERARCHY (unclosed '{'; truncated?)",
                               toks[-1][1])
    if not nodes:
        raise MocapFormatError(path, "HIERARCHY holds no ROOT")
    col = 0
    for node in nodes:
        node.first_column = col
        col += len(node.channels)
    return nodes


def _read_motion_block(path, lines: list[str], first: int, num_frames: int, width: int):
    """Parse lines[first:] into (num_frames, width) float64 in bulk; precise errors if bad."""
    block = "\n".join(lines[first:])
    data = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "empty input" warning: handled below
            data = np.loadtxt(io.StringIO(block), dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        pass
    if data is None or (data.size and data.shape[1] != width) or (data.size == 0 and width > 0
                                                                  and block.strip()):
        # Slow path, only to name the first bad line.
        k = 0
        nonblank = [i for i in range(first, len(lines)) if lines[i].strip()]
        for idx, i in enumerate(nonblank):
            toks = lines[i].split()
            last = idx == len(nonblank) - 1
            if len(toks) != width:
                hint = " (file truncated?)" if last and len(toks) < width else ""
                raise MocapFormatError(path, f"frame {k} has {len(toks)} values, expected "
                                       f"{width} (the CHANNELS of the HIERARCHY){hint}", i + 1)
            try:
                np.array(toks, dtype=np.float64)
            except ValueError:
                bad = next(t for t in toks if not _is_float(t))
                raise MocapFormatError(path, f"frame {k} holds a non-number {bad!r}", i + 1) from None
            k += 1
        raise MocapFormatError(path, "could not parse the MOTION block", first + 1)  # pragma: no cover
    if width == 0:
        data = np.zeros((num_frames, 0))
    if data.shape[0] < num_frames:
        raise MocapFormatError(path, f"declares Frames: {num_frames} but holds only "
                               f"{data.shape[0]} frames (truncated?)", len(lines))
    if data.shape[0] > num_frames:
        warnings.warn(f"{os.fspath(path)}: declares Frames: {num_frames} but holds "
                      f"{data.shape[0]} frames; keeping the first {num_frames}", MocapWarning,
                      stacklevel=3)
        data = data[:num_frames]
    finite = np.isfinite(data).all(axis=1)
    if not finite.all():
        k = int(np.argmin(finite))
        nonblank = [i for i in range(first, len(lines)) if lines[i].strip()]
        raise MocapFormatError(path, f"frame {k} holds NaN/inf values", nonblank[k] + 1)
    return data


def _is_float(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def _end_site_names(nodes) -> dict[int, str]:
    """Node index -> "<parent>_end" (or "_end1", "_end2"... when a joint has several)."""
    names, count, seen = {}, {}, {}
    for nd in nodes:
        if nd.end_site:
            count[nd.parent] = count.get(nd.parent, 0) + 1
    for i, nd in enumerate(nodes):
        if nd.end_site:
            p = nd.parent
            seen[p] = seen.get(p, 0) + 1
            suffix = "_end" if count[p] == 1 else f"_end{seen[p]}"
            names[i] = nodes[p].name + suffix
    return names


_EULER_CHUNK = 16384  # rows per euler_to_rotmat call: one shape, so eager JAX compiles once


def _euler(angles: np.ndarray, order: str, degrees: bool) -> np.ndarray:
    """rotations.euler_to_rotmat on (..., k) angles -> (..., 3, 3) float32 numpy.

    Rows go through in fixed-size zero-padded chunks: eager JAX compiles every op per input
    shape (~0.3 s), which would otherwise be paid again for every clip length.
    """
    a = np.asarray(angles, dtype=np.float32)
    flat = a.reshape(-1, a.shape[-1])
    n = len(flat)
    flat = np.concatenate([flat, np.zeros(((-n) % _EULER_CHUNK, flat.shape[1]), np.float32)])
    out = [np.asarray(euler_to_rotmat(c, order, degrees=degrees), dtype=np.float32)
           for c in flat.reshape(-1, _EULER_CHUNK, flat.shape[1])]
    return np.concatenate(out)[:n].reshape(a.shape[:-1] + (3, 3))


def _euler_groups(angles_by_joint: dict[int, tuple[str, np.ndarray]], num_frames: int,
                  num_joints: int, degrees: bool) -> np.ndarray:
    """Local rotations (N, J, 3, 3): one batched euler_to_rotmat call per distinct order.

    angles_by_joint: joint -> (order, angles (N, len(order))). Other joints get identity.
    """
    R = np.broadcast_to(np.eye(3, dtype=np.float32), (num_frames, num_joints, 3, 3)).copy()
    groups: dict[str, list[int]] = {}
    for j, (order, _) in angles_by_joint.items():
        groups.setdefault(order, []).append(j)
    for order, joints in groups.items():
        ang = np.stack([angles_by_joint[j][1] for j in joints], axis=1)  # (N, Jg, k)
        R[:, joints] = _euler(ang, order, degrees)
    return R


def load_bvh(path, *, to_metres: bool = False, units: str | None = None,
             include_end_sites: bool = False, position_channels: str = "mean"):
    """Read a BVH file -> (Skeleton, Motion). See the module docstring for the conventions.

    Args:
      path: the .bvh file.
      to_metres: scale offsets and root translation to metres (skeleton.units = "m").
      units: the file's length unit ("cm", "m", "mm", "inches"...); None guesses it from the
        rest-pose extent (`guess_units`).
      include_end_sites: keep End Sites as leaf joints (identity rotation) named "<parent>_end".
      position_channels: what a NON-root joint with position channels (e.g. Blender/Mixamo
        files with 6 channels on every joint) uses as its static offset, since a skeleton's
        offsets cannot change per frame:
        "mean" (default) the per-axis mean of its channel values over the clip (the offset that
        minimises the squared position error of that joint; exact when the channels are
        constant, as they are in rigs without stretching) -- a MocapWarning reports a joint
        whose channels vary by more than 1e-4 x the skeleton size;
        "first" the first frame's values; "offset" ignore the channels, keep the rest OFFSET.
        Axes without a channel keep the OFFSET value.

    Returns:
      skeleton: names (J,), parents (J,), offsets (J, 3) with offsets[0] = 0, units.
      motion: rotmats (N, J, 3, 3) float32, root_translation (N, 3) = absolute root position,
        fps.
    """
    if position_channels not in ("mean", "first", "offset"):
        raise ValueError(f"load_bvh: position_channels must be 'mean', 'first' or 'offset', "
                         f"got {position_channels!r}")
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as f:
            text = f.read()
    except OSError as e:
        raise MocapFormatError(path, f"cannot read file: {e.strerror or e}") from None
    lines = text.splitlines()

    motion_line = next((i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION"), None)
    if motion_line is None:
        raise MocapFormatError(path, "no MOTION section (truncated or not a BVH file?)")
    nodes = _parse_bvh_hierarchy(path, lines, motion_line)

    # "Frames: N" and "Frame Time: t" follow MOTION (blank lines tolerated).
    hdr = [i for i in range(motion_line + 1, len(lines)) if lines[i].strip()][:2]
    m_frames = re.fullmatch(r"\s*frames\s*:\s*(\S+)\s*", lines[hdr[0]], re.I) if hdr else None
    if m_frames is None:
        raise MocapFormatError(path, "expected 'Frames: <count>' after MOTION",
                               hdr[0] + 1 if hdr else motion_line + 1)
    try:
        num_frames = int(m_frames.group(1))
    except ValueError:
        raise MocapFormatError(path, f"Frames count {m_frames.group(1)!r} is not an integer",
                               hdr[0] + 1) from None
    if num_frames <= 0:
        raise MocapFormatError(path, f"Frames: {num_frames} (no motion)", hdr[0] + 1)
    m_time = re.fullmatch(r"\s*frame\s*time\s*:\s*(\S+)\s*", lines[hdr[1]], re.I) \
        if len(hdr) > 1 else None
    if m_time is None:
        raise MocapFormatError(path, "expected 'Frame Time: <seconds>' after 'Frames:'",
                               hdr[1] + 1 if len(hdr) > 1 else hdr[0] + 1)
    try:
        frame_time = float(m_time.group(1))
    except ValueError:
        raise MocapFormatError(path, f"Frame Time {m_time.group(1)!r} is not a number",
                               hdr[1] + 1) from None
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise MocapFormatError(path, f"Frame Time must be > 0, got {m_time.group(1)}", hdr[1] + 1)
    fps = _fps_from_frame_time(m_time.group(1))

    width = sum(len(nd.channels) for nd in nodes)
    data = _read_motion_block(path, lines, hdr[1] + 1, num_frames, width)  # (N, width)

    # Joint list: the file's (depth-first) order, End Sites optional. Parents precede children.
    keep = [i for i, nd in enumerate(nodes) if include_end_sites or not nd.end_site]
    new_index = {old: new for new, old in enumerate(keep)}
    end_names = _end_site_names(nodes)
    names = tuple(end_names.get(i, nodes[i].name) for i in keep)
    parents = tuple(-1 if nodes[i].parent < 0 else new_index[nodes[i].parent] for i in keep)
    offsets = np.stack([nodes[i].offset for i in keep]).astype(np.float64)

    # Translations: the channels replace the OFFSET per axis (root: absolute position).
    root_translation = offsets[0][None].repeat(num_frames, 0)
    offsets[0] = 0.0
    scale = float(np.max(np.ptp(rest_positions(offsets, parents), axis=0))) if len(keep) > 1 else 1.0
    angles_by_joint: dict[int, tuple[str, np.ndarray]] = {}
    for j, i in enumerate(keep):
        nd = nodes[i]
        pos_cols = {c[0]: nd.first_column + k for k, c in enumerate(nd.channels) if c[1:] == "position"}
        rot = [(c[0], nd.first_column + k) for k, c in enumerate(nd.channels) if c[1:] == "rotation"]
        if rot:
            angles_by_joint[j] = ("".join(a for a, _ in rot), data[:, [c for _, c in rot]])
        if not pos_cols:
            continue
        axes = [_AXES.index(a) for a in pos_cols]
        vals = data[:, list(pos_cols.values())]  # (N, k)
        if j == 0:
            root_translation[:, axes] = vals
            continue
        if position_channels == "offset":
            continue
        static = vals.mean(0) if position_channels == "mean" else vals[0]
        dev = float(np.max(np.abs(vals - static)))
        if dev > 1e-4 * max(scale, 1e-12):
            warnings.warn(f"{os.fspath(path)}: joint {nd.name!r} (line {nd.line}) has position "
                          f"channels that vary by up to {dev:.4g} units over the clip; a static "
                          f"skeleton cannot follow them, using their {position_channels} value",
                          MocapWarning, stacklevel=2)
        offsets[j, axes] = static

    rotmats = _euler_groups(angles_by_joint, num_frames, len(keep), degrees=True)

    if units is None:
        units = guess_units(offsets, parents)
    units_to_metres(units)  # validate early
    skel = Skeleton(names, parents, offsets, units)
    motion = Motion(rotmats, root_translation, fps)
    return _maybe_to_metres(skel, motion, to_metres)


def _maybe_to_metres(skel: Skeleton, motion: Motion, to_metres: bool):
    if not to_metres or skel.units == "m":
        return skel, motion
    f = units_to_metres(skel.units)
    return (skel.scaled(f, "m"),
            Motion(motion.rotmats, motion.root_translation.astype(np.float64) * f, motion.fps))


# ----------------------------------------------------------------------------- ASF / AMC

@dataclasses.dataclass
class _AsfBone:
    name: str
    line: int
    direction: np.ndarray | None = None
    length: float | None = None
    axis: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    axis_order: str = "XYZ"
    dof: tuple[str, ...] = ()


def _asf_sections(lines: list[str]):
    """Yield (keyword, [(line_no, tokens)...]) for each ':keyword' section."""
    section, body = None, []
    for i, raw in enumerate(lines):
        s = raw.split("#", 1)[0].strip()
        if not s:
            continue
        if s.startswith(":"):
            if section is not None:
                yield section
            key, _, rest = s[1:].partition(" ")
            section = (key.lower(), i + 1, body := [])
            if rest.strip():
                body.append((i + 1, rest.split()))
        elif section is not None:
            body.append((i + 1, s.split()))
    if section is not None:
        yield section


def _floats(path, toks, n, what, line):
    try:
        v = np.array([float(t) for t in toks[:n]])
    except ValueError:
        raise MocapFormatError(path, f"{what} needs {n} numbers, got {' '.join(toks)!r}", line) from None
    if len(v) != n or not np.isfinite(v).all():
        raise MocapFormatError(path, f"{what} needs {n} finite numbers, got {' '.join(toks)!r}", line)
    return v


def _parse_order_tokens(path, toks, line, what, allowed):
    out = []
    for t in toks:
        u = t.upper()
        if u not in allowed:
            raise MocapFormatError(path, f"unknown {what} {t!r} (expected {'/'.join(allowed)})", line)
        out.append(u)
    if len(set(out)) != len(out):
        raise MocapFormatError(path, f"{what} repeats an entry: {' '.join(toks)}", line)
    return tuple(out)


def _parse_asf(path, text: str):
    lines = text.splitlines()
    length_mult, angle_deg = 1.0, True
    root = {"order": (), "axis": "XYZ", "position": np.zeros(3), "orientation": np.zeros(3)}
    bones: dict[str, _AsfBone] = {}
    children: dict[str, list[str]] = {}
    seen = set()
    for key, sline, body in _asf_sections(lines):
        seen.add(key)
        if key == "units":
            for ln, toks in body:
                k = toks[0].lower()
                if k == "length":
                    length_mult = float(_floats(path, toks[1:], 1, "units length", ln)[0])
                    if length_mult <= 0:
                        raise MocapFormatError(path, "units length must be > 0", ln)
                elif k == "angle":
                    if len(toks) < 2 or toks[1].lower() not in ("deg", "rad"):
                        raise MocapFormatError(path, "units angle must be 'deg' or 'rad'", ln)
                    angle_deg = toks[1].lower() == "deg"
        elif key == "root":
            for ln, toks in body:
                k = toks[0].lower()
                if k == "order":
                    root["order"] = _parse_order_tokens(path, toks[1:], ln, "root order channel",
                                                        ("TX", "TY", "TZ", "RX", "RY", "RZ"))
                elif k == "axis":
                    if len(toks) < 2 or not re.fullmatch(r"[xyzXYZ]{3}", toks[1]):
                        raise MocapFormatError(path, "root axis must be an order like XYZ", ln)
                    root["axis"] = toks[1].upper()
                elif k in ("position", "orientation"):
                    root[k] = _floats(path, toks[1:], 3, f"root {k}", ln)
        elif key == "bonedata":
            bone = None
            for ln, toks in body:
                k = toks[0].lower()
                if k == "begin":
                    bone = _AsfBone("", ln)
                elif k == "end":
                    if bone is None:
                        raise MocapFormatError(path, "'end' without 'begin'", ln)
                    if not bone.name:
                        raise MocapFormatError(path, f"bone (begin at line {bone.line}) has no name", ln)
                    if bone.direction is None or bone.length is None:
                        raise MocapFormatError(path, f"bone {bone.name!r} lacks direction or length", ln)
                    if bone.name in bones or bone.name == "root":
                        raise MocapFormatError(path, f"bone {bone.name!r} defined twice", ln)
                    bones[bone.name] = bone
                    bone = None
                elif bone is None:
                    raise MocapFormatError(path, f"{toks[0]!r} outside a begin/end bone block", ln)
                elif k == "name":
                    bone.name = toks[1] if len(toks) > 1 else ""
                elif k == "direction":
                    d = _floats(path, toks[1:], 3, "direction", ln)
                    nrm = np.linalg.norm(d)
                    bone.direction = d / nrm if nrm > 0 else d
                elif k == "length":
                    bone.length = float(_floats(path, toks[1:], 1, "length", ln)[0])
                elif k == "axis":
                    bone.axis = _floats(path, toks[1:], 3, "axis", ln)
                    order = toks[4] if len(toks) > 4 else "XYZ"
                    if not re.fullmatch(r"[xyzXYZ]{3}", order):
                        raise MocapFormatError(path, f"axis order {order!r} is not like XYZ", ln)
                    bone.axis_order = order.upper()
                elif k == "dof":
                    dof = _parse_order_tokens(path, toks[1:], ln, "dof",
                                              ("RX", "RY", "RZ", "TX", "TY", "TZ", "L"))
                    if any(d[0] != "R" for d in dof):
                        raise MocapFormatError(path, f"bone {bone.name!r}: translation/length dofs "
                                               f"({' '.join(toks[1:])}) are not supported (static "
                                               "skeleton)", ln)
                    bone.dof = dof
                # id, limits (and their continuation lines), bodymass, cofmass: not needed
            if bone is not None:
                raise MocapFormatError(path, f"bone block (begin at line {bone.line}) never ends "
                                       "(truncated?)", len(lines))
        elif key == "hierarchy":
            inside = False
            for ln, toks in body:
                k = toks[0].lower()
                if k == "begin":
                    inside = True
                elif k == "end":
                    inside = False
                elif inside:
                    for name in [toks[0]] + toks[1:]:
                        if name != "root" and name not in bones:
                            raise MocapFormatError(path, f"hierarchy names unknown bone {name!r}", ln)
                    children.setdefault(toks[0], []).extend(toks[1:])
    for need in ("bonedata", "hierarchy"):
        if need not in seen:
            raise MocapFormatError(path, f"no :{need} section (truncated or not an ASF file?)")
    # Depth-first order from the root: parents precede children.
    order, parent_of, stack = ["root"], {"root": None}, list(reversed(children.get("root", [])))
    for c in children.get("root", []):
        parent_of[c] = "root"
    while stack:
        b = stack.pop()
        if b in order:
            raise MocapFormatError(path, f"bone {b!r} appears twice in the hierarchy (cycle?)")
        order.append(b)
        for c in children.get(b, []):
            parent_of[c] = b
        stack.extend(reversed(children.get(b, [])))
    missing = [b for b in bones if b not in parent_of]
    if missing:
        raise MocapFormatError(path, f"bones not connected to the root in :hierarchy: {missing}")
    return dict(length_mult=length_mult, angle_deg=angle_deg, root=root, bones=bones,
                order=order, parent_of=parent_of)


def _parse_amc(path, text: str, channels: dict[str, int]):
    """-> ({name: values (N, k)}, angle unit override or None). channels: name -> value count."""
    lines = text.splitlines()
    angle_deg = None
    idx, body = [], []
    for i, raw in enumerate(lines):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        if s.startswith(":"):
            kw = s[1:].upper()
            if kw == "DEGREES":
                angle_deg = True
            elif kw == "RADIANS":
                angle_deg = False
            continue
        idx.append(i)
        body.append(s)
    if not body:
        raise MocapFormatError(path, "no frames")
    parts = [s.split(None, 1) for s in body]
    first_tok = np.array([p[0] for p in parts])
    rest = [p[1] if len(p) > 1 else "" for p in parts]
    is_frame = np.char.isdigit(first_tok) & np.array([len(p) == 1 for p in parts])
    if not is_frame[0]:
        raise MocapFormatError(path, f"expected a frame number, found {body[0]!r}", idx[0] + 1)
    frame_rows = np.flatnonzero(is_frame)
    num_frames = len(frame_rows)
    numbers = first_tok[frame_rows].astype(np.int64)
    if np.any(np.diff(numbers) != 1):
        k = int(np.flatnonzero(np.diff(numbers) != 1)[0]) + 1
        raise MocapFormatError(path, f"frame numbers jump from {numbers[k - 1]} to {numbers[k]}",
                               idx[frame_rows[k]] + 1)
    data_rows = np.flatnonzero(~is_frame)
    frame_of = np.searchsorted(frame_rows, data_rows) - 1  # (rows,) frame index of each line
    names = first_tok[data_rows]
    unknown = ~np.isin(names, list(channels))
    if unknown.any():
        r = data_rows[int(np.argmax(unknown))]
        raise MocapFormatError(path, f"unknown bone {str(first_tok[r])!r} (not a bone with dofs in the "
                               "ASF)", idx[r] + 1)
    values = {}
    for name, k in channels.items():
        rows = data_rows[names == name]
        fr = frame_of[names == name]
        counts = np.bincount(fr, minlength=num_frames)
        if np.any(counts != 1):
            f = int(np.argmax(counts != 1))
            what = "lacks" if counts[f] == 0 else "repeats"
            hint = " (file truncated?)" if counts[f] == 0 and f == num_frames - 1 else ""
            raise MocapFormatError(path, f"frame {numbers[f]} {what} bone {name!r}{hint}",
                                   idx[frame_rows[f]] + 1)
        toks = [rest[r].split() for r in rows]
        lens = np.fromiter((len(t) for t in toks), dtype=np.int64, count=len(toks))
        if np.any(lens != k):
            b = int(np.argmax(lens != k))
            hint = " (file truncated?)" if b == len(rows) - 1 and lens[b] < k else ""
            raise MocapFormatError(path, f"frame {numbers[fr[b]]}: bone {name!r} has {lens[b]} "
                                   f"values, expected {k}{hint}", idx[rows[b]] + 1)
        try:
            v = np.array(" ".join(rest[r] for r in rows).split(), dtype=np.float64).reshape(-1, k)
        except ValueError:
            bad = next(r for r in rows if not all(_is_float(t) for t in rest[r].split()))
            raise MocapFormatError(path, f"bone {name!r} holds a non-number", idx[bad] + 1) from None
        if not np.isfinite(v).all():
            b = int(np.argmin(np.isfinite(v).all(1)))
            raise MocapFormatError(path, f"frame {numbers[fr[b]]}: bone {name!r} holds NaN/inf",
                                   idx[rows[b]] + 1)
        out = np.empty_like(v)
        out[fr] = v  # rows are in file order, i.e. frame order, but be explicit
        values[name] = out
    return values, angle_deg, num_frames


def _conjugated(C: np.ndarray, M: np.ndarray) -> np.ndarray:
    """C M C^-1 for C (3, 3) and M (N, 3, 3)."""
    return np.einsum("ij,njk,lk->nil", C, M, C)


def load_asf_amc(asf_path, amc_path, *, to_metres: bool = False, fps: float = 120.0,
                 units: str | None = None, include_end_sites: bool = False):
    """Read an Acclaim skeleton (.asf) and motion (.amc) -> (Skeleton, Motion).

    The Acclaim model: each bone has a unit `direction` and `length` in the global rest
    frame and an `axis` (3 angles + an order like "XYZ", applied X first) giving its local
    frame C. Its dof values (rx ry rz subset, applied in the listed order, first listed first)
    give M, and its world rotation is W_b = W_parent C M C^-1; the bone's end is
    start + W_b * length * direction, its start is the parent bone's end (the root position
    for bones attached to the root). The root's rotation is C_r M_r C_r^-1 with C_r from
    `orientation` in the root `axis` order and M_r from the RX/RY/RZ values in the `order`
    line's order.

    Mapping to our FK: one joint per bone, placed at the bone's START and carrying
    R_b = C M C^-1 (so its rotation moves its own bone end = its children), plus joint 0
    "root". A joint's offset is its parent bone's length * direction (zero for bones attached
    to the root). Bones without dofs get the identity. Ends of leaf bones (head top, toe tips,
    finger tips) are dropped unless include_end_sites=True ("<bone>_end" leaves).

    Units: lengths and root translation stay in ASF units, reported as "inches/<length>"
    (Acclaim/CMU: ``:units length 0.45`` -> 1 unit = 1/0.45 inch = 0.05644 m); pass
    ``units=`` to override (e.g. "mm") if the file is not inch-based. Angles follow
    ``:units angle`` (an AMC ``:DEGREES``/``:RADIANS`` line overrides for the motion).

    Args:
      fps: the capture rate (AMC files do not store it; CMU is 120).
    Returns:
      skeleton (names, parents, offsets (J, 3) with offsets[0] = 0, units) and motion
      (rotmats (N, J, 3, 3) float32, root_translation (N, 3), fps).
    """
    if not (np.isfinite(fps) and fps > 0):
        raise MocapFormatError(amc_path, f"fps must be > 0, got {fps}")
    texts = []
    for p in (asf_path, amc_path):
        try:
            with open(p, encoding="utf-8-sig", errors="replace") as f:
                texts.append(f.read())
        except OSError as e:
            raise MocapFormatError(p, f"cannot read file: {e.strerror or e}") from None
    asf = _parse_asf(asf_path, texts[0])
    bones, root = asf["bones"], asf["root"]

    channels = {name: len(b.dof) for name, b in bones.items() if b.dof}
    if root["order"]:
        channels = {"root": len(root["order"]), **channels}
    values, amc_deg, num_frames = _parse_amc(amc_path, texts[1], channels)
    degrees = asf["angle_deg"] if amc_deg is None else amc_deg

    # Joints: root + bones (depth first), optional end points of leaf bones.
    joint_names, parents, offsets, end_of = [], [], [], {}
    index = {}
    for b in asf["order"]:
        p = asf["parent_of"][b]
        index[b] = len(joint_names)
        joint_names.append(b)
        parents.append(-1 if p is None else index[p])
        offsets.append(np.zeros(3) if p in (None, "root") else bones[p].length * bones[p].direction)
        if include_end_sites and b != "root" and not any(asf["parent_of"].get(c) == b for c in bones):
            end_of[len(joint_names)] = b
            joint_names.append(b + "_end")
            parents.append(index[b])
            offsets.append(bones[b].length * bones[b].direction)
    J = len(joint_names)
    R = np.broadcast_to(np.eye(3, dtype=np.float32), (num_frames, J, 3, 3)).copy()

    # Root translation: TX/TY/TZ values (absolute); missing axes keep the ASF position.
    root_translation = np.repeat(root["position"][None], num_frames, 0)
    rv = values.get("root")
    rot_order = ""
    if rv is not None:
        for k, ch in enumerate(root["order"]):
            if ch[0] == "T":
                root_translation[:, _AXES.index(ch[1])] = rv[:, k]
        rcols = [k for k, ch in enumerate(root["order"]) if ch[0] == "R"]
        rot_order = "".join(root["order"][k][1] for k in rcols)
    # Every rotation is C M C^-1; "xyz" lowercase = extrinsic = applied x first, the Acclaim
    # meaning of an order line (Acclaim "XYZ" -> column-vector Rz Ry Rx).
    C_root = _euler(root["orientation"], root["axis"].lower(), asf["angle_deg"]).astype(np.float64)
    if rot_order:
        M = _euler(rv[:, rcols], rot_order.lower(), degrees).astype(np.float64)
        R[:, 0] = _conjugated(C_root, M)
    for name, b in bones.items():
        if not b.dof:
            continue
        C = _euler(b.axis, b.axis_order.lower(), asf["angle_deg"]).astype(np.float64)
        M = _euler(values[name], "".join(d[1] for d in b.dof).lower(), degrees).astype(np.float64)
        R[:, index[name]] = _conjugated(C, M)

    if units is None:
        units = "inches" if asf["length_mult"] == 1.0 else f"inches/{asf['length_mult']:g}"
    units_to_metres(units)
    skel = Skeleton(tuple(joint_names), tuple(parents), np.stack(offsets), units)
    motion = Motion(R, root_translation, fps)
    return _maybe_to_metres(skel, motion, to_metres)
