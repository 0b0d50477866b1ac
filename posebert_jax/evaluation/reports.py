"""Reports of `tasks.run_tasks` results: report.json (every number), report.md (tables in the
paper's shape, the evaluation goals met or not) and plots (matplotlib, Agg backend):

    drop_curve.png      MPJPE vs frame-drop rate, PoseBERT and the baselines
    per_frame.png       per-frame MPJPE along a test sequence (noise + dropped frames shaded)
    future.png          MPJPE vs future horizon, from noisy and from clean observations
    skeleton_strip.png  input / PoseBERT / ground truth skeletons at a few missing frames
    animation.gif       a few seconds of the test split under both tasks (denoise, fill): ground
                        truth, input, Savitzky-Golay and PoseBERT side by side (`animation`), when
                        the results carry its material (`_plot["animation"]`, `animation.task_clips`)
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from posebert_jax.common.files import atomic_write
from posebert_jax.evaluation.baseline_tuning import markdown_table as tuning_table
from posebert_jax.evaluation.evaluate import format_table

REPORT_FILES = ("report.json", "report.md", "drop_curve.png", "per_frame.png", "future.png",
                "skeleton_strip.png", "animation.gif")
METHOD_STYLE = {  # label, colour, line style
    "posebert": ("PoseBERT", "C0", "-"), "nearest": ("nearest (input)", "C3", ":"),
    "input": ("input (nearest fill)", "C3", ":"), "slerp": ("slerp fill", "C2", "--"),
    "savgol": ("Savitzky-Golay", "C1", "-."), "median": ("median", "C4", "--"),
    "no_velocity": ("no velocity", "C3", ":"), "velocity": ("constant velocity", "C1", "-."),
    "damped_velocity": ("damped velocity", "C4", "--"),
    "interp": ("Interpolation", "C2", "--"), "zero_vel": ("Zero-Velocity", "C3", ":"),
}
_EXTRA_COLOURS = ("C5", "C6", "C8", "C9", "C7")


def style(method: str, extra=()) -> tuple[str, str, str]:
    """(label, colour, line style) of a method; a compared model (one of `extra`, the labels
    `tasks.merge_compared` added) gets its label, a colour of its own and a solid line."""
    if method in METHOD_STYLE:
        return METHOD_STYLE[method]
    i = list(extra).index(method) if method in extra else 0
    return method, _EXTRA_COLOURS[i % len(_EXTRA_COLOURS)], "-"


def compared_labels(res: dict) -> tuple[str, ...]:
    """The labels of the models compared beside PoseBERT (`evaluate --compare`)."""
    return tuple(c["label"] for c in res.get("compared", []))


# Harvey et al. 2020, official LAFAN1 test split (subject 5): L2P of the naive baselines.
PUBLISHED_L2P = {"interp": {5: 0.37, 15: 1.25, 30: 2.32}, "zero_vel": {5: 1.52, 15: 3.69, 30: 6.60}}


def _f(x, nd=1) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/m"
    return f"{x:.{nd}f}"


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


# ============================================================================================
# goals


def goals(res: dict) -> dict:
    """The evaluation goals (PoseBERT best on the drop curve and at every future horizon, its
    in-betweening L2P against Interpolation), each {"met": bool or None (not measurable),
    "detail": str}."""
    g = {}
    dc = res.get("drop_curve")
    if dc:
        others = ("nearest", "slerp", "savgol", "median")
        lost = [r["rate"] for r in dc if r.get("posebert") is None
                or r["posebert"] > min(r[m] for m in others if r.get(m) is not None)]
        g["drop_curve_best_at_every_rate"] = {
            "met": not lost, "detail": "best at every rate" if not lost else
            f"not best at rates {', '.join(f'{r:.0%}' for r in lost)}"}
    for key in ("future", "future_clean"):
        rows = res.get(key)
        if not rows:
            continue
        meas = [r for r in rows if r.get("posebert") is not None]
        lost = [r["horizon"] for r in meas if r["posebert"] > min(r["no_velocity"], r["velocity"])]
        nm = [r["horizon"] for r in rows if r.get("posebert") is None]
        # the goal is set against the task's own baselines (no / constant velocity); the damped one
        # is a stronger extra, reported beside
        damped = [r["horizon"] for r in meas if r.get("damped_velocity") is not None
                  and r["posebert"] > r["damped_velocity"]]
        detail = ("best at every measurable horizon" if not lost else
                  f"not best at horizons {lost}") + (f"; not measurable: {nm}" if nm else "") + (
                  f"; behind damped velocity at horizons {damped}" if damped else
                  ("; ahead of damped velocity too" if meas and any(
                      r.get("damped_velocity") is not None for r in meas) else ""))
        g[f"{key}_best_at_every_horizon"] = {"met": (not lost) if meas else None,
                                             "detail": detail}
    ib = res.get("inbetween")
    if ib:
        for r in ib:
            if r["length"] not in (15, 30):
                continue
            pb = r.get("posebert")
            ratio = None if pb is None else pb["l2p"] / r["interp"]["l2p"]
            g[f"inbetween_l2p_{r['length']}_le_0.45x_interp"] = {
                "met": None if ratio is None else ratio <= 0.45,
                "detail": "not measurable (window too short)" if ratio is None else
                f"PoseBERT / Interp L2P = {ratio:.2f}"}
    return g


# ============================================================================================
# markdown


def drop_table(rows, extra=()) -> str:
    cols = ("nearest", "slerp", "savgol", "median", "posebert") + tuple(extra)
    lines = ["| dropped | " + " | ".join(style(c, extra)[0] for c in cols) + " | PoseBERT gain | "
             "best |", "|---|" + "---|" * (len(cols) + 2)]
    for r in rows:
        vals = {c: r.get(c) for c in cols}
        best = min((v, c) for c, v in vals.items() if v is not None)[1]
        gain = (r.get("gain") or {}).get("posebert")
        lines.append(f"| {r['rate']:.0%} | " + " | ".join(_f(vals[c]) for c in cols)
                     + f" | {'n/m' if gain is None else f'{100 * gain:+.0f}%'} | "
                       f"{style(best, extra)[0]} |")
    return "\n".join(lines)


def future_table(rows, extra=()) -> str:
    cols = tuple(c for c in ("no_velocity", "velocity", "damped_velocity")
                 if any(r.get(c) is not None for r in rows)) + ("posebert",) + tuple(extra)
    lines = ["| horizon (frames) | " + " | ".join(style(c, extra)[0] for c in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for r in rows:
        lines.append(f"| {r['horizon']} | " + " | ".join(_f(r.get(c)) for c in cols) + " |")
    return "\n".join(lines)


def inbetween_table(rows, extra=()) -> str:
    """L2Q / L2P / NPSS / MPJPE per transition length; L2Q and NPSS as the benchmark's released
    code computes them, and with per-frame sign alignment beside them where the rows carry it."""
    lengths = [r["length"] for r in rows]
    methods = ("zero_vel", "interp", "posebert") + tuple(extra)
    keys = [("l2q", 2, "L2Q {}"), ("l2p", 2, "L2P {}"), ("npss", 4, "NPSS {}"),
            ("mpjpe", 1, "MPJPE {} (mm)")]
    if any("l2q_aligned" in (r.get(m) or {}) for r in rows for m in methods):
        keys += [("l2q_aligned", 2, "L2Q {} aligned"), ("npss_aligned", 4, "NPSS {} aligned")]
    head = "| method | " + " | ".join(name.format(n) for _, _, name in keys for n in lengths) + " |"
    lines = [head, "|---|" + "---|" * (len(keys) * len(lengths))]
    for m in methods:
        cells = []
        for key, nd, _ in keys:
            cells += [_f((r.get(m) or {}).get(key), nd) for r in rows]
        lines.append(f"| {style(m, extra)[0]} | " + " | ".join(cells) + " |")
    for m in ("zero_vel", "interp"):
        pub = PUBLISHED_L2P[m]
        cells = []
        for key, _, _ in keys:
            cells += [_f(pub.get(n), 2) if key == "l2p" and n in pub else "" for n in lengths]
        lines.append(f"| {METHOD_STYLE[m][0]} (published, official split) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def baseline_note(res: dict) -> str:
    """The filters' tuned values (`baseline_tuning`), and a warning when the scored split is the
    one they were tuned on (their numbers are then in-sample, flattering the baselines)."""
    t = res["baseline_tuning"]
    text = tuning_table(t)
    if t.get("tuned") and t.get("split") == res.get("split"):
        text += (f"\n\nThe scored split is the tuning split ({t['split']!r}): the filters' numbers "
                 "here are in-sample.")
    return text


def markdown(res: dict, title: str = "PoseBERT evaluation") -> str:
    out = [f"# {title}", ""]
    meta = res.get("meta", {})
    if meta:
        out += [", ".join(f"{k}: {v}" for k, v in meta.items()), ""]
    m = res.get("model")
    if m:
        out += [f"Model: window T={m['window']}, input {m['representation']}"
                f"{' (camera-centric)' if m['camera'] else ''}. Split {res.get('split')!r} "
                f"({res.get('num_frames')} frames). Errors: MPJPE in mm on forward-kinematics "
                "joint positions with the root at the origin; n/m = not measurable.", ""]
    extra = compared_labels(res)
    if extra:
        out += ["Compared beside PoseBERT, on the same inputs: " + "; ".join(
            f"{c['label']} = {c['source']}" + (f" (window T={c['model']['window']})"
                                               if c.get("model") else "")
            for c in res["compared"]) + ".", ""]
    g = goals(res)
    if g:
        out += ["## Goals", "", "| goal | met | detail |", "|---|---|---|"]
        out += [f"| {k} | {'n/m' if v['met'] is None else ('yes' if v['met'] else 'no')} | "
                f"{v['detail']} |" for k, v in g.items()]
        out.append("")
    if "baseline_tuning" in res:
        out += ["## Baselines", "", baseline_note(res), ""]
    tbl = {k: res[k] for k in ("denoise", "fill") if k in res}
    tbl.update({k: v for k, v in res.items() if k.endswith(("_denoise", "_fill")) and isinstance(v, dict)})
    if tbl:
        out += ["## Denoising and filling (whole sequences)", "", format_table(tbl, extra), "",
                "denoise: N(0, 0.05 rad) on every joint's axis-angle; fill: 30% of the frames "
                "dropped in blocks of 1-8, no noise.", ""]
    if res.get("drop_curve"):
        out += ["## Frame-drop curve (noise 0.05 rad, frames dropped at random)", "",
                drop_table(res["drop_curve"], extra), "", "![drop](drop_curve.png)", ""]
    for key, what in (("future", "noisy (0.05 rad) observations"), ("future_clean", "clean observations")):
        if res.get(key):
            info = res.get(f"{key}_info", {})
            out += [f"## Future prediction from {info.get('observed', '?')} {what}", "",
                    future_table(res[key], extra), "",
                    f"MPJPE (mm) of the h-th predicted frame over {info.get('windows', '?')} "
                    f"windows; damped velocity's damping per horizon: "
                    f"{info.get('damping') or 'not recorded'}. Not measurable with this model's "
                    f"window: {info.get('not_measurable') or 'none'}.", ""]
    if res.get("future") or res.get("future_clean"):
        out += ["![future](future.png)", ""]
    if res.get("inbetween"):
        info = res.get("inbetween_info", {})
        out += ["## In-betweening (LAFAN1 benchmark protocol, our test split)", "",
                inbetween_table(res["inbetween"], extra), "",
                f"{info.get('windows', '?')} windows; {info.get('protocol', '')}. The published "
                "rows are on the official split (subject 5, thousands of windows), ours on our "
                "test split: compare ratios, not values. Not measurable with this model's window: "
                f"{info.get('not_measurable') or 'none'}. L2Q / NPSS follow the benchmark's released "
                "code (no per-frame quaternion sign alignment); the `aligned` columns flip each "
                "frame's quaternions toward the ground truth's first, which can only lower them.", ""]
    if res.get("mpvpe"):
        mp = res["mpvpe"]
        out += ["## MPVPE (mm, body-model vertices)", "",
                "| task | " + " | ".join(k for k in mp if k not in ("vertices", "task")) + " |",
                "|---|" + "---|" * (len(mp) - 2),
                f"| {mp['task']} | " + " | ".join(_f(v) for k, v in mp.items()
                                                   if k not in ("vertices", "task")) + " |", ""]
    out += ["## Along a test sequence", "", "![per-frame](per_frame.png)", "",
            "![skeletons](skeleton_strip.png)", ""]
    if res.get("animation"):
        out += ["## Animation (denoise and fill rows: ground truth, input, Savitzky-Golay, "
                "PoseBERT)", "", f"![animation]({res['animation']['file']})", ""]
    return "\n".join(out)


# ============================================================================================
# plots


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_drop_curve(rows, path, extra=()) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    rates = [100 * r["rate"] for r in rows]
    for m in ("nearest", "slerp", "savgol", "median", "posebert") + tuple(extra):
        ys = [r.get(m) for r in rows]
        if all(y is None for y in ys):
            continue
        label, c, ls = style(m, extra)
        ax.plot(rates, [np.nan if y is None else y for y in ys], ls, color=c, marker="o", ms=3,
                lw=2.2 if m == "posebert" else 1.4, label=label)
    ax.set_xlabel("frames dropped (%)")
    ax.set_ylabel("MPJPE (mm)")
    ax.set_title("Noisy input (0.05 rad) with dropped frames")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_future(noisy, clean, path, extra=()) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), sharey=True)
    for ax, rows, what in ((axes[0], noisy, "noisy observations"), (axes[1], clean, "clean observations")):
        if not rows:
            ax.set_visible(False)
            continue
        hs = [r["horizon"] for r in rows]
        for m in ("no_velocity", "velocity", "damped_velocity", "posebert") + tuple(extra):
            ys = [np.nan if r.get(m) is None else r[m] for r in rows]
            if np.all(np.isnan(ys)):
                continue
            label, c, ls = style(m, extra)
            ax.plot(hs, ys, ls, color=c, marker="o", lw=2.2 if m == "posebert" else 1.4, label=label)
        ax.set_xlabel("horizon (frames, 30 fps)")
        ax.set_yscale("log")  # constant velocity blows up: a log axis keeps the others apart
        from matplotlib.ticker import FuncFormatter
        plain = FuncFormatter(lambda v, _: f"{v:g}")
        ax.yaxis.set_major_formatter(plain)
        ax.yaxis.set_minor_formatter(plain)
        ax.tick_params(axis="y", which="minor", labelsize=7)
        if all(r.get("posebert") is None for r in rows):
            what += "\n(PoseBERT: not measurable, window too short)"
        ax.set_title(what, fontsize=10)
        ax.set_xticks(hs)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("MPJPE of the h-th future frame (mm, log)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_per_frame(example, path, extra=()) -> None:
    plt = _plt()
    pf = example["per_frame"]
    fig, ax = plt.subplots(figsize=(9, 3.6))
    mask = np.asarray(pf["mask"])
    n = len(mask)
    for t in np.flatnonzero(mask == 0):
        ax.axvspan(t - 0.5, t + 0.5, color="0.88", lw=0)
    for m, ys in pf["mpjpe"].items():
        label, c, ls = style(m, extra)
        ax.plot(np.arange(n), ys, ls, color=c, lw=1.6 if m == "posebert" else 1.0, label=label)
    ax.set_xlim(0, n - 1)
    ax.set_xlabel("frame (30 fps); grey = dropped frames")
    ax.set_ylabel("MPJPE (mm)")
    ax.set_title(f"Test sequence: noise {pf['noise_std']} rad, {pf['drop']:.0%} of frames dropped")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=4, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_skeleton_strip(example, path, *, up_axis: str = "y") -> None:
    plt = _plt()
    st, parents = example["strip"], example["parents"]
    rows = [k for k in ("input", "posebert", "gt") if k in st]
    names = {"input": "input (nearest fill)", "posebert": "PoseBERT", "gt": "ground truth"}
    up = "xyz".index(up_axis)
    side = 0 if up != 0 else 2
    frames = st["frames"]
    allp = np.concatenate([np.asarray(st[k]) for k in rows])
    lo, hi = allp[..., [side, up]].min((0, 1)), allp[..., [side, up]].max((0, 1))
    pad = 0.08 * (hi - lo).max()
    fig, axes = plt.subplots(len(rows), len(frames), figsize=(1.6 * len(frames), 2.3 * len(rows)),
                             squeeze=False)
    for i, k in enumerate(rows):
        P = np.asarray(st[k])
        for j, f in enumerate(frames):
            ax = axes[i, j]
            for c, p in enumerate(parents):
                if p >= 0:
                    ax.plot(P[j, [p, c], side], P[j, [p, c], up], "-", color="C0" if k == "posebert"
                            else ("k" if k == "gt" else "C3"), lw=1.5)
            if k != "gt":  # ground truth ghosted behind each prediction
                G = np.asarray(st["gt"])
                for c, p in enumerate(parents):
                    if p >= 0:
                        ax.plot(G[j, [p, c], side], G[j, [p, c], up], "-", color="0.75", lw=1, zorder=0)
            ax.set_xlim(lo[0] - pad, hi[0] + pad)
            ax.set_ylim(lo[1] - pad, hi[1] + pad)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(f"frame {f}", fontsize=8)
            if j == 0:
                ax.set_ylabel(names[k], fontsize=8)
    fig.suptitle("Dropped noisy frames: input / PoseBERT / ground truth (grey: ground truth)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ============================================================================================
# writer


def write_report(res: dict, out_dir, *, title: str = "PoseBERT evaluation", force: bool = False,
                 up_axis: str = "y") -> Path:
    """Writes report.json, report.md and the plots into out_dir; returns report.md's path.
    Existing report files are an error unless force (nothing already written is lost)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    clash = [f for f in REPORT_FILES if (out / f).exists()]
    if clash and not force:
        raise FileExistsError(f"{out}: {', '.join(clash)} already exist; pass --force to replace them")
    example = res.get("_plot")
    data = {k: v for k, v in res.items() if k != "_plot"}
    data["goals"] = goals(data)
    if example is not None:
        data["per_frame_example"] = example["per_frame"]
        if example.get("animation") is not None:
            from posebert_jax.evaluation.animation import render_task_clips
            info = render_task_clips(example["animation"], out / "animation.gif", up_axis=up_axis)
            data["animation"] = {"file": "animation.gif", "frames": info["frames"],
                                 "fps": info["fps"], "size": list(info["size"])}
    atomic_write(out / "report.json", json.dumps(data, indent=2, default=_json_default) + "\n")
    extra = compared_labels(data)
    if data.get("drop_curve"):
        plot_drop_curve(data["drop_curve"], out / "drop_curve.png", extra)
    if data.get("future") or data.get("future_clean"):
        plot_future(data.get("future"), data.get("future_clean"), out / "future.png", extra)
    if example is not None:
        plot_per_frame(example, out / "per_frame.png", extra)
        plot_skeleton_strip(example, out / "skeleton_strip.png", up_axis=up_axis)
    atomic_write(out / "report.md", markdown(data, title) + "\n")
    return out / "report.md"
