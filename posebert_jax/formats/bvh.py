"""BVH reader: a .bvh file -> (`Skeleton`, `Motion`); conventions in `posebert_jax.formats.motion`.

Any joint count and channel order, 3 or 6 channels per joint. The HIERARCHY is tokenised once,
the MOTION block parsed in bulk (`np.loadtxt`), the Euler conversion batched per channel order.
Malformed files raise `MocapFormatError` naming the file, the line and the problem.
"""
from __future__ import annotations

import dataclasses
import io
import os
import re
import warnings

import numpy as np

from posebert_jax.formats.motion import (MocapFormatError, MocapWarning, Motion, euler_rotmats,
                                 guess_units, is_float, to_metres_if, units_to_metres)
from posebert_jax.maths.np_rotations import rest_positions
from posebert_jax.maths.skeleton import Skeleton

__all__ = ["load_bvh"]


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
                bad = next(t for t in toks if not is_float(t))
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



def _euler_groups(angles_by_joint: dict[int, tuple[str, np.ndarray]], num_frames: int,
                  num_joints: int, degrees: bool) -> np.ndarray:
    """Local rotations (N, J, 3, 3) float32: one batched Euler conversion per distinct order.

    angles_by_joint: joint -> (order, angles (N, len(order))). Other joints get identity.
    """
    R = np.broadcast_to(np.eye(3, dtype=np.float32), (num_frames, num_joints, 3, 3)).copy()
    groups: dict[str, list[int]] = {}
    for j, (order, _) in angles_by_joint.items():
        groups.setdefault(order, []).append(j)
    for order, joints in groups.items():
        ang = np.stack([angles_by_joint[j][1] for j in joints], axis=1)  # (N, Jg, k)
        R[:, joints] = euler_rotmats(ang, order, degrees)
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
    seen: dict[str, int] = {}
    for i, nm in zip(keep, names):
        if nm in seen:
            raise MocapFormatError(path, f"joint name {nm!r} is used twice (first at line "
                                   f"{nodes[seen[nm]].line}); joint names must be unique",
                                   nodes[i].line)
        seen[nm] = i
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
    return to_metres_if(skel, motion, to_metres)

