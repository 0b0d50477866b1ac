"""A study's results as the paper's kind of table: one row per point from its work dir, written to
`OUT/results.md` and `OUT/results.csv`, with the swept axis plotted to `OUT/results.png`."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from posebert_jax.common.files import atomic_write
from posebert_jax.sweeps.results import (LOG_FILE, RESULT_FILE, metric_rows, read_result,
                                         result_problem, score_workdir, trained_to_the_end,
                                         write_result)
from posebert_jax.sweeps.studies import Study, point_name

COLUMNS = ("label", "name", "status", "steps", "best_step", "best_val_loss", "denoise_mpjpe",
           "denoise_pa_mpjpe", "denoise_accel", "fill_mpjpe", "fill_missing_mpjpe", "fill_accel",
           "ms_per_step", "wall_seconds")


def _result_row(study: Study, point: dict, workdir: Path) -> dict:
    row = {c: None for c in COLUMNS}
    row.update(label=study.label(point), name=workdir.name, status="missing")
    problem = result_problem(workdir)
    if problem:  # the sweep runs such a point again
        row["status"] = f"damaged result ({problem})"
        return row
    if not (workdir / RESULT_FILE).exists():
        if (workdir / LOG_FILE).exists():
            row["status"] = "failed or running"
        vals = [r for r in metric_rows(workdir) if r.get("kind") == "val"]
        if vals:  # unfinished: how far it got (validation loss only; not scored yet)
            best = min(vals, key=lambda r: r["loss"])
            row.update(status=f"unfinished (step {vals[-1]['step']})", steps=vals[-1]["step"],
                       best_step=best["step"], best_val_loss=best["loss"])
        return row
    r = read_result(workdir)
    s = r.get("scores", {})
    den = s.get(f"{study.split}_denoise", {}).get("posebert", {})
    fil = s.get(f"{study.split}_fill", {}).get("posebert", {})
    row.update(status="done", steps=r.get("steps"), best_step=r.get("best_step"),
               best_val_loss=r.get("best_val_loss"), denoise_mpjpe=den.get("mpjpe"),
               denoise_pa_mpjpe=den.get("pa_mpjpe"), denoise_accel=den.get("accel"),
               fill_mpjpe=fil.get("mpjpe"), fill_missing_mpjpe=fil.get("mpjpe_missing"),
               fill_accel=fil.get("accel"), ms_per_step=r.get("ms_per_step"),
               wall_seconds=r.get("wall_seconds"))
    for split_task, key in ((f"{study.split}_denoise", "input_denoise_mpjpe"),
                            (f"{study.split}_fill", "input_fill_mpjpe")):
        row[key] = s.get(split_task, {}).get("input", {}).get("mpjpe")
    for split_task, key in ((f"{study.split}_denoise", "savgol_denoise_mpjpe"),
                            (f"{study.split}_fill", "savgol_fill_mpjpe")):
        row[key] = s.get(split_task, {}).get("savgol", {}).get("mpjpe")
    for col, v in study.paper.get(row["label"], {}).items():
        row[f"paper {col}"] = v
    return row


def collect_results(study: Study, out: str | Path, *, score_missing: bool = False) -> list[dict]:
    """One row per point (in the study's order) from the work dirs under `out`.

    score_missing: a dir trained to the end without a sweep result (a printed command run on a
    cluster) is scored now and gets its sweep_result.json.
    """
    out = Path(out)
    rows = []
    for p in study.points:
        wd = out / point_name(p)
        if score_missing and not (wd / RESULT_FILE).exists() and trained_to_the_end(wd):
            _score_only(study, wd, p)
        rows.append(_result_row(study, p, wd))
    return rows


def _score_only(study: Study, workdir: Path, point: dict) -> None:
    """The sweep result of a dir trained outside the sweep, from its metrics log and scores."""
    from posebert_jax.training.workdir import read_metrics
    cfg = json.loads((workdir / "config.json").read_text())
    hist = read_metrics(workdir)
    vals = [h for h in hist if h.get("kind") == "val"]
    best = min(vals, key=lambda h: h["loss"]) if vals else None
    write_result(workdir, {
        "name": workdir.name, "point": point, "steps": hist[-1]["step"] if hist else None,
        "best_step": best["step"] if best else None,
        "best_val_loss": best["loss"] if best else None,
        "last_val_loss": vals[-1]["loss"] if vals else None, "ms_per_step": None,
        "wall_seconds": None, "scores": score_workdir(workdir, splits=(study.split,)),
        "config_name": cfg.get("name")})


def _fmt(v, digits=1) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.{digits}f}" if abs(v) >= 0.01 or v == 0 else f"{v:.3g}"
    return str(v)


def format_markdown(study: Study, rows: list[dict]) -> str:
    """The paper-style table: one row per point, our metrics then the paper's numbers."""
    paper_cols = sorted({k for r in rows for k in r if k.startswith("paper ")},
                        key=lambda k: [k for r in rows for k in r].index(k))
    head = ["point", "steps", "best val loss", "denoise MPJPE", "denoise accel", "fill MPJPE",
            "fill MPJPE (missing)", "ms/step", "wall s", *paper_cols]
    lines = [f"Study `{study.name}` ({study.path}); {study.split} split, MPJPE in mm (root at the origin), "
             "best checkpoint by validation loss.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if r["status"] != "done":
            cells = ([r["label"], r["status"], _fmt(r["best_val_loss"], 4)]
                     + ["-"] * (len(head) - 3))
        else:
            cells = [r["label"], _fmt(r["steps"]), _fmt(r["best_val_loss"], 4),
                     _fmt(r["denoise_mpjpe"]), _fmt(r["denoise_accel"], 2), _fmt(r["fill_mpjpe"]),
                     _fmt(r["fill_missing_mpjpe"]), _fmt(r["ms_per_step"], 0),
                     _fmt(r["wall_seconds"], 0), *[_fmt(r.get(c)) for c in paper_cols]]
        lines.append("| " + " | ".join(cells) + " |")
    done = [r for r in rows if r["status"] == "done" and r.get("input_denoise_mpjpe") is not None]
    if done:
        r = done[0]
        lines += ["", f"Reference on the same {study.split} split: input denoise {_fmt(r['input_denoise_mpjpe'])}"
                      f" / fill {_fmt(r['input_fill_mpjpe'])} mm, Savitzky-Golay "
                      f"{_fmt(r['savgol_denoise_mpjpe'])} / {_fmt(r['savgol_fill_mpjpe'])} mm."]
    return "\n".join(lines) + "\n"


def write_tables(study: Study, rows: list[dict], out: str | Path) -> dict[str, Path]:
    """results.md, results.csv and (when an axis is swept and matplotlib exists) results.png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md = out / "results.md"
    atomic_write(md, format_markdown(study, rows))
    keys = list(dict.fromkeys(k for r in rows for k in r))
    csv_path = out / "results.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    paths = {"markdown": md, "csv": csv_path}
    png = plot_axis(study, rows, out / "results.png")
    if png:
        paths["plot"] = png
    return paths


def plot_axis(study: Study, rows: list[dict], path: Path) -> Path | None:
    """Denoise / fill MPJPE against the swept axis (categorical when its values are not numbers)."""
    axis = study.swept_axis()
    done = [(p, r) for p, r in zip(study.points, rows) if r["status"] == "done"]
    if not done:
        return None
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    xs = [p.get(axis) if axis else r["label"] for p, r in done]
    numeric = (axis is not None and len(set(xs)) == len(xs)  # repeated values: one tick a point
               and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs))
    if not numeric:
        xs = [r["label"] for _, r in done]
    pos = xs if numeric else list(range(len(xs)))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for key, lab in (("denoise_mpjpe", "denoise"), ("fill_mpjpe", "fill"),
                     ("fill_missing_mpjpe", "fill (missing frames)")):
        ys = [r[key] for _, r in done]
        if any(y is not None for y in ys):
            ax.plot(pos, [float("nan") if y is None else y for y in ys], "o-", label=lab)
    if not numeric:
        ax.set_xticks(pos, [str(x) for x in xs], rotation=30, ha="right", fontsize=7)
    elif len(set(xs)) > 2 and min(xs) > 0 and max(xs) / min(xs) >= 8:
        ax.set_xscale("log", base=2)
    ax.set_xlabel(axis if numeric else "point")
    ax.set_ylabel(f"{study.split} MPJPE (mm)")
    ax.set_title(study.name)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
