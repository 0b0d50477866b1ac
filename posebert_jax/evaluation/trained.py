"""What a trained work dir says about itself before its weights are read: the skeleton it was
trained on, whether another skeleton matches it, and which checkpoint a load will use.

The skeleton is read from `<workdir>/skeleton.json` when the run saved one, else from the
training store named in its config. Callers refuse a store or file whose hierarchy differs
(`skeleton_differences`) or cannot be compared, before any model work.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from posebert_jax.maths.skeleton import Skeleton

__all__ = ["SKELETON_FILE", "SkeletonMismatch", "skeleton_differences", "check_same_skeleton", "trained_skeleton",
           "chosen_checkpoint"]

SKELETON_FILE = "skeleton.json"


class SkeletonMismatch(ValueError):
    """A store or motion file whose kinematic tree is not the model's (names both sides)."""


def skeleton_differences(a: Skeleton, b: Skeleton, *, offsets: bool = True,
                         atol: float = 1e-6) -> list[str]:
    """What differs between two skeletons (a the model's, b the other): joint count, the joints
    whose name, parent or rest offset (unless offsets=False: the hierarchy alone) differ (named,
    at most five of each), units. Empty when they describe the same tree."""
    if a.num_joints != b.num_joints:
        return [f"{b.num_joints} joints, the model has {a.num_joints}"]
    out = []
    idx = [j for j in range(a.num_joints) if a.names[j] != b.names[j]]
    if idx:
        out.append("joint names differ at " + ", ".join(
            f"{j} ({b.names[j]!r} vs the model's {a.names[j]!r})" for j in idx[:5])
            + (f" and {len(idx) - 5} more" if len(idx) > 5 else ""))
    idx = [j for j in range(a.num_joints) if a.parents[j] != b.parents[j]]
    if idx:
        out.append("parents differ at " + ", ".join(
            f"{a.names[j]!r} ({b.parents[j]} vs the model's {a.parents[j]})" for j in idx[:5])
            + (f" and {len(idx) - 5} more" if len(idx) > 5 else ""))
    if not offsets:
        return out
    oa, ob = np.asarray(a.offsets, np.float64), np.asarray(b.offsets, np.float64)
    if a.units != b.units:
        out.append(f"units {b.units!r} vs the model's {a.units!r}")
    else:
        idx = [j for j in range(a.num_joints) if not np.allclose(oa[j], ob[j], atol=atol)]
        if idx:
            out.append("rest offsets differ at " + ", ".join(
                f"{a.names[j]!r} (max {np.abs(oa[j] - ob[j]).max():.3g})" for j in idx[:5])
                + (f" and {len(idx) - 5} more" if len(idx) > 5 else ""))
    return out


def check_same_skeleton(model_skeleton: Skeleton, model_source, other: Skeleton, other_source,
                        *, read_from=None) -> None:
    """SkeletonMismatch naming both sources (and where the model's skeleton was read) and what
    differs, unless the two trees are equal."""
    diff = skeleton_differences(model_skeleton, other)
    if diff:
        where = f" (read from {os.fspath(read_from)})" if read_from else ""
        raise SkeletonMismatch(f"{os.fspath(other_source)}: its skeleton is not the one the model "
                               f"{os.fspath(model_source)} was trained on{where}: "
                               + "; ".join(diff))


def trained_skeleton(workdir, cfg) -> tuple[Skeleton | None, str]:
    """(the skeleton the run was trained on, where it was read) or (None, why it is unknown):
    the work dir's own skeleton.json, else the training store's."""
    from posebert_jax.data.store import MotionStore
    saved = Path(workdir) / SKELETON_FILE
    if saved.is_file():
        from posebert_jax.common.files import read_json
        try:
            return Skeleton.from_dict(read_json(saved)), str(saved)
        except (ValueError, KeyError, TypeError) as e:
            return None, f"{saved} is not a valid skeleton ({e})"
    try:
        return MotionStore.open(cfg.data.store).skeleton, str(cfg.data.store)
    except Exception as e:  # moved, damaged, unreadable: the caller decides whether it needs it
        return None, (f"the work dir saves no {SKELETON_FILE} and its training store "
                      f"{cfg.data.store} cannot be read ({e})")


def chosen_checkpoint(workdir, *, best: bool = True) -> dict:
    """{"checkpoint": "best" | "last", "step": N} of the checkpoint `load_trained(workdir,
    best=best)` restores: the newest intact best/ one, else (or when best=False) the newest
    intact one of checkpoints/."""
    from posebert_jax.training.checkpoint import CheckpointError, RunCheckpointer, verify
    ckpt = RunCheckpointer(workdir, read_only=True)
    use_best = best and bool(ckpt.steps(best=True))
    for step in reversed(ckpt.steps(best=use_best)):
        try:
            verify(ckpt.folder(step, best=use_best))
        except CheckpointError:
            continue
        return {"checkpoint": "best" if use_best else "last", "step": int(step)}
    return {"checkpoint": "best" if use_best else "last", "step": None}
