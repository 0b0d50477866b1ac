"""Synthetic inputs for the benchmarks: skeletons, train-step batches and motion stores.

A timing needs inputs of the right shapes and a realistic cost, not real clips: forward
kinematics costs the same on any tree of J joints, and the data pipeline the same on any smooth
motion of the same size, so the benchmarks run anywhere, without a prepared dataset.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

# The LAFAN1 (Ubisoft) tree: Hips; left leg 1-4; right leg 5-8; spine 9-11, neck 12, head 13;
# left arm 14-17 and right arm 18-21 hang off Spine2 (11).
LAFAN_NAMES = ("Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToe", "RightUpLeg", "RightLeg",
               "RightFoot", "RightToe", "Spine", "Spine1", "Spine2", "Neck", "Head",
               "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "RightShoulder", "RightArm",
               "RightForeArm", "RightHand")
LAFAN_PARENTS = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 12, 11, 14, 15, 16, 11, 18, 19, 20)


def parse_size(s: str) -> tuple[int, int]:
    """"B32xT16" -> (32, 16)."""
    try:
        b, t = s.upper().lstrip("B").split("XT")
        return int(b), int(t)
    except ValueError:
        raise ValueError(f"posebert_jax/bench: size {s!r} is not of the form B32xT16") from None


def with_window(cfg, window: int):
    """`cfg` with data.window = `window`, model.max_len grown to fit it where it is shorter."""
    return dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, max_len=max(cfg.model.max_len, window)),
        data=dataclasses.replace(cfg.data, window=window))


def chain_skeleton(J: int, seed: int = 0):
    """A J-joint chain with random offsets: FK costs the same as any tree of J joints."""
    from posebert_jax.maths.skeleton import Skeleton
    return Skeleton(tuple(f"j{j}" for j in range(J)), tuple(range(-1, J - 1)),
                    np.random.default_rng(seed).normal(0, 0.1, (J, 3)))


def lafan_skeleton():
    """The LAFAN1 tree with LAFAN1-like rest offsets (metres): bones along local x, left and
    right differing in the sign of z."""
    from posebert_jax.maths.skeleton import Skeleton
    off = np.zeros((22, 3))
    leg = [[0.001, 0.019, 0.105], [0.435, 0, 0], [0.424, 0, 0], [0.173, 0, 0]]
    arm = [[0.197, -0.015, 0.06], [0.113, 0, 0], [0.33, 0, 0], [0.252, 0, 0]]
    off[0] = [0.0, 0.9, 0.0]
    off[1:5] = leg
    off[5:9] = np.array(leg) * [1, 1, -1]
    off[9:14] = [[0.069, -0.026, 0], [0.126, 0, 0], [0.123, 0, 0], [0.258, 0, 0], [0.118, 0, 0]]
    off[14:18] = arm
    off[18:22] = np.array(arm) * [1, 1, -1]
    return Skeleton(LAFAN_NAMES, LAFAN_PARENTS, off, "m")


def bench_skeleton(preset: str, J: int):
    """The skeleton a benchmark of `preset` runs its FK loss on: the LAFAN1 tree for "lafan" (a
    tree's depth, not its joint count, sets how many matmuls a level-by-level FK needs), else a
    J-joint chain."""
    return lafan_skeleton() if preset == "lafan" and J == 22 else chain_skeleton(J)


def random_batch(model_cfg, B: int, T: int, seed: int = 0) -> dict:
    """NumPy batch of the train step's keys: rotation inputs of random poses, 1/8 masked."""
    from posebert_jax.maths.np_rotations import rotvec_to_rotmat
    rng = np.random.default_rng(seed)
    J = model_cfg.num_joints
    R = rotvec_to_rotmat(rng.normal(0, 0.5, (B, T, J, 3))).astype(np.float32)
    inputs = R[..., :, :2].reshape(B, T, J * 6)
    if model_cfg.input_dim > J * 6:
        inputs = np.concatenate([inputs, rng.normal(size=(B, T, model_cfg.input_dim - J * 6))], -1)
    return {"inputs": inputs.astype(np.float32),
            "mask": (rng.random((B, T)) > 0.125).astype(np.float32),
            "valid": np.ones((B, T), np.float32), "target_rotmats": R}


def _smooth_sequence(rng, J: int, n: int, name: str, split: str) -> dict:
    """n frames of J joints rotating smoothly (random sines per axis), a slow random-walk root."""
    from posebert_jax.maths.np_rotations import rotvec_to_rotmat
    t = np.arange(n)[:, None, None]
    rv = 0.5 * np.sin(rng.uniform(0.02, 0.2, (1, J, 3)) * t + rng.normal(size=(1, J, 3)))
    return dict(name=name, split=split, clip=f"{name}.bvh", rotmats=rotvec_to_rotmat(rv),
                root_translation=np.cumsum(rng.normal(0, 0.01, (n, 3)), 0))


def synthetic_store(path: Path, J: int, train_split: str, *, name: str = "bench",
                    lengths: tuple[int, int] = (3000, 2000)) -> Path:
    """A store of two smooth random J-joint sequences (train_split, then "val") on
    `chain_skeleton(J)`, for benchmarks that need data but no real clips."""
    from posebert_jax.data.store import write_store
    rng = np.random.default_rng(0)
    seqs = [_smooth_sequence(rng, J, lengths[0], "s0", train_split),
            _smooth_sequence(rng, J, lengths[1], "s1", "val")]
    return write_store(path, name=name, skeleton=chain_skeleton(J), fps=30, source="synthetic",
                       sequences=seqs)


def synthetic_lafan_store(path: Path, frames: int = 10_000, seed: int = 0) -> Path:
    """A LAFAN-sized store (the LAFAN1 tree, `frames` frames of smooth random rotations in two
    "train" sequences of 65% and 35%)."""
    from posebert_jax.data.store import write_store
    rng = np.random.default_rng(seed)
    n0 = int(frames * 0.65)
    seqs = [_smooth_sequence(rng, 22, n0, "synthetic0", "train"),
            _smooth_sequence(rng, 22, frames - n0, "synthetic1", "train")]
    return write_store(path, name="synthetic_lafan", skeleton=lafan_skeleton(), fps=30,
                       sequences=seqs, source="synthetic")
