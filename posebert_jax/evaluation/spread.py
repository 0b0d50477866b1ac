"""Numbers over several training seeds: mean and spread, and the rule that calls a win.

The spread is the range (max - min) over the seeds: with 3 seeds a standard deviation is a poor
estimate, and the range is what a reader can check against the per-seed numbers (the standard
deviation is kept beside it). A method wins a row only when its mean is the best and its margin
over the runner-up exceeds the larger spread of the two; otherwise the row is "within spread".
A deterministic baseline (the same number for every seed) has spread 0.

    rows = {"denoise": {"posebert": [21.4, 21.9, 21.1], "savgol": [24.9] * 3}}
    print(spread_table(rows, ("savgol", "posebert")))
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np

__all__ = ["summarise", "verdict", "format_cell", "spread_table", "gather"]


def summarise(values: Iterable) -> dict:
    """{"mean", "min", "max", "spread" (max - min), "std" (ddof 0), "n", "values"} of the finite
    values (None / NaN are left out and counted in "missing")."""
    given = list(values)
    finite = [float(v) for v in given if v is not None and math.isfinite(float(v))]
    out = {"n": len(finite), "values": finite, "missing": len(given) - len(finite)}
    if not finite:
        return {**out, "mean": None, "min": None, "max": None, "spread": None, "std": None}
    a = np.asarray(finite)
    return {**out, "mean": float(a.mean()), "min": float(a.min()), "max": float(a.max()),
            "spread": float(a.max() - a.min()), "std": float(a.std())}


def _as_summary(x) -> dict:
    return x if isinstance(x, dict) and "mean" in x else summarise(x)


def verdict(row: dict, *, lower_is_better: bool = True) -> dict:
    """The win rule on one row {method: values or summary}: {"best", "runner_up", "margin",
    "spread" (the larger of the two), "win" (margin > spread), "text"}."""
    s = {m: _as_summary(v) for m, v in row.items()}
    ranked = sorted((m for m in s if s[m]["mean"] is not None),
                    key=lambda m: s[m]["mean"] if lower_is_better else -s[m]["mean"])
    if not ranked:
        return {"best": None, "runner_up": None, "margin": None, "spread": None, "win": False,
                "text": "n/m"}
    best = ranked[0]
    if len(ranked) == 1:
        return {"best": best, "runner_up": None, "margin": None, "spread": s[best]["spread"],
                "win": False, "text": f"{best} (nothing to compare)"}
    second = ranked[1]
    margin = abs(s[best]["mean"] - s[second]["mean"])
    spread = max(s[best]["spread"], s[second]["spread"])
    win = margin > spread
    text = (f"{best} by {margin:.2f} > spread {spread:.2f}" if win else
            f"within spread ({best} vs {second}: {margin:.2f} <= {spread:.2f})")
    return {"best": best, "runner_up": second, "margin": margin, "spread": spread, "win": win,
            "text": text}


def format_cell(x, nd: int = 1) -> str:
    """"mean (min-max)", or the one value of a single seed; "n/m" when there is none."""
    s = _as_summary(x)
    if s["mean"] is None:
        return "n/m"
    if s["n"] == 1 or s["spread"] == 0:
        return f"{s['mean']:.{nd}f}"
    return f"{s['mean']:.{nd}f} ({s['min']:.{nd}f}-{s['max']:.{nd}f})"


def spread_table(rows: dict, methods: Sequence[str], *, names: dict | None = None, nd: int = 1,
                 lower_is_better: bool = True, first: str = "row", focus: str | None = None,
                 against: Sequence[str] | None = None) -> str:
    """A Markdown table: one line per row {method: values}, a column per method ("mean
    (min-max)"), the verdict of the win rule among all of them, and with `focus` (a method
    present in the rows) a second one: `focus` against the best of `against` (default: every
    other method; e.g. the baselines, leaving out other trained models)."""
    names = names or {}

    def judged(row):
        v = verdict(row, lower_is_better=lower_is_better)
        return v["text"].replace(str(v["best"]), names.get(v["best"], str(v["best"])), 1) \
            if v["best"] else v["text"]
    fname = names.get(focus, focus)
    what = "the best other" if against is None else "the best baseline"
    lines = [f"| {first} | " + " | ".join(names.get(m, m) for m in methods) + " | verdict |"
             + (f" {fname} vs {what} |" if focus else ""),
             "|---|" + "---|" * (len(methods) + 1 + bool(focus))]
    for label, row in rows.items():
        row = {m: row[m] for m in methods if m in row}
        cells = " | ".join(format_cell(row[m], nd) if m in row else "" for m in methods)
        line = f"| {label} | {cells} | {judged(row)} |"
        if focus:
            s = {m: _as_summary(v) for m, v in row.items()}
            others = [m for m in s if m != focus and s[m]["mean"] is not None
                      and (against is None or m in against)]
            if focus in s and others:
                key = (lambda m: s[m]["mean"]) if lower_is_better else (lambda m: -s[m]["mean"])
                line += f" {judged({focus: s[focus], min(others, key=key): s[min(others, key=key)]})} |"
            else:
                line += " n/m |"
        lines.append(line)
    return "\n".join(lines)


def gather(results: Sequence[dict], paths: dict) -> dict:
    """{row label: {method: [value per result]}} from one result dict per seed; `paths` maps a
    row label to {method: a path of keys / list indices into each result}. A missing entry of
    one seed is None (left out of its summary)."""
    def get(d, path):
        for k in path:
            try:
                d = d[k]
            except (KeyError, IndexError, TypeError):
                return None
        return d
    return {label: {m: [get(r, p) for r in results] for m, p in by.items()}
            for label, by in paths.items()}
