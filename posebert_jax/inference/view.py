"""`posebert-jax view`: draw a motion file (and optionally a second one beside it) as a GIF / MP4.

    posebert-jax view clip_refined.npz --beside clip.npz --out clip.gif [--fps N] [--frames A:B]

Reads what the project reads and writes:
  .bvh: its hierarchy and motion (root path included);
  .npz with `joints3d` (F, J, 3) (optional `parents` (J,)), or `rotmats` (F, J, 3, 3) / `poses`
  (F, 3J) axis-angle with the skeleton in the file (`parents` (J,), `offsets` (J, 3)) or given
  with --skeleton (a .bvh whose hierarchy the rotations follow), optional `trans` (F, 3) and
  `fps`. Frames holding NaN / inf (missing frames of a refine input) show the last finite one.
With --beside, both are drawn for the frames both have, at one scale.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from posebert_jax.evaluation.animation import Panel, render
from posebert_jax.maths import np_rotations as npr

__all__ = ["ViewError", "load_panel", "view", "parse_frames", "add_view_arguments", "run_cli"]


class ViewError(ValueError):
    """A file that cannot be drawn; the message names it and the problem."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")


def parse_frames(text: str | None) -> slice:
    """"A:B" (either side may be empty) -> slice(A, B)."""
    if not text:
        return slice(None)
    a, sep, b = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return slice(int(a) if a.strip() else None, int(b) if b.strip() else None)
    except ValueError:
        raise ValueError(f"--frames: expected A:B (frame numbers, either may be empty), got {text!r}") from None


def _bvh_skeleton_motion(path: Path):
    from posebert_jax.formats.bvh import load_bvh
    try:
        return load_bvh(path, to_metres=True)
    except (OSError, ValueError) as e:
        raise ViewError(path, f"not a readable BVH file ({e})") from None


def _hold_missing(path, P: np.ndarray) -> np.ndarray:
    ok = np.all(np.isfinite(P), axis=tuple(range(1, P.ndim)))
    if not ok.any():
        raise ViewError(path, "no frame holds finite values")
    idx = np.where(ok, np.arange(len(P)), 0)
    idx = np.maximum.accumulate(idx)
    idx[:np.argmax(ok)] = np.argmax(ok)          # leading missing frames: the first finite one
    return P[idx]


def _npz_arrays(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as e:
        raise ViewError(path, f"not a readable .npz file ({e})") from None


def _float(path, key, a, shape_text: str, ndim: int) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in "fiu" or a.ndim != ndim:
        raise ViewError(path, f"{key} must be {shape_text} real numbers, got {a.dtype} {a.shape}")
    return a.astype(np.float64)


def _npz_positions(path: Path, arrays: dict, skeleton_file):
    """-> (positions (F, J, 3), parents, fps or None)."""
    fps = float(np.asarray(arrays["fps"]).reshape(-1)[0]) if "fps" in arrays else None
    parents = None
    if "parents" in arrays:
        parents = [int(p) for p in np.asarray(arrays["parents"]).reshape(-1)]
    if "joints3d" in arrays:
        P = _float(path, "joints3d", arrays["joints3d"], "(F, J, 3)", 3)
        if P.shape[-1] != 3:
            raise ViewError(path, f"joints3d must be (F, J, 3), got {P.shape}")
        if parents is not None and len(parents) != P.shape[1]:
            raise ViewError(path, f"parents has {len(parents)} entries for {P.shape[1]} joints")
        return _hold_missing(path, P), parents or [-1] * P.shape[1], fps
    if "rotmats" in arrays:
        R = _float(path, "rotmats", arrays["rotmats"], "(F, J, 3, 3)", 4)
        if R.shape[-2:] != (3, 3):
            raise ViewError(path, f"rotmats must be (F, J, 3, 3), got {R.shape}")
    elif "poses" in arrays:
        aa = _float(path, "poses", arrays["poses"], "(F, 3J) axis-angle", 2)
        if aa.shape[1] % 3:
            raise ViewError(path, f"poses must be (F, 3J) axis-angle, got {aa.shape}")
        R = npr.rotvec_to_rotmat(aa.reshape(len(aa), -1, 3))
    else:
        raise ViewError(path, f"no motion: expected 'joints3d', 'rotmats' or 'poses', found keys "
                              f"{sorted(arrays)}")
    J = R.shape[1]
    if "offsets" in arrays and parents is not None:
        offsets = _float(path, "offsets", arrays["offsets"], "(J, 3)", 2)
    elif skeleton_file is not None:
        sk, _ = _bvh_skeleton_motion(Path(skeleton_file))
        offsets, parents = sk.offsets, list(sk.parents)
    else:
        raise ViewError(path, "rotations without a skeleton: the file has no 'parents' + "
                              "'offsets'; pass --skeleton FILE.bvh with the hierarchy they follow")
    if offsets.shape != (J, 3) or len(parents) != J:
        raise ViewError(path, f"the skeleton ({len(parents)} parents, offsets {offsets.shape}) does "
                              f"not match the {J} joints of the rotations")
    trans = None
    if "trans" in arrays:
        trans = _float(path, "trans", arrays["trans"], "(F, 3)", 2)
        if trans.shape != (len(R), 3):
            raise ViewError(path, f"trans must be (F, 3) = ({len(R)}, 3), got {trans.shape}")
    R = _hold_missing(path, R)
    if trans is not None:
        trans = _hold_missing(path, trans)
    _, P = npr.forward_kinematics(R, offsets, parents, trans)
    return P, parents, fps


def load_panel(path, *, skeleton=None, frames: slice = slice(None)
               ) -> tuple[Panel, float | None, int]:
    """A motion file as one `Panel` (titled with its name), its frame rate (None: unknown) and
    the number of its first drawn frame."""
    path = Path(path)
    if not path.is_file():
        raise ViewError(path, "no such file")
    suffix = path.suffix.lower()
    if suffix == ".bvh":
        sk, motion = _bvh_skeleton_motion(path)
        _, P = npr.forward_kinematics(motion.rotmats.astype(np.float64), sk.offsets, sk.parents,
                                      motion.root_translation.astype(np.float64))
        parents, fps = list(sk.parents), motion.fps
    elif suffix == ".npz":
        P, parents, fps = _npz_positions(path, _npz_arrays(path), skeleton)
    else:
        raise ViewError(path, "not a motion file: expected .npz or .bvh")
    drawn = range(len(P))[frames]
    if len(drawn) == 0:
        raise ViewError(path, f"no frames in the range {frames.start}:{frames.stop} "
                              f"(the file has {len(P)})")
    return Panel(path.name, P[frames], parents), fps, drawn.start


def view(path, out, *, beside=None, skeleton=None, fps: float | None = None,
         frames: slice = slice(None), up_axis: str = "y", overwrite: bool = False) -> dict:
    """Draws `path` (and `beside` next to it) into `out` (.gif / .mp4); see the module docstring."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists; pass --force to replace it")
    if not out.parent.is_dir():  # before any drawing
        raise ViewError(out, f"the folder {out.parent} does not exist")
    if out.suffix.lower() not in (".gif", ".mp4"):
        raise ViewError(out, "the animation is written as .gif (or .mp4 with ffmpeg)")
    panels, rates, firsts = [], [], []
    for p in (path, beside):
        if p is not None:
            panel, rate, first = load_panel(p, skeleton=skeleton, frames=frames)
            panels.append(panel)
            rates.append(rate)
            firsts.append(first)
    rate = fps or next((r for r in rates if r), 30.0)
    first = firsts[0]
    return render([panels], out, fps=rate, up_axis=up_axis, overwrite=overwrite,
                  panel_inches=3.0, dpi=80, first_frame=first)


def add_view_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="a .npz (joints3d, or rotmats / poses with a skeleton) or .bvh")
    p.add_argument("--out", required=True, help="the animation: .gif (or .mp4 with ffmpeg)")
    p.add_argument("--beside", default=None, help="a second motion file drawn beside the first")
    p.add_argument("--skeleton", default=None, help="a .bvh whose hierarchy a rotations .npz "
                                                    "without parents / offsets follows")
    p.add_argument("--fps", type=float, default=None, help="frame rate (default: the file's, else 30)")
    p.add_argument("--frames", default=None, metavar="A:B", help="draw frames A to B-1 only")
    p.add_argument("--up", default="y", choices=("x", "y", "z"), help="the up axis (default: y)")
    p.add_argument("--force", action="store_true", help="replace --out if it exists")


def run_cli(args) -> int:
    import sys
    try:
        info = view(args.file, args.out, beside=args.beside, skeleton=args.skeleton, fps=args.fps,
                    frames=parse_frames(args.frames), up_axis=args.up, overwrite=args.force)
    except (ValueError, RuntimeError, FileExistsError) as e:   # ViewError is a ValueError
        if getattr(args, "verbose", False):
            raise
        print(f"posebert-jax view: error: {e}", file=sys.stderr)
        return 2
    w, h = info["size"]
    print(f"wrote {info['path']}: {info['frames']} frames, {w}x{h} px, {info['fps']:g} fps")
    return 0
