"""Write new motion into an existing BVH file's hierarchy (same joints, channels, offsets).

    write_bvh_like(template_path, out_path, rotmats, root_translation=None)

The HIERARCHY block of `template_path` is copied verbatim; the MOTION block is rewritten with
one row per frame of `rotmats` (N, J, 3, 3), J = the template's joints without End Sites in file
order (the order `bvh.load_bvh` returns). Each joint's rotation channels get the Euler
angles of its rotation in that joint's own channel order (``Zrotation Xrotation Yrotation`` ->
R = Rz Rx Ry, intrinsic, the reader's convention), unwrapped along time so that curves stay
continuous. Position channels come from `root_translation` (root, absolute, file units) or are
copied from the template's rows when the frame counts match (other joints' position channels,
which a static skeleton cannot change).
"""
from __future__ import annotations

import io
import os

import numpy as np
from scipy.spatial.transform import Rotation

from posebert_jax.common.files import atomic_write

__all__ = ["bvh_channel_layout", "write_bvh_like"]


def _tokens(text: str):
    return text.replace("{", " { ").replace("}", " } ").split()


def bvh_channel_layout(path) -> tuple[str, list[tuple[str, tuple[str, ...]]], int]:
    """(header text up to and including the MOTION line, [(joint name, channels)] in column order
    with End Sites left out, number of columns). Assumes a file `load_bvh` has already accepted."""
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        lines = f.read().splitlines()
    stop = next(i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION")
    toks = _tokens("\n".join(lines[:stop]))
    joints: list[tuple[str, tuple[str, ...]]] = []
    i = 0
    while i < len(toks):
        t = toks[i].upper()
        if t in ("ROOT", "JOINT"):
            joints.append((toks[i + 1], ()))
            i += 2
        elif t == "CHANNELS":
            k = int(toks[i + 1])
            chans = tuple(c[0].upper() + c[1:].lower() for c in toks[i + 2:i + 2 + k])
            joints[-1] = (joints[-1][0], chans)
            i += 2 + k
        else:
            i += 1
    width = sum(len(c) for _, c in joints)
    return "\n".join(lines[:stop + 1]) + "\n", joints, width


def _template_rows(path, width: int) -> np.ndarray | None:
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        lines = f.read().splitlines()
    stop = next(i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION")
    hdr = [i for i in range(stop + 1, len(lines)) if lines[i].strip()][:2]
    try:
        rows = np.loadtxt(io.StringIO("\n".join(lines[hdr[1] + 1:])), ndmin=2, comments=None)
    except ValueError:
        return None
    return rows if rows.shape[1] == width else None


def _frame_time(path) -> str:
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        for ln in f:
            if ln.strip().lower().replace(" ", "").startswith("frametime:"):
                return ln.split(":", 1)[1].strip()
    return "0.0333333"


def write_bvh_like(template_path, out_path, rotmats, root_translation=None, *,
                   precision: int = 6) -> None:
    """Writes `out_path` (a path, written atomically, or a text file object): template's
    hierarchy + new frames.

    rotmats: (N, J, 3, 3) local rotations in the template's joint order (End Sites excluded).
    root_translation: (N, 3) absolute root position in the file's units, or None to keep the
      template's root position channels (needs the same N).
    """
    header, joints, width = bvh_channel_layout(template_path)
    R = np.asarray(rotmats, np.float64)
    N = R.shape[0]
    if R.ndim != 4 or R.shape[1:] != (len(joints), 3, 3):
        raise ValueError(f"write_bvh_like: rotmats must be (N, {len(joints)}, 3, 3) for "
                         f"{os.fspath(template_path)}, got {R.shape}")
    template = _template_rows(template_path, width)
    if template is not None and len(template) != N:
        template = None
    data = np.zeros((N, width))
    col = 0
    for j, (name, chans) in enumerate(joints):
        rot = [(k, c[0]) for k, c in enumerate(chans) if c.endswith("rotation")]
        pos = [(k, "XYZ".index(c[0])) for k, c in enumerate(chans) if c.endswith("position")]
        if len(rot) == 3:
            order = "".join(a for _, a in rot)
            ang = Rotation.from_matrix(R[:, j]).as_euler(order, degrees=True)   # (N, 3)
            ang = np.unwrap(ang, period=360.0, axis=0)
            for (k, _), a in zip(rot, ang.T):
                data[:, col + k] = a
        elif rot:  # 1-2 rotation channels cannot hold a general rotation: keep the template's
            if template is None:
                raise ValueError(f"write_bvh_like: joint {name!r} has {len(rot)} rotation "
                                 "channels and no template frames to copy them from")
            for k, _ in rot:
                data[:, col + k] = template[:, col + k]
        for k, axis in pos:
            if j == 0 and root_translation is not None:
                data[:, col + k] = np.asarray(root_translation, np.float64)[:, axis]
            elif template is not None:
                data[:, col + k] = template[:, col + k]
            else:
                raise ValueError(f"write_bvh_like: joint {name!r} has position channels and "
                                 "neither root_translation nor template frames give them")
        col += len(chans)
    buf = io.StringIO()
    buf.write(header)
    buf.write(f"Frames: {N}\nFrame Time: {_frame_time(template_path)}\n")
    np.savetxt(buf, data, fmt=f"%.{precision}f", delimiter=" ")
    text = buf.getvalue()
    if hasattr(out_path, "write"):
        out_path.write(text)
    else:
        atomic_write(out_path, text)
