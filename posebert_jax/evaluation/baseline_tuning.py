"""Fair baselines: Savitzky-Golay (window, order) and the median filter (window) tuned per error
model on a tuning split (validation), with the trial budget the model's own recipe got.

Budget: TRIAL_BUDGET = 20 scored candidates per baseline and error model. The studies that chose
the presets' recipe tried 15 variants (`experiments/lafan_levers.py`, the `lafan` preset) and 5
(`experiments/lafan_long_tasks.py`, `lafan_long`): 20 trials for one set of model knobs used
on every error model, against 20 per error model here (tests/test_baseline_tuning.py recounts
the studies, so a study that grows fails it until the budget follows).

Search (`lattice_search`): deterministic. The old fixed values first (SG (9, 2), median 5),
then, per polynomial order family, a golden-section search of the window (for one order the
error is unimodal in the window: variance falls, bias grows): a first look of a few trials at
every family's curve, then the rest of the budget narrows the best family's bracket; what is
left after that goes to the untried candidates nearest the best (e.g. the other order of its
pair).
Exactly min(budget, number of candidates) candidates are scored.

Score: MPJPE (mm) of forward-kinematics joint positions with the root at the origin over every
frame of the tuning sequences (the reports' metric); each error model's draws are made once and
shared by every trial. NumPy / SciPy only (the filters of `evaluation.baselines`).
"""
from __future__ import annotations

import dataclasses
import itertools
from typing import Callable, Sequence

import numpy as np

from posebert_jax.evaluation import baselines, metrics
from posebert_jax.maths.np_rotations import forward_kinematics

__all__ = ["TRIAL_BUDGET", "SG_WINDOWS", "SG_ORDERS", "MEDIAN_WINDOWS", "DEFAULTS", "METHODS",
           "Draws", "make_draws", "lattice_search", "score", "tune", "tune_error_models",
           "tune_on_store", "tune_knob", "check_tuning_split", "untuned", "params_for",
           "markdown_table", "DAMPINGS"]

TRIAL_BUDGET = 20
SG_WINDOWS = tuple(range(3, 62, 2))     # 0.1 - 2 s at 30 fps
SG_ORDERS = (0, 1, 2, 3, 4, 5)
MEDIAN_WINDOWS = tuple(range(3, 62, 2))
# The damped-velocity baseline's per-frame decay (`baselines.velocity_baseline`; 1.0 is constant
# velocity): 20 candidates, so its budget scores every one.
DAMPINGS = tuple(round(0.05 * i, 2) for i in range(1, 21))
# The values every report used before tuning; the search starts there.
DEFAULTS = {"savgol": {"window": 9, "order": 2}, "slerp_savgol": {"window": 9, "order": 2},
            "median": {"window": 5}, "damped_velocity": {"damping": 0.8}}


def _sg(noisy, mask, p):
    return baselines.savgol_baseline(noisy, mask, window=p["window"], order=p["order"])


def _slerp_sg(noisy, mask, p):
    return baselines.savgol_baseline(baselines.fill_slerp(noisy, mask), None,
                                     window=p["window"], order=p["order"])


def _median(noisy, mask, p):
    return baselines.median_filter_baseline(noisy, mask, window=p["window"])


# Orders 2k and 2k + 1 give the same filter away from the ends: one window curve per pair is
# searched, the other order of the pair is among the best's nearest candidates at the end.
_SG_FAMILIES = (1, 3, 5)
_FIRST_LOOK = 4  # trials per family before the budget goes to the most promising one
# method -> (names of its knobs, their candidate values, validity of a candidate, the filter,
# the orders whose window curves are searched)
METHODS: dict[str, tuple] = {
    "savgol": (("window", "order"), (SG_WINDOWS, SG_ORDERS), lambda w, o: o < w, _sg, _SG_FAMILIES),
    "slerp_savgol": (("window", "order"), (SG_WINDOWS, SG_ORDERS), lambda w, o: o < w, _slerp_sg,
                     _SG_FAMILIES),
    "median": (("window",), (MEDIAN_WINDOWS,), lambda w: True, _median, None),
}


@dataclasses.dataclass(frozen=True)
class Draws:
    """One error model's draws on the tuning sequences: per sequence the perturbed rotations,
    the visibility mask and the ground-truth joint positions (root at the origin)."""
    noisy: tuple
    masks: tuple
    gt_positions: tuple

    @property
    def frames(self) -> int:
        return int(sum(len(g) for g in self.gt_positions))


def _positions(rotmats, skeleton) -> np.ndarray:
    offsets = np.asarray(skeleton.offsets, np.float64).copy()
    offsets[0] = 0.0  # root at the origin: its orientation kept, its translation dropped
    return forward_kinematics(np.asarray(rotmats, np.float64), offsets, skeleton.parents)[1]


def make_draws(sequences, skeleton, perturb: Callable) -> Draws:
    """`perturb(i, clean (N, J, 3, 3)) -> (noisy, mask (N,))` on every sequence, once."""
    noisy, masks, gts = [], [], []
    for i, clean in enumerate(sequences):
        x, m = perturb(i, np.asarray(clean, np.float32))
        noisy.append(np.asarray(x, np.float32))
        masks.append(np.asarray(m))
        gts.append(_positions(clean, skeleton))
    if not gts:
        raise ValueError("baseline_tuning: no sequences to tune on")
    return Draws(tuple(noisy), tuple(masks), tuple(gts))


def score(draws: Draws, skeleton, method: str, params: dict) -> float:
    """MPJPE (mm, every frame of every sequence) of a baseline with `params` on `draws`."""
    fn = METHODS[method][3]
    err = [metrics.mpjpe(_positions(fn(x, m, params), skeleton), g, reduce=False)
           for x, m, g in zip(draws.noisy, draws.masks, draws.gt_positions)]
    return 1000.0 * float(np.concatenate(err).mean())


def lattice_search(axes: Sequence[Sequence], objective: Callable, *, budget: int, start,
                   valid: Callable = lambda *v: True, families: Sequence | None = None) -> dict:
    """Minimises `objective(*values)` over the valid points of the product of `axes` (the first:
    windows, ordered; a second one: orders), scoring exactly min(budget, number of valid points)
    of them (see the module docstring). families: the second axis' values whose window curves
    are searched (default: all of them).
    Returns {"best": values, "score", "trials": [(values, score), ...] in the order scored}."""
    if budget < 1:
        raise ValueError(f"baseline_tuning: the budget must be >= 1 trial, got {budget}")
    axes = [tuple(a) for a in axes]
    if not 1 <= len(axes) <= 2:
        raise ValueError("baseline_tuning: one axis (windows) or two (windows, orders)")
    windows, orders = axes[0], (axes[1] if len(axes) == 2 else (None,))
    pack = (lambda w, o: (w, o)) if len(axes) == 2 else (lambda w, o: (w,))
    if tuple(start) not in {pack(w, o) for w in windows for o in orders} or not valid(*start):
        raise ValueError(f"baseline_tuning: start {tuple(start)} is not a valid candidate")
    tried: dict[tuple, float] = {}

    def f(v):
        if v not in tried:
            tried[v] = float(objective(*v))
        return tried[v]

    f(tuple(start))
    fams = [o for o in (orders if families is None else families) if o in orders]
    cands = {o: [pack(w, o) for w in windows if valid(*pack(w, o))] for o in fams}
    brackets = {}
    for k, o in enumerate(fams):  # a first look at every family's curve ...
        share = min(_FIRST_LOOK, (budget - len(tried)) // (len(fams) - k))
        brackets[o] = _golden(cands[o], f, tried, len(tried) + share, 0, len(cands[o]) - 1)
    if fams:  # ... then the best one's bracket narrowed with what is left
        o = min(fams, key=lambda o: min((tried[v] for v in cands[o] if v in tried),
                                        default=float("inf")))
        _golden(cands[o], f, tried, budget, *brackets[o])
    if len(tried) < budget:  # what is left: the untried candidates nearest the best
        best = min(tried, key=lambda v: tried[v])
        bw, bo = windows.index(best[0]), (orders.index(best[1]) if len(axes) == 2 else 0)
        rest = sorted((pack(w, o) for w in windows for o in orders
                       if pack(w, o) not in tried and valid(*pack(w, o))),
                      key=lambda v: (abs(windows.index(v[0]) - bw)
                                     + (abs(orders.index(v[1]) - bo) if len(v) == 2 else 0), v))
        for v in rest[:budget - len(tried)]:
            f(v)
    order = list(tried)
    best = min(order, key=lambda v: (tried[v], order.index(v)))
    return {"best": best, "score": tried[best], "trials": [(v, tried[v]) for v in order]}


def _golden(cands: list, f: Callable, tried: dict, limit: int, lo: int, hi: int) -> tuple:
    """Discrete golden-section search of a unimodal curve over cands[lo:hi + 1] (ordered),
    scoring through `f` (which caches into `tried`) while len(tried) < limit; a bracket of 3
    is scored in full. Returns the bracket it got to."""
    if not cands:
        return 0, -1
    r = (5 ** 0.5 - 1) / 2
    while hi - lo > 2:
        a = hi - int(round(r * (hi - lo)))
        b = lo + int(round(r * (hi - lo)))
        if a >= b:
            a, b = (lo + hi) // 2, (lo + hi) // 2 + 1
        need = sum(cands[i] not in tried for i in (a, b))
        if len(tried) + need > limit:
            return lo, hi
        if f(cands[a]) <= f(cands[b]):
            hi = b
        else:
            lo = a
    for i in range(lo, hi + 1):
        if len(tried) >= limit:
            break
        f(cands[i])
    return lo, hi


def tune(draws: Draws, skeleton, method: str, *, budget: int = TRIAL_BUDGET) -> dict:
    """One baseline tuned on one error model's draws: {"params", "mpjpe" (its tuning score),
    "default": {"params", "mpjpe"}, "trials", "budget", "candidates"}."""
    if method not in METHODS:
        raise ValueError(f"baseline_tuning: unknown method {method!r}; known: {', '.join(METHODS)}")
    names, axes, valid, _, families = METHODS[method]
    default = DEFAULTS[method]
    res = lattice_search(axes, lambda *v: score(draws, skeleton, method, dict(zip(names, v))),
                         budget=budget, start=tuple(default[n] for n in names), valid=valid,
                         families=families)
    n_valid = sum(bool(valid(*v)) for v in itertools.product(*axes))
    return _entry(names, res, default, budget, n_valid, cast=int)


def _entry(names, res: dict, default: dict, budget: int, candidates: int, cast=lambda v: v) -> dict:
    """A tuned baseline's result from `lattice_search`'s (its first trial is the default)."""
    return {"params": dict(zip(names, (cast(v) for v in res["best"]))), "mpjpe": res["score"],
            "default": {"params": dict(default), "mpjpe": res["trials"][0][1]},
            "trials": len(res["trials"]), "budget": int(budget), "candidates": int(candidates),
            "scored": [[*map(cast, v), round(s, 3)] for v, s in res["trials"]]}


def tune_knob(name: str, values: Sequence, objective: Callable, *, default,
              budget: int = TRIAL_BUDGET) -> dict:
    """One knob of one baseline (an ordered axis of `values`, the error unimodal along it)
    tuned by `objective(value) -> MPJPE mm` from `default`: the entry `tune` returns, for a
    baseline whose score is not `score`'s every-frame MPJPE (e.g. the damped velocity scored on
    the h-th predicted frame)."""
    res = lattice_search((values,), objective, budget=budget, start=(default,))
    return _entry((name,), res, {name: default}, budget, len(values))


def tune_error_models(sequences, skeleton, error_models: dict, *, split: str,
                      methods=("savgol", "median"), budget: int = TRIAL_BUDGET) -> dict:
    """Every method tuned on every error model (name -> `perturb` as `make_draws` takes it) of
    the tuning `sequences` (named `split` in the result):
    {"split", "budget", "frames", "tuned": True, "error_models": {name: {method: tune(...)}}}."""
    out = {}
    frames = 0
    for name, perturb in error_models.items():
        d = make_draws(sequences, skeleton, perturb)
        frames = d.frames
        out[name] = {m: tune(d, skeleton, m, budget=budget) for m in methods}
    return {"split": split, "budget": int(budget), "frames": frames, "tuned": True,
            "error_models": out}


def check_tuning_split(split: str, where) -> None:
    """Refuses to tune on the test split (it is for the final report only)."""
    if split == "test":
        raise ValueError(f"{where}: tuning reads validation data, not the test split (it is "
                         "for the final report only)")


def tune_on_store(store, error_models: dict, *, split: str = "val", place: Callable | None = None,
                  exclude_clips: Sequence[str] = (), **kw) -> dict:
    """`tune_error_models` on a store's `split` (never the test split: that one is for the
    final report). place: (rotmats, root) -> (rotmats, root), the model's frame (its
    `SequenceModel.place`), applied before the draws as the evaluation does. exclude_clips:
    source clips left out (the cross-clip rows score all of test2.bvh, so their baselines are
    tuned without test2.bvh's validation part)."""
    check_tuning_split(split, store.path)
    ids = store.split_sequences(split, exclude_clips=exclude_clips)  # StoreError when none
    seqs = []
    for i in ids:
        rot = np.asarray(store.sequence_rotmats(i), np.float32)
        if place is not None:
            rot = place(rot, np.asarray(store.sequence_root_translation(i), np.float32))[0]
        seqs.append(rot)
    out = tune_error_models(seqs, store.skeleton, error_models, split=split, **kw)
    if exclude_clips:
        out["exclude_clips"] = list(exclude_clips)
    return out


def untuned(reason: str) -> dict:
    """The fixed defaults, for a store without a tuning split; `reason` says why."""
    return {"split": None, "budget": 0, "frames": 0, "tuned": False, "reason": reason,
            "error_models": {}}


def params_for(tuning: dict | None, error_model: str, method: str) -> dict:
    """The knobs to use for `method` under `error_model` (the defaults where not tuned)."""
    entry = ((tuning or {}).get("error_models", {}).get(error_model) or {}).get(method)
    return dict(entry["params"] if entry else DEFAULTS[method])


def markdown_table(tuning: dict) -> str:
    """The tuned values as a Markdown table (or one line saying they are the fixed defaults)."""
    if not tuning or not tuning.get("tuned"):
        why = (tuning or {}).get("reason", "no tuning was run")
        return (f"Baselines not tuned ({why}): Savitzky-Golay (9, 2), median window 5 "
                "everywhere.")
    methods = list(dict.fromkeys(m for e in tuning["error_models"].values() for m in e))
    names = {"savgol": "Savitzky-Golay (window, order)", "slerp_savgol": "slerp + SG (window, order)",
             "median": "median (window)", "damped_velocity": "damped velocity (damping)"}
    head = "| error model | " + " | ".join(f"{names.get(m, m)} | {m} {tuning['split']} MPJPE "
                                          "(untuned)" for m in methods) + " |"
    lines = [f"Baselines tuned per error model on the {tuning['split']!r} split "
             f"({tuning['frames']} frames), {tuning['budget']} scored candidates each (the "
             "trials the model's recipe got), from the old fixed values; MPJPE mm.", "", head,
             "|---|" + "---|---|" * len(methods)]
    for name, by in tuning["error_models"].items():
        cells = []
        for m in methods:
            t = by.get(m)
            if t is None:
                cells += ["", ""]
                continue
            p = tuple(t["params"].values())
            cells += [str(p if len(p) > 1 else p[0]),
                      f"{t['mpjpe']:.1f} ({t['default']['mpjpe']:.1f})"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
