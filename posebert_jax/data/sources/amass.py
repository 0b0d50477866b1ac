"""AMASS: a tree of ``.npz`` files (SMPL-H and SMPL-X stage-ii layouts) -> one SMPL-24 store.

Data files are read with ``allow_pickle=False`` only: an ``.npz`` that needs unpickling (an object
array) is never executed, its file is skipped with a reason like any other bad file.
"""
from __future__ import annotations

import json
import logging
import os
import zipfile
import zlib
from pathlib import Path
from typing import Iterable, Iterator, Mapping

import numpy as np

from posebert_jax.maths.np_rotations import rotvec_to_rotmat
from posebert_jax.maths.skeleton import SMPL_JOINT_NAMES, SMPL_PARENTS, Skeleton
from posebert_jax.data.sources.common import first_problems, summarise_skips, tqdm
from posebert_jax.data.sources.resample import resample
from posebert_jax.data.store import check_target, write_store

__all__ = ["AMASS_SPLITS", "SMPL_MEAN_OFFSETS", "smpl_skeleton", "prepare_amass", "parse_splits"]

log = logging.getLogger(__name__)


# The split of the AMASS paper's / VPoser's tutorial by sub-dataset name ("vald" renamed "val"),
# with the names of newer AMASS releases added as aliases (HDM05 = MPI_HDM05, MoSh = MPI_mosh,
# Transitions = Transitions_mocap, SSM = SSM_synced, BMLrub = BioMotionLab_NTroje, ...).
# Sub-datasets in no list go to "train" (see prepare_amass's default_split). Matching ignores case.
AMASS_SPLITS: dict[str, tuple[str, ...]] = {
    "val": ("HumanEva", "MPI_HDM05", "HDM05", "SFU", "MPI_mosh", "MoSh"),
    "test": ("Transitions_mocap", "Transitions", "SSM_synced", "SSM"),
    "train": ("CMU", "MPI_Limits", "PosePrior", "TotalCapture", "Eyes_Japan_Dataset",
              "EyesJapanDataset", "KIT", "BML", "BMLrub", "BioMotionLab_NTroje", "BMLmovi",
              "BMLhandball", "EKUT", "TCD_handMocap", "ACCAD", "DFaust_67", "DFaust", "CNRS",
              "DanceDB", "GRAB", "SOMA", "WEIZMANN", "HUMAN4D", "MOYO"),
}

# Approximate rest offsets (metres) of a mean (betas = 0) SMPL body, joint from parent, in the
# SMPL template frame (Y up, the body faces +Z, its left is +X). offsets[0] is the pelvis' rest
# position in template coordinates (AMASS' `trans` is added to it). These are hand-set plausible
# values (about 1.7 m tall, within ~2 cm of the SMPL template per joint), NOT read from a licensed
# model file: they only feed the stored joint positions. For exact ones pass body_model=PATH (an
# SMPL / SMPL-H / SMPL-X file) to prepare_amass.
SMPL_MEAN_OFFSETS = np.array([
    [0.000, -0.240, 0.030],    # 0 pelvis (rest position)
    [0.065, -0.090, -0.005],   # 1 left_hip
    [-0.065, -0.090, -0.005],  # 2 right_hip
    [0.000, 0.110, -0.020],    # 3 spine1
    [0.040, -0.380, 0.000],    # 4 left_knee
    [-0.040, -0.380, 0.000],   # 5 right_knee
    [0.000, 0.135, 0.000],     # 6 spine2
    [-0.010, -0.400, -0.040],  # 7 left_ankle
    [0.010, -0.400, -0.040],   # 8 right_ankle
    [0.000, 0.055, 0.020],     # 9 spine3
    [0.030, -0.060, 0.120],    # 10 left_foot
    [-0.030, -0.060, 0.120],   # 11 right_foot
    [0.000, 0.210, -0.030],    # 12 neck
    [0.080, 0.120, -0.010],    # 13 left_collar
    [-0.080, 0.120, -0.010],   # 14 right_collar
    [0.000, 0.090, 0.050],     # 15 head
    [0.120, 0.045, -0.020],    # 16 left_shoulder
    [-0.120, 0.045, -0.020],   # 17 right_shoulder
    [0.260, -0.015, -0.020],   # 18 left_elbow
    [-0.260, -0.015, -0.020],  # 19 right_elbow
    [0.250, 0.010, 0.000],     # 20 left_wrist
    [-0.250, 0.010, 0.000],    # 21 right_wrist
    [0.085, -0.010, -0.015],   # 22 left_hand
    [-0.085, -0.010, -0.015],  # 23 right_hand
])

# Joints of an SMPL-H (52) / SMPL-X (55) model that stand in for SMPL's hand joints 22/23 when
# offsets come from a body-model file: the base of each middle finger.
_HAND_STANDINS = {52: (25, 40), 55: (28, 43)}


def smpl_skeleton(body_model: str | os.PathLike | None = None) -> Skeleton:
    """The SMPL 24-joint tree with betas = 0 rest offsets (metres).

    Without ``body_model``: :data:`SMPL_MEAN_OFFSETS` (approximate). With an SMPL (24 joints),
    SMPL-H (52) or SMPL-X (55) file: its rest joints at betas = 0 (body joints 0-21 and, for the
    22/23 hand joints, the middle-finger bases).
    """
    if body_model is None:
        return Skeleton(SMPL_JOINT_NAMES, SMPL_PARENTS, SMPL_MEAN_OFFSETS, "m")
    from posebert_jax.formats.body_model_io import read_body_model, rest_joints_np

    joints = rest_joints_np(read_body_model(body_model))  # betas = 0
    J = joints.shape[0]
    if J == 24:
        pick = list(range(24))
    elif J in _HAND_STANDINS:
        pick = list(range(22)) + list(_HAND_STANDINS[J])
    else:
        raise ValueError(f"{body_model}: {J} joints; expected an SMPL (24), SMPL-H (52) or SMPL-X "
                         "(55) model")
    j24 = joints[pick]
    offsets = j24.copy()
    for j, p in enumerate(SMPL_PARENTS):
        if p >= 0:
            offsets[j] = j24[j] - j24[p]
    return Skeleton(SMPL_JOINT_NAMES, SMPL_PARENTS, offsets, "m")


_AMASS_POSE_DIMS = {156: "smplh", 165: "smplx", 162: "smplx", 72: "smpl"}
_AMASS_KEYS = ("poses", "trans", "root_orient", "pose_body", "mocap_framerate", "mocap_frame_rate",
               "gender")


def _read_amass_npz(path: Path) -> tuple[np.ndarray, np.ndarray, float, str, str]:
    """-> (rotvecs (N, 24, 3), trans (N, 3), fps, layout, gender). Raises ValueError naming the file.

    Layouts: SMPL-X stage-ii (``root_orient`` (N,3) + ``pose_body`` (N,63)), or ``poses`` (N, D)
    with D = 156 (SMPL-H), 165/162 (SMPL-X), 72 (SMPL): root + 21 body joints = the first 66.
    SMPL's hand joints 22/23 are set to identity (AMASS drives the hands with finger joints),
    except for a 72-D SMPL layout, whose own hand joints are kept.
    """
    # Never unpickle a data file: allow_pickle=False only, and an object array (which would need
    # unpickling) is not read. AMASS's own fields are numeric arrays and a plain string (gender).
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: unreadable or truncated npz (not a zip archive)")
    data, pickled, keys = {}, [], set()
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            for k in _AMASS_KEYS:
                if k in keys:
                    try:
                        data[k] = z[k]
                    except ValueError as e:
                        if "allow_pickle" not in str(e):
                            raise
                        pickled.append(k)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, KeyError, zlib.error) as e:
        raise ValueError(f"{path}: unreadable or truncated npz ({type(e).__name__}: {e})") from None
    needed = [k for k in pickled if k != "gender"]  # gender is only metadata
    if needed:
        raise ValueError(f"{path}: {needed} hold pickled Python objects, which are never loaded "
                         "from data files (numeric arrays expected)")
    if "root_orient" in data and "pose_body" in data:
        ro, pb = np.asarray(data["root_orient"], np.float64), np.asarray(data["pose_body"], np.float64)
        if ro.ndim != 2 or ro.shape[1] != 3 or pb.shape != (ro.shape[0], 63):
            raise ValueError(f"{path}: unknown layout: root_orient {ro.shape}, pose_body {pb.shape} "
                             "(expected (N, 3) and (N, 63))")
        body, layout, hands = np.concatenate([ro, pb], 1), "smplx_stageii", None
    elif "poses" in data:
        poses = np.asarray(data["poses"], np.float64)
        if poses.ndim != 2 or poses.shape[1] not in _AMASS_POSE_DIMS:
            raise ValueError(f"{path}: unknown layout: poses {poses.shape} (expected (N, D) with D in "
                             f"{sorted(_AMASS_POSE_DIMS)})")
        layout = _AMASS_POSE_DIMS[poses.shape[1]]
        body = poses[:, :66]
        hands = poses[:, 66:72] if layout == "smpl" else None
    else:
        raise ValueError(f"{path}: unknown layout: no 'poses' nor 'root_orient'+'pose_body' "
                         f"(keys: {sorted(keys)})")
    n = body.shape[0]
    if n == 0:
        raise ValueError(f"{path}: no frames")
    if "trans" not in data or np.shape(data["trans"]) != (n, 3):
        raise ValueError(f"{path}: 'trans' missing or not ({n}, 3) "
                         f"(got {np.shape(data['trans']) if 'trans' in data else None})")
    key = "mocap_frame_rate" if "mocap_frame_rate" in data else "mocap_framerate"
    if key not in data:
        raise ValueError(f"{path}: no frame rate (neither mocap_framerate nor mocap_frame_rate)")
    try:
        fps = float(np.asarray(data[key]).reshape(()))
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {key} is not a number ({data[key]!r})") from None
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"{path}: frame rate {key} = {fps} is not a positive number")
    trans = np.asarray(data["trans"], np.float64)
    rv = np.zeros((n, 24, 3))
    rv[:, :22] = body.reshape(n, 22, 3)
    if hands is not None:
        rv[:, 22:] = hands.reshape(n, 2, 3)
    if not (np.isfinite(rv).all() and np.isfinite(trans).all()):
        bad = int((~(np.isfinite(rv).all((1, 2)) & np.isfinite(trans).all(1))).sum())
        raise ValueError(f"{path}: {bad} frame(s) with NaN/inf values")
    gender = str(data["gender"]) if "gender" in data else ""
    return rv, trans, fps, layout, gender


def _amass_split(dataset: str, splits: Mapping[str, Iterable[str]], default_split: str | None):
    low = dataset.lower()
    for split, names in splits.items():
        if low in {n.lower() for n in names}:
            return split
    return default_split


def prepare_amass(root, out_dir, *, fps: float = 30,
                  splits: Mapping[str, Iterable[str]] = AMASS_SPLITS,
                  default_split: str | None = "train", body_model=None,
                  name: str = "amass", force: bool = False) -> Path:
    """Prepare an AMASS tree of .npz files into one SMPL-24 store.

    Walks ``root`` recursively for ``*.npz`` (sorted). The sub-dataset of a file is the first
    folder below ``root`` (or ``root``'s own name when files lie directly in it, or when the first
    folder is not a known sub-dataset but ``root`` is); its split comes from ``splits``
    ({split: [sub-dataset names]}, case-insensitive; default :data:`AMASS_SPLITS`), and a
    sub-dataset in no list goes to ``default_split`` (None: skipped).

    Per file: root + 21 body joints (+ identity hands -> SMPL's 24), ``trans`` as the root
    translation (Z-up world, as AMASS), resampled from ``mocap_framerate``/``mocap_frame_rate``
    to ``fps``. Skeleton: :func:`smpl_skeleton` (``body_model`` for exact rest offsets). Shape-only
    files (``shape.npz``, ``*_stagei.npz``) are ignored; files with an unknown layout, NaNs, a frame
    rate <= 0, or that are truncated are skipped with a warning naming them, and a summary of
    every skipped file is logged at the end (and stored as manifest["skipped_files"]); when no
    file is usable, the ValueError gives the reasons of the first ones. Files are read without
    unpickling (see the module docstring). An existing store at ``out_dir`` is rebuilt only with
    ``force``; a folder this tool did not write is refused before any file is read.
    Sequences are streamed into the store, so memory stays bounded.
    """
    check_target(Path(out_dir), force=force)
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: AMASS root folder not found")
    files = sorted(p for p in root.rglob("*.npz") if p.is_file())
    motion_files = [p for p in files if not (p.name == "shape.npz" or p.stem.endswith("_stagei"))]
    if not motion_files:
        raise ValueError(f"prepare_amass: no motion .npz files under {root}")
    skel = smpl_skeleton(body_model)
    skipped: list[tuple[str, str]] = []
    ignored: list[str] = []
    counts: dict[str, int] = {}
    known = {n.lower() for names in splits.values() for n in names}

    def sequences() -> Iterator[dict]:
        for f in tqdm(motion_files, desc="amass", unit="file", disable=None):
            rel = f.relative_to(root)
            dataset = rel.parts[0] if len(rel.parts) > 1 else root.name
            if dataset.lower() not in known and root.name.lower() in known:
                dataset = root.name
            split = _amass_split(dataset, splits, default_split)
            if split is None:
                ignored.append(str(rel))
                continue
            try:
                rv, trans, src, layout, gender = _read_amass_npz(f)
                R = rotvec_to_rotmat(rv)  # (N, 24, 3, 3) float64
                R, t = resample(R.astype(np.float32), trans.astype(np.float32), src, float(fps))
            except ValueError as e:
                log.warning("skipping %s", e)
                skipped.append((str(f), str(e)))
                continue
            counts[split] = counts.get(split, 0) + 1
            yield dict(name=str(rel.with_suffix("")), split=split, clip=str(rel), dataset=dataset,
                       layout=layout, gender=gender, source_fps=src, rotmats=R, root_translation=t)

    try:
        path = write_store(
            out_dir, name=name, skeleton=skel, fps=fps, sequences=sequences(),
            source=f"AMASS tree {root}",
            # a callable: evaluated after streaming, when the skipped files are known
            extra_manifest=lambda: {
                "up_axis": "z", "skipped_files": [p for p, _ in skipped],
                "split_by_dataset": {k: list(v) for k, v in splits.items()},
                "default_split": default_split,
                "offsets": str(body_model) if body_model else "SMPL_MEAN_OFFSETS (approximate)"})
    except ValueError as e:
        if "no sequences" in str(e):
            summarise_skips(skipped, "prepare_amass")
            why = f": {first_problems(skipped)}" if skipped else \
                f" ({len(ignored)} in sub-datasets of no split)"
            raise ValueError(f"prepare_amass: none of the {len(motion_files)} motion file(s) under "
                             f"{root} could be used{why}") from None
        raise
    summarise_skips(skipped, "prepare_amass")
    if ignored:
        log.info("prepare_amass: %d file(s) of sub-datasets in no split ignored", len(ignored))
    log.info("prepare_amass: %s files per split, %d skipped", counts, len(skipped))
    return path


def parse_splits(text: str | None) -> Mapping[str, Iterable[str]]:
    """--splits: a JSON file or JSON text {split: [names]}, or 'val=A,B;test=C'."""
    if not text:
        return AMASS_SPLITS
    p = Path(text)
    if p.is_file():
        text = p.read_text()
    try:
        obj = json.loads(text)
    except json.JSONDecodeError:
        obj = {}
        for part in text.split(";"):
            if "=" not in part:
                raise ValueError(f"--splits: cannot parse {part!r} (use JSON or 'val=A,B;test=C')")
            k, v = part.split("=", 1)
            obj[k.strip()] = [x.strip() for x in v.split(",") if x.strip()]
    if not isinstance(obj, dict) or not all(isinstance(v, list) for v in obj.values()):
        raise ValueError("--splits: expected {split: [sub-dataset names]}")
    return obj
