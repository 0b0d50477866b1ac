"""Skeleton animations a person can watch: panels of joint positions drawn side by side, frame
by frame, into a GIF (Pillow) or an MP4 (matplotlib's ffmpeg writer, when ffmpeg is installed).

    render([[Panel("ground truth", P_gt, parents), Panel("PoseBERT", P_pb, parents)]], "a.gif")

`task_clips` is the material of the reports' animation: a few seconds of one sequence under
both tasks (denoise, fill), with the ground truth, the input, Savitzky-Golay and PoseBERT.
"""
from __future__ import annotations

import dataclasses
import io
import shutil
from pathlib import Path
from typing import Sequence

import numpy as np

from posebert_jax.common.files import atomic_write

__all__ = ["Panel", "render", "render_task_clips", "task_clips", "ANIMATION_METHODS"]

_AXES = {"x": 0, "y": 1, "z": 2}
# The oblique view: turned this far about the up axis, so depth shows as sideways motion.
_VIEW_DEG = 30.0
ANIMATION_METHODS = (("gt", "ground truth"), ("input", "input"), ("savgol", "Savitzky-Golay"),
                     ("posebert", "PoseBERT"))


@dataclasses.dataclass(frozen=True)
class Panel:
    """One drawn skeleton: a title, (F, J, 3) joint positions and the J parents (-1: root)."""
    title: str
    positions: np.ndarray
    parents: Sequence[int]

    def __post_init__(self):
        P = np.asarray(self.positions, np.float64)
        if P.ndim != 3 or P.shape[-1] != 3 or len(P) == 0:
            raise ValueError(f"animation.Panel {self.title!r}: positions must be (F, J, 3) with "
                             f"F >= 1, got {P.shape}")
        if len(self.parents) != P.shape[1]:
            raise ValueError(f"animation.Panel {self.title!r}: {len(self.parents)} parents for "
                             f"{P.shape[1]} joints")
        if not np.all(np.isfinite(P)):
            raise ValueError(f"animation.Panel {self.title!r}: positions hold NaN / inf")
        object.__setattr__(self, "positions", P)
        object.__setattr__(self, "parents", tuple(int(p) for p in self.parents))


def _project(P: np.ndarray, up_axis: str) -> np.ndarray:
    """(..., 3) -> (..., 2): (oblique horizontal, up)."""
    up = _AXES[up_axis]
    a, b = [i for i in range(3) if i != up]
    t = np.radians(_VIEW_DEG)
    return np.stack([np.cos(t) * P[..., a] + np.sin(t) * P[..., b], P[..., up]], -1)


def _frames_of(rows) -> int:
    return min(len(p.positions) for row in rows for p in row)


def render(rows: Sequence[Sequence[Panel]], path, *, fps: float = 30.0, up_axis: str = "y",
           title: str | None = None, panel_inches: float = 2.2, dpi: int = 72,
           first_frame: int = 0, overwrite: bool = True) -> dict:
    """Draws `rows` of panels (a grid; fixed axes, one scale for all, each centred on its clip)
    for the frames all panels have, into `path` (.gif, or .mp4 when ffmpeg is on PATH). Each
    image carries its frame number (counted from `first_frame`), so a still stretch of motion
    still gives one image per frame (GIF writers merge identical ones).
    Returns {"path", "frames", "size": (width, height) pixels, "fps"}."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"{path}: an animation is written as .gif or .mp4, not {suffix or 'no suffix'!r}")
    if suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise RuntimeError(f"{path}: writing .mp4 needs ffmpeg on PATH; ask for a .gif instead")
    if up_axis not in _AXES:
        raise ValueError(f"animation.render: up_axis must be x, y or z, got {up_axis!r}")
    rows = [list(r) for r in rows if len(r)]
    if not rows:
        raise ValueError("animation.render: nothing to draw (no panels)")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"animation.render: fps must be > 0, got {fps}")
    n = _frames_of(rows)
    ncols = max(len(r) for r in rows)
    # one scale for every panel (each centred on its own clip), so sizes and motion compare
    half = 0.55 * max(max(float(np.ptp(_project(p.positions[:n], up_axis).reshape(-1, 2), 0).max())
                          for row in rows for p in row), 1e-6)

    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection

    fig = Figure(figsize=(panel_inches * ncols, panel_inches * 1.15 * len(rows) + (0.3 if title else 0)),
                 dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    axes = fig.subplots(len(rows), ncols, squeeze=False)
    artists = []  # (projected (F, J, 2), (bones, 2) joint pairs, bone collection, joint dots)
    for i, row in enumerate(rows):
        for j in range(ncols):
            ax = axes[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j >= len(row):
                ax.set_axis_off()
                continue
            p = row[j]
            Q = _project(p.positions[:n], up_axis)
            lo, hi = Q.reshape(-1, 2).min(0), Q.reshape(-1, 2).max(0)
            mid = (lo + hi) / 2
            ax.set_xlim(mid[0] - half, mid[0] + half)
            ax.set_ylim(mid[1] - half, mid[1] + half)
            ax.set_aspect("equal")
            ax.set_title(p.title, fontsize=8)
            # one collection of bones per panel, animated: left out of the background and drawn
            # over it frame by frame (blitting)
            pairs = np.array([(par, c) for c, par in enumerate(p.parents) if par >= 0], int).reshape(-1, 2)
            bones = LineCollection([], colors="C0" if "PoseBERT" in p.title else "k", linewidths=1.6,
                                   animated=True)
            ax.add_collection(bones)
            dots = ax.plot([], [], "o", color="C3", ms=1.5, animated=True)[0]
            artists.append((Q, pairs, bones, dots))
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    counter = fig.text(0.005, 0.005, "", fontsize=7, color="0.3", ha="left", va="bottom",
                       animated=True)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    frames = []
    for f in range(n):
        canvas.restore_region(background)
        counter.set_text(f"frame {first_frame + f}  ({(first_frame + f) / fps:.2f} s)")
        fig.draw_artist(counter)
        for Q, pairs, bones, dots in artists:
            bones.set_segments(Q[f][pairs])                    # (bones, 2 ends, 2)
            bones.axes.draw_artist(bones)
            dots.set_data(Q[f, :, 0], Q[f, :, 1])
            dots.axes.draw_artist(dots)
        frames.append(np.asarray(canvas.buffer_rgba())[..., :3].copy())
    h, w = frames[0].shape[:2]
    if suffix == ".gif":
        atomic_write(path, _gif_bytes(frames, fps), overwrite=overwrite)
    else:
        atomic_write(path, lambda tmp: _write_mp4(frames, fps, tmp), overwrite=overwrite)
    return {"path": str(path), "frames": n, "size": (w, h), "fps": float(fps)}


def _gif_bytes(frames, fps: float) -> bytes:
    from PIL import Image
    # one palette for every frame (from the first): quick, and a still part stays still
    first = Image.fromarray(frames[0]).quantize(colors=64)
    imgs = [first] + [Image.fromarray(f).quantize(palette=first, dither=Image.Dither.NONE)
                      for f in frames[1:]]
    buf = io.BytesIO()
    imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:],
                 duration=max(int(round(1000.0 / fps)), 10), loop=0, disposal=1)
    return buf.getvalue()


def _write_mp4(frames, fps: float, tmp: str) -> None:
    import subprocess
    h, w = frames[0].shape[:2]
    # libx264 wants even sizes: pad by one pixel where needed
    cmd = ["ffmpeg", "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24",
           "-s", f"{w}x{h}", "-r", f"{fps}", "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2",
           "-pix_fmt", "yuv420p", "-f", "mp4", tmp]
    data = b"".join(np.ascontiguousarray(f).tobytes() for f in frames)
    r = subprocess.run(cmd, input=data, capture_output=True)
    if r.returncode:
        raise RuntimeError(f"ffmpeg failed writing {tmp}: {r.stderr.decode(errors='replace')[-500:]}")


def task_clips(clean, root, skeleton, model=None, *, predict_fn=None, window: int = 16,
               seconds: float = 4.0, fps: float = 30.0, seed: int = 0,
               savgol: dict | None = None) -> dict:
    """The reports' animation material: the first `seconds` of one clean (N, J, 3, 3) sequence
    under the denoise and fill tasks -> {"rows": {task: {method: (F, J, 3)}}, "parents", "fps"}
    (methods: ANIMATION_METHODS; positions by forward kinematics, root at the origin). The model:
    a `SequenceModel`, or predict_fn + window as `evaluate_sequences` takes them; none: no
    PoseBERT column. savgol: {task: {"window", "order"}}, the tuned Savitzky-Golay of each task
    (`baseline_tuning.params_for`; default (9, 2))."""
    from posebert_jax.evaluation.evaluate import (DENOISE, FILL, evaluate_sequences,
                                                  positions_from_rotmats)
    n = max(int(round(seconds * fps)), 2)
    clean = np.asarray(clean[:n], np.float32)
    root = np.zeros((len(clean), 3), np.float32) if root is None else np.asarray(root[:n], np.float32)
    has_model = model is not None or predict_fn is not None
    methods = ("input", "savgol") + (("posebert",) if has_model else ())
    rows = {}
    for task in (DENOISE, FILL):
        sg = (savgol or {}).get(task.name) or {"window": 9, "order": 2}
        task = dataclasses.replace(task, seed=task.seed + seed)
        res = evaluate_sequences([clean], skeleton, task, model=model, predict_fn=predict_fn,
                                 window=window, roots=[root], savgol_window=sg["window"],
                                 savgol_order=sg["order"],
                                 methods=methods, return_outputs=True, full_metrics=False)
        rows[task.name] = {"gt": positions_from_rotmats(res["gt"][0], skeleton),
                           **{m: positions_from_rotmats(res["outputs"][m][0], skeleton)
                              for m in methods}}
    return {"rows": rows, "parents": list(skeleton.parents), "fps": float(fps)}


def render_task_clips(clips: dict, path, *, up_axis: str = "y", overwrite: bool = True) -> dict:
    """`task_clips`' material as one animation: a row per task, a column per method."""
    rows = []
    for task, by_method in clips["rows"].items():
        rows.append([Panel(f"{task}: {label}", by_method[m], clips["parents"])
                     for m, label in ANIMATION_METHODS if m in by_method])
    return render(rows, path, fps=clips.get("fps", 30.0), up_axis=up_axis, overwrite=overwrite,
                  title="ground truth, input, Savitzky-Golay, PoseBERT (rows: tasks)")
