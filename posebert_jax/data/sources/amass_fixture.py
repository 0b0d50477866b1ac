"""A small synthetic AMASS-layout tree (good and bad files) for tests and smoke runs
(`data_prep/make_amass_fixture.py` writes one from the shell)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["write_amass_fixture"]


def write_amass_fixture(root: str | os.PathLike, *, seed: int = 0, frames: int = 48) -> dict:
    """Write a small AMASS-layout tree (synthetic motion) for tests and smoke runs.

    root/CMU/01/01_01_poses.npz          SMPL-H, poses (N,156), mocap_framerate 120   -> train
    root/CMU/01/01_02_poses.npz          SMPL-H, mocap_framerate 60                    -> train
    root/CMU/01/shape.npz                betas only (ignored)
    root/HumanEva/S1/walk_stageii.npz    SMPL-X stage-ii, mocap_frame_rate 120         -> val
    root/Transitions_mocap/a/t_poses.npz SMPL-H, mocap_framerate 120                   -> test
    root/CMU/02/corrupt_poses.npz        truncated zip                                 -> skipped
    root/CMU/02/nan_poses.npz            NaN in poses                                  -> skipped
    root/CMU/02/zero_fps_poses.npz       mocap_framerate 0                             -> skipped
    root/KIT/3/odd_poses.npz             poses (N, 50): unknown layout                 -> skipped
    root/KIT/3/random_poses.npz          random bytes (not an archive)                 -> skipped
    Returns {"splits": {split: [sequence names]}, "skipped": [paths], "frames": {name: N_src}}.
    """
    root = Path(root)
    rng = np.random.default_rng(seed)

    def smooth_poses(n, d):  # smooth random axis-angles, small enough to stay far from pi
        t = np.linspace(0, 1, n)[:, None]
        return (0.3 * np.sin(2 * np.pi * (t * rng.uniform(0.5, 2, d) + rng.uniform(0, 1, d)))
                ).astype(np.float64)

    def trans(n):
        return np.cumsum(rng.normal(0, 0.01, (n, 3)), 0) + np.array([0, 0, 0.9])

    def save(rel, **arrays):
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez(p, **arrays)
        return p

    out = {"splits": {"train": [], "val": [], "test": []}, "skipped": [], "frames": {}}
    n = frames
    for rel, fps, split in (("CMU/01/01_01_poses.npz", 120.0, "train"),
                            ("CMU/01/01_02_poses.npz", 60.0, "train"),
                            ("Transitions_mocap/a/t_poses.npz", 120.0, "test")):
        save(rel, poses=smooth_poses(n, 156), trans=trans(n), betas=np.zeros(16),
             gender=np.array("male"), mocap_framerate=np.array(fps))
        out["splits"][split].append(rel[:-4])
        out["frames"][rel[:-4]] = n
    save("CMU/01/shape.npz", betas=np.zeros(16), gender=np.array("male"))
    p = smooth_poses(n, 165)
    save("HumanEva/S1/walk_stageii.npz", poses=p, root_orient=p[:, :3], pose_body=p[:, 3:66],
         pose_hand=p[:, 75:], pose_jaw=p[:, 66:69], pose_eye=p[:, 69:75], trans=trans(n),
         betas=np.zeros(16), gender=np.array("female"), mocap_frame_rate=np.array(120.0),
         surface_model_type=np.array("smplx"))
    out["splits"]["val"].append("HumanEva/S1/walk_stageii")
    out["frames"]["HumanEva/S1/walk_stageii"] = n
    good = save("CMU/02/corrupt_poses.npz", poses=smooth_poses(n, 156), trans=trans(n),
                mocap_framerate=np.array(120.0))
    good.write_bytes(good.read_bytes()[:300])
    bad_nan = smooth_poses(n, 156)
    bad_nan[5, 10] = np.nan
    save("CMU/02/nan_poses.npz", poses=bad_nan, trans=trans(n), mocap_framerate=np.array(120.0))
    save("CMU/02/zero_fps_poses.npz", poses=smooth_poses(n, 156), trans=trans(n),
         mocap_framerate=np.array(0.0))
    save("KIT/3/odd_poses.npz", poses=smooth_poses(n, 50), trans=trans(n),
         mocap_framerate=np.array(100.0))
    (root / "KIT/3/random_poses.npz").write_bytes(rng.bytes(2000))
    out["skipped"] = [str(root / r) for r in ("CMU/02/corrupt_poses.npz", "CMU/02/nan_poses.npz",
                                              "CMU/02/zero_fps_poses.npz", "KIT/3/odd_poses.npz",
                                              "KIT/3/random_poses.npz")]
    return out
