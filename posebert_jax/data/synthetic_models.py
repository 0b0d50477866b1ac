"""Synthetic SMPL- and MANO-format model files: the exact real layout, procedurally made contents.

The real SMPL / MANO files are licence-gated; these stand-ins let tests and users exercise the
loaders and the whole pipeline. Layout (what `body_model.load_body_model` reads):

    SMPL: v_template (6890, 3), shapedirs (6890, 3, 10), posedirs (6890, 3, 207),
          J_regressor (24, 6890), weights (6890, 24), kintree_table (2, 24), f (13776, 3)
    MANO: v_template (778, 3), shapedirs (778, 3, 10), posedirs (778, 3, 135),
          J_regressor (16, 778), weights (778, 16), kintree_table (2, 16), f (1538, 3),
          hands_components (45, 45), hands_mean (45,)

The `.pkl` is written like the distributed files: protocol 2, a dict whose `J_regressor` is a
`scipy.sparse.csc_matrix`, whose `shapedirs` and `weights` are pickled as chumpy `Ch` objects
(global `chumpy.ch.Ch`, state {"x": ndarray}; chumpy itself is not needed to write or read them),
with `kintree_table` as uint32 (root parent 4294967295) and `f` as uint32, plus the extra keys
`J`, `bs_style`, `bs_type` (and `hands_coeffs` for MANO). The `.npz` holds the same arrays, dense,
with the root parent stored as -1.

Contents. The mesh is a "blobby" body: a tube of rings (S vertices each) swept along the bones of
a T-pose rest skeleton (the SMPL / MANO tree) in depth-first order, capped with poles
(SMPL: closed, 287 rings x 24 + 2 poles = 6890 vertices, 13776 faces -- a sphere's count; MANO:
open at the wrist like the real hand, 48 rings x 16 + 1 pole + 9 face-split vertices = 778
vertices, 1538 faces). Between consecutive branches of the depth-first walk a band of long
triangles bridges the last ring of one branch to the first of the next; it is part of the
topology only. Every joint is the centre of one ring, and J_regressor averages that ring's
vertices (so J_regressor @ v_template is exactly the rest skeleton); skinning weights fall off
with the distance to the bones each joint moves (top 4 kept, normalised); shape blend shapes are
scale, girth, torso length and smooth random fields; pose blend shapes are smooth bumps around
each joint. For MANO the fingertip vertices sit at the real MANO ids (thumb 744, index 320,
middle 443, ring 554, pinky 671), so `mano_keypoints` gives the tips.
"""
from __future__ import annotations

import contextlib
import os
import pickle
import sys
import types

import numpy as np

from posebert_jax.common.files import atomic_write
from posebert_jax.maths.skeleton import MANO_PARENTS, SMPL_PARENTS

__all__ = ["write_synthetic_smpl", "write_synthetic_mano", "make_synthetic_smpl",
           "make_synthetic_mano", "SMPL_SYNTHETIC_REST_JOINTS", "MANO_SYNTHETIC_REST_JOINTS",
           "MANO_TIP_VERTEX_IDS"]

# A T-pose rest skeleton with SMPL-like proportions (metres, Y up, facing +Z, left = +X).
SMPL_SYNTHETIC_REST_JOINTS = np.array([
    [0.00, 0.00, 0.00],    # 0 pelvis
    [0.06, -0.09, 0.00],   # 1 left_hip
    [-0.06, -0.09, 0.00],  # 2 right_hip
    [0.00, 0.11, -0.01],   # 3 spine1
    [0.11, -0.46, 0.00],   # 4 left_knee
    [-0.11, -0.46, 0.00],  # 5 right_knee
    [0.00, 0.25, 0.00],    # 6 spine2
    [0.07, -0.86, -0.04],  # 7 left_ankle
    [-0.07, -0.86, -0.04], # 8 right_ankle
    [0.00, 0.31, 0.02],    # 9 spine3
    [0.12, -0.92, 0.08],   # 10 left_foot
    [-0.12, -0.92, 0.08],  # 11 right_foot
    [0.00, 0.52, -0.01],   # 12 neck
    [0.08, 0.43, 0.00],    # 13 left_collar
    [-0.08, 0.43, 0.00],   # 14 right_collar
    [0.00, 0.60, 0.04],    # 15 head
    [0.19, 0.47, -0.01],   # 16 left_shoulder
    [-0.19, 0.47, -0.01],  # 17 right_shoulder
    [0.44, 0.45, -0.03],   # 18 left_elbow
    [-0.44, 0.45, -0.03],  # 19 right_elbow
    [0.69, 0.46, -0.03],   # 20 left_wrist
    [-0.69, 0.46, -0.03],  # 21 right_wrist
    [0.77, 0.45, -0.04],   # 22 left_hand
    [-0.77, 0.45, -0.04],  # 23 right_hand
])
# Tube radius of the segment that starts at each joint (torso thick, limbs thin).
_SMPL_RADII = np.array([0.11, 0.075, 0.075, 0.12, 0.05, 0.05, 0.13, 0.045, 0.045, 0.12, 0.04,
                        0.04, 0.05, 0.06, 0.06, 0.09, 0.05, 0.05, 0.04, 0.04, 0.035, 0.035,
                        0.035, 0.035])
# Leaf joints get an extension segment to a tip (toes, head top, finger tips).
_SMPL_TIPS = {10: [0.0, -0.01, 0.10], 11: [0.0, -0.01, 0.10], 15: [0.0, 0.19, 0.0],
              22: [0.10, -0.01, 0.0], 23: [-0.10, -0.01, 0.0]}

# A flat right hand, wrist at the origin, fingers along +X, palm facing -Y, thumb towards -Z.
MANO_SYNTHETIC_REST_JOINTS = np.array([
    [0.000, 0.000, 0.000],    # 0 wrist
    [0.090, 0.000, -0.025],   # 1 index1
    [0.125, 0.000, -0.027],   # 2 index2
    [0.150, 0.000, -0.028],   # 3 index3
    [0.093, 0.000, 0.000],    # 4 middle1
    [0.133, 0.000, 0.000],    # 5 middle2
    [0.160, 0.000, 0.000],    # 6 middle3
    [0.080, 0.000, 0.042],    # 7 pinky1
    [0.106, 0.000, 0.046],    # 8 pinky2
    [0.124, 0.000, 0.048],    # 9 pinky3
    [0.088, 0.000, 0.022],    # 10 ring1
    [0.124, 0.000, 0.024],    # 11 ring2
    [0.149, 0.000, 0.025],    # 12 ring3
    [0.030, -0.010, -0.030],  # 13 thumb1
    [0.055, -0.012, -0.050],  # 14 thumb2
    [0.075, -0.013, -0.065],  # 15 thumb3
])
_MANO_RADII = np.array([0.022, 0.009, 0.008, 0.007, 0.0095, 0.0085, 0.0075, 0.008, 0.007, 0.006,
                        0.009, 0.008, 0.007, 0.011, 0.0095, 0.0085])
_MANO_TIPS = {3: [0.022, 0.0, -0.001], 6: [0.024, 0.0, 0.0], 9: [0.018, 0.0, 0.002],
              12: [0.022, 0.0, 0.001], 15: [0.020, -0.001, -0.013]}
# Real MANO fingertip vertex ids: thumb, index, middle, ring, pinky (and the finger's last joint).
MANO_TIP_VERTEX_IDS = (744, 320, 443, 554, 671)
_MANO_TIP_JOINTS = (15, 3, 6, 12, 9)


# --------------------------------------------------------------------------------------------
# Geometry

def _segments(joints, parents, radii, tips):
    """Depth-first list of (start joint, start point, end point, r0, r1, is_tip)."""
    children = {j: [c for c in range(len(parents)) if parents[c] == j] for j in range(len(parents))}
    segs = []

    def visit(j):
        if not children[j]:
            end = joints[j] + np.asarray(tips[j])
            segs.append((j, joints[j], end, radii[j], 0.35 * radii[j], True))
        for c in children[j]:
            segs.append((j, joints[j], joints[c], radii[j], radii[c], False))
            visit(c)

    visit(0)
    return segs


def _allocate(lengths, total, minimum=2):
    n = np.maximum(minimum, np.round(np.asarray(lengths) / np.sum(lengths) * total).astype(int))
    while n.sum() != total:  # fix rounding on the longest segments
        order = np.argsort(-np.asarray(lengths) / n)
        if n.sum() < total:
            n[order[0]] += 1
        else:
            k = next(i for i in order[::-1] if n[i] > minimum)
            n[k] -= 1
    return n


def _tube(joints, parents, radii, tips, n_rings, S, close_start):
    """Rings swept along the depth-first segments. Returns a dict of arrays:
    verts (N, 3), faces, ring_center (N, 3) per vertex, joint_ring {joint: ring vertex ids},
    tip_ring {leaf joint: last-ring vertex ids}, pole ids."""
    segs = _segments(joints, parents, radii, tips)
    lengths = [np.linalg.norm(b - a) for _, a, b, *_ in segs]
    counts = _allocate(lengths, n_rings)
    centers, dirs, rads, ring_joint, ring_first, ring_last_tip = [], [], [], [], [], []
    for (j, a, b, r0, r1, is_tip), n in zip(segs, counts):
        d = (b - a) / np.linalg.norm(b - a)
        for i in range(n):
            t = i / n
            # Tip segments taper like a rounded cap; bones interpolate the two radii.
            r = r0 * np.sqrt(max(1.0 - (t * 0.93) ** 2, 0.05)) if is_tip else (1 - t) * r0 + t * r1
            centers.append(a + t * (b - a))
            dirs.append(d)
            rads.append(r)
            ring_joint.append(j)
            ring_first.append(i == 0)
            ring_last_tip.append(j if (is_tip and i == n - 1) else -1)
    centers, dirs, rads = map(np.asarray, (centers, dirs, rads))
    R = len(centers)
    # Parallel-transported ring frames avoid twisting between consecutive rings.
    u = np.cross(dirs[0], [0.0, 0.0, 1.0])
    if np.linalg.norm(u) < 1e-6:
        u = np.cross(dirs[0], [1.0, 0.0, 0.0])
    frames_u = []
    for r in range(R):
        u = u - np.dot(u, dirs[r]) * dirs[r]
        if np.linalg.norm(u) < 1e-6:
            u = np.cross(dirs[r], [0.0, 0.0, 1.0] if abs(dirs[r][2]) < 0.9 else [1.0, 0.0, 0.0])
        u = u / np.linalg.norm(u)
        frames_u.append(u)
    fu = np.asarray(frames_u)
    fw = np.cross(dirs, fu)
    ang = 2 * np.pi * np.arange(S) / S
    ring_verts = (centers[:, None, :] + rads[:, None, None]
                  * (np.cos(ang)[None, :, None] * fu[:, None, :] + np.sin(ang)[None, :, None] * fw[:, None, :]))
    off = 1 if close_start else 0
    verts = [ring_verts.reshape(-1, 3)]
    ring_center = [np.repeat(centers, S, axis=0)]
    ids = off + np.arange(R * S).reshape(R, S)
    faces = []
    nxt = np.roll(np.arange(S), -1)
    for r in range(R - 1):
        a, b = ids[r], ids[r][nxt]
        c, d = ids[r + 1], ids[r + 1][nxt]
        faces.append(np.stack([a, b, c], 1))
        faces.append(np.stack([b, d, c], 1))
    start_pole = end_pole = None
    if close_start:
        start_pole = 0
        p = centers[0] - dirs[0] * rads[0] * 0.6
        verts.insert(0, p[None])
        ring_center.insert(0, centers[:1])
        faces.append(np.stack([np.zeros(S, int), ids[0], ids[0][nxt]], 1)[:, [0, 2, 1]])
    end_pole = off + R * S
    p_end = segs[-1][2]  # the last segment is a tip: close the tube at its end point
    verts.append(p_end[None])
    ring_center.append(centers[-1:])
    faces.append(np.stack([ids[-1], np.full(S, end_pole), ids[-1][nxt]], 1)[:, [0, 2, 1]])
    joint_ring = {}
    for r in range(R):
        if ring_first[r] and ring_joint[r] not in joint_ring:
            joint_ring[ring_joint[r]] = ids[r]
    tip_ring = {ring_last_tip[r]: ids[r] for r in range(R) if ring_last_tip[r] >= 0}
    return dict(verts=np.concatenate(verts), faces=np.concatenate(faces),
                ring_center=np.concatenate(ring_center), joint_ring=joint_ring, tip_ring=tip_ring,
                start_pole=start_pole, end_pole=end_pole, segs=segs)


def _point_segment_distance(p, a, b):
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def _weights(verts, segs, J, radii, top=4):
    """(V, J) skinning weights from the distance (in radii) to the bones each joint moves."""
    d = np.full((len(verts), J), np.inf)
    for j, a, b, r0, r1, _ in segs:
        d[:, j] = np.minimum(d[:, j], _point_segment_distance(verts, a, b) / radii[j])
    # Distance to each capsule surface (in radii): a vertex belongs most to the tube it lies on.
    logits = -6.0 * (d - 1.0) ** 2
    keep = np.argsort(-logits, axis=1)[:, :top]
    w = np.zeros_like(d)
    rows = np.arange(len(verts))[:, None]
    sel = logits[rows, keep]
    w[rows, keep] = np.exp(sel - sel.max(axis=1, keepdims=True))
    return w / w.sum(axis=1, keepdims=True)


def _regressor(joint_ring, J, V):
    import scipy.sparse
    rows, cols, vals = [], [], []
    for j in range(J):
        ring = joint_ring[j]
        rows += [j] * len(ring)
        cols += list(ring)
        vals += [1.0 / len(ring)] * len(ring)
    return scipy.sparse.csc_matrix((vals, (rows, cols)), shape=(J, V))


def _smooth_fields(verts, rng, n, amplitude):
    """n smooth random displacement fields (V, 3, n): sums of two random plane waves."""
    out = np.zeros((len(verts), 3, n))
    for k in range(n):
        for _ in range(2):
            omega = rng.normal(size=3)
            omega *= rng.uniform(2.0, 6.0) / np.linalg.norm(omega)  # 2-6 rad/m: smooth
            phase = rng.uniform(0, 2 * np.pi)
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            out[:, :, k] += amplitude * np.sin(verts @ omega + phase)[:, None] * direction
    return out


def _pose_dirs(verts, joints, rng, sigma, amplitude):
    """(V, 3, 9 (J-1)) pose blend shapes: a smooth bump around joint k per entry of R_k - I."""
    J = len(joints)
    g = np.exp(-np.sum((verts[:, None, :] - joints[None, 1:, :]) ** 2, -1) / (2 * sigma ** 2))  # (V, J-1)
    u = rng.normal(size=(J - 1, 9, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    pd = amplitude * g[:, :, None, None] * u[None]        # (V, J-1, 9, 3)
    return pd.reshape(len(verts), 9 * (J - 1), 3).transpose(0, 2, 1)


def _permute_vertices(mesh, targets):
    """Move vertex old -> new id for (old, new) in targets, keeping faces consistent."""
    V = len(mesh["verts"])
    order = np.arange(V)  # new vertex i is old vertex order[i]
    for old, new in targets:
        i = int(np.nonzero(order == old)[0][0])
        order[i], order[new] = order[new], order[i]
    inv = np.empty(V, int)
    inv[order] = np.arange(V)
    mesh["verts"] = mesh["verts"][order]
    mesh["ring_center"] = mesh["ring_center"][order]
    mesh["faces"] = inv[mesh["faces"]]
    mesh["joint_ring"] = {j: inv[r] for j, r in mesh["joint_ring"].items()}
    return mesh


def make_synthetic_smpl(seed: int = 0) -> dict:
    """The arrays of a synthetic SMPL model (dense, float64; kintree root as -1)."""
    rng = np.random.default_rng(seed)
    J, S = 24, 24
    joints = SMPL_SYNTHETIC_REST_JOINTS + rng.normal(scale=0.003, size=(J, 3)) * (seed != 0)
    mesh = _tube(joints, SMPL_PARENTS, _SMPL_RADII, _SMPL_TIPS, n_rings=287, S=S, close_start=True)
    v = mesh["verts"]
    V = len(v)
    assert V == 6890 and len(mesh["faces"]) == 13776, (V, len(mesh["faces"]))
    jreg = _regressor(mesh["joint_ring"], J, V)
    weights = _weights(v, mesh["segs"], J, _SMPL_RADII)
    sd = np.zeros((V, 3, 10))
    sd[:, :, 0] = 0.04 * (v - joints[0])                       # overall size
    sd[:, :, 1] = 0.15 * (v - mesh["ring_center"])             # girth
    sd[:, 1, 2] = 0.05 * np.maximum(v[:, 1] - joints[0, 1], 0)  # torso / arm height
    sd[:, :, 3:] = _smooth_fields(v, rng, 7, 0.008)
    return dict(v_template=v, shapedirs=sd, posedirs=_pose_dirs(v, joints, rng, 0.08, 0.01),
                J_regressor=jreg, weights=weights,
                kintree_table=np.stack([np.asarray(SMPL_PARENTS), np.arange(J)]),
                f=mesh["faces"], J=np.asarray(jreg @ v))


def make_synthetic_mano(seed: int = 0) -> dict:
    """The arrays of a synthetic MANO right hand (dense, float64; kintree root as -1)."""
    rng = np.random.default_rng(seed)
    J, S = 16, 16
    joints = MANO_SYNTHETIC_REST_JOINTS + rng.normal(scale=0.0005, size=(J, 3)) * (seed != 0)
    mesh = _tube(joints, MANO_PARENTS, _MANO_RADII, _MANO_TIPS, n_rings=48, S=S, close_start=False)
    # Split 9 triangles (spread over the mesh) at their centroids: 769 -> 778 vertices, disk
    # topology with the 16-edge wrist opening kept (F = 2 V - 18 = 1538, as in MANO).
    faces = mesh["faces"]
    verts = mesh["verts"]
    picks = np.linspace(40, len(faces) - 40, 9).astype(int)
    new_v, new_f, centers = [], [], []
    for n, fi in enumerate(picks):
        a, b, c = faces[fi]
        k = len(verts) + n
        new_v.append(verts[[a, b, c]].mean(0))
        centers.append(mesh["ring_center"][a])
        new_f += [[a, b, k], [b, c, k], [c, a, k]]
    keep = np.ones(len(faces), bool)
    keep[picks] = False
    mesh["faces"] = np.concatenate([faces[keep], np.asarray(new_f)])
    mesh["verts"] = np.concatenate([verts, np.asarray(new_v)])
    mesh["ring_center"] = np.concatenate([mesh["ring_center"], np.asarray(centers)])
    # Fingertip vertices: the dorsal (+Y) vertex of each finger's last ring (the thumb's pole).
    targets = []
    for vid, j in zip(MANO_TIP_VERTEX_IDS, _MANO_TIP_JOINTS):
        if j == mesh["segs"][-1][0]:
            old = mesh["end_pole"]
        else:
            ring = mesh["tip_ring"][j]
            old = ring[np.argmax(mesh["verts"][ring, 1])]
        targets.append((int(old), vid))
    mesh = _permute_vertices(mesh, targets)
    v = mesh["verts"]
    V = len(v)
    assert V == 778 and len(mesh["faces"]) == 1538, (V, len(mesh["faces"]))
    jreg = _regressor(mesh["joint_ring"], J, V)
    weights = _weights(v, mesh["segs"], J, _MANO_RADII)
    sd = np.zeros((V, 3, 10))
    sd[:, :, 0] = 0.05 * (v - joints[0])
    sd[:, :, 1] = 0.15 * (v - mesh["ring_center"])
    sd[:, :, 2:] = _smooth_fields(v, rng, 8, 0.002)
    comps = np.linalg.qr(rng.normal(size=(45, 45)))[0].T        # rows: orthonormal components
    mean = np.zeros((15, 3))
    mean[:12, 2] = -rng.uniform(0.1, 0.3, size=12)              # fingers curl towards the palm
    mean[12:] = rng.normal(scale=0.1, size=(3, 3))
    return dict(v_template=v, shapedirs=sd, posedirs=_pose_dirs(v, joints, rng, 0.015, 0.003),
                J_regressor=jreg, weights=weights,
                kintree_table=np.stack([np.asarray(MANO_PARENTS), np.arange(J)]),
                f=mesh["faces"], J=np.asarray(jreg @ v), hands_components=comps,
                hands_mean=mean.reshape(45), hands_coeffs=rng.normal(scale=0.5, size=(100, 45)))


# --------------------------------------------------------------------------------------------
# Writing

class _ChumpyCh:
    """Pickles as a chumpy array: global `chumpy.ch.Ch`, state {"x": ndarray}."""

    def __init__(self, x):
        self.x = x

    def __getstate__(self):
        return {"x": self.x}


_ChumpyCh.__module__ = "chumpy.ch"
_ChumpyCh.__name__ = _ChumpyCh.__qualname__ = "Ch"


@contextlib.contextmanager
def _fake_chumpy_module():
    """pickle checks that a class is importable under its recorded name: expose ours as
    chumpy.ch.Ch for the duration of the dump (restoring any real chumpy afterwards)."""
    saved = {k: sys.modules.get(k) for k in ("chumpy", "chumpy.ch")}
    pkg, mod = types.ModuleType("chumpy"), types.ModuleType("chumpy.ch")
    mod.Ch = _ChumpyCh
    pkg.ch = mod
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = pkg, mod
    try:
        yield
    finally:
        for k, m in saved.items():
            if m is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = m


def _write(arrays: dict, path, dtype) -> str:
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    floats = {k: (v.astype(dtype) if isinstance(v, np.ndarray) and v.dtype.kind == "f" else v)
              for k, v in arrays.items()}
    if path.endswith(".npz"):
        out = {k: (np.asarray(v.toarray(), dtype) if hasattr(v, "toarray") else v)
               for k, v in floats.items()}
        out["kintree_table"] = arrays["kintree_table"].astype(np.int64)   # root parent -1
        out["f"] = arrays["f"].astype(np.int32)
        np.savez(path, **out)
        return path
    if not path.endswith(".pkl"):
        raise ValueError(f"{path}: the synthetic model file name must end in .pkl or .npz")
    d = dict(floats)
    d["J_regressor"] = arrays["J_regressor"].astype(dtype).tocsc()
    d["shapedirs"] = _ChumpyCh(floats["shapedirs"])
    d["weights"] = _ChumpyCh(floats["weights"])
    d["kintree_table"] = arrays["kintree_table"].astype(np.int64).astype(np.uint32)  # -1 -> 2**32-1
    d["f"] = arrays["f"].astype(np.uint32)
    d["bs_style"], d["bs_type"] = "lbs", "lrotmin"
    def write(tmp):
        with _fake_chumpy_module(), open(tmp, "wb") as fh:
            pickle.dump(d, fh, protocol=2)
    atomic_write(path, write)
    return path


def write_synthetic_smpl(path, seed: int = 0, dtype=np.float32) -> str:
    """Write a synthetic SMPL model to `path` (.pkl in the distributed layout, or .npz)."""
    return _write(make_synthetic_smpl(seed), path, dtype)


def write_synthetic_mano(path, seed: int = 0, dtype=np.float32) -> str:
    """Write a synthetic MANO right hand to `path` (.pkl in the distributed layout, or .npz)."""
    return _write(make_synthetic_mano(seed), path, dtype)
