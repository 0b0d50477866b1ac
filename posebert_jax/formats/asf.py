"""Acclaim ASF/AMC reader: a skeleton (.asf) and a motion (.amc) -> (`Skeleton`, `Motion`);
conventions in `posebert_jax.formats.motion`.

AMC files store no frame rate (pass ``fps``; CMU captures are 120). Values are parsed per bone in
bulk. Malformed files raise `MocapFormatError` naming the file, the line and the problem.
"""
from __future__ import annotations

import dataclasses
import re

import numpy as np

from posebert_jax.formats.motion import MocapFormatError, Motion, is_float, to_metres_if, units_to_metres
from posebert_jax.maths.np_rotations import euler_to_rotmat
from posebert_jax.maths.skeleton import Skeleton

__all__ = ["load_asf_amc"]

_AXES = "XYZ"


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
            bad = next(r for r in rows if not all(is_float(t) for t in rest[r].split()))
            raise MocapFormatError(path, f"bone {name!r} holds a non-number", idx[bad] + 1) from None
        if not np.isfinite(v).all():
            b = int(np.argmin(np.isfinite(v).all(1)))
            raise MocapFormatError(path, f"frame {numbers[fr[b]]}: bone {name!r} holds NaN/inf",
                                   idx[rows[b]] + 1)
        out = np.empty_like(v)
        out[fr] = v  # rows are in file order, i.e. frame order, but be explicit
        values[name] = out
    return values, angle_deg, num_frames


def _euler64(angles, order: str, degrees: bool) -> np.ndarray:
    """Euler angles (..., k) -> (..., 3, 3) float64 (the conjugations below stay in float64)."""
    return euler_to_rotmat(np.asarray(angles, np.float64), order, degrees=degrees)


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
    C_root = _euler64(root["orientation"], root["axis"].lower(), asf["angle_deg"])
    if rot_order:
        M = _euler64(rv[:, rcols], rot_order.lower(), degrees)
        R[:, 0] = _conjugated(C_root, M)
    for name, b in bones.items():
        if not b.dof:
            continue
        C = _euler64(b.axis, b.axis_order.lower(), asf["angle_deg"])
        M = _euler64(values[name], "".join(d[1] for d in b.dof).lower(), degrees)
        R[:, index[name]] = _conjugated(C, M)

    if units is None:
        units = "inches" if asf["length_mult"] == 1.0 else f"inches/{asf['length_mult']:g}"
    units_to_metres(units)
    skel = Skeleton(tuple(joint_names), tuple(parents), np.stack(offsets), units)
    motion = Motion(R, root_translation, fps)
    return to_metres_if(skel, motion, to_metres)
