"""refine's finishing knobs (the noise fallback and its Savitzky-Golay filters) chosen on a
tuning split, never the test split.

The model runs once per (model, error model, draw, sequence) (`refine.model_stage`); each trial
re-runs only `refine.finish_refine`, so a trial costs filters and forward kinematics, not a model.

Objective: the mean over models, error models and draws of log(1 mm + MPJPE) on every frame
(FK positions, root at the origin): each error model counts alike whatever its scale (a 1%
gain at 10 mm weighs as much as one at 100 mm), and clean input (~0 mm) stays finite.

Search (`coordinate_search`): deterministic. The current defaults first, then each knob group's
candidates in turn with the other knobs at the best so far, scoring exactly min(budget, number
of distinct candidates) trials. BUDGET = 20, the trials each tuned baseline gets per error model
(`evaluation.baseline_tuning.TRIAL_BUDGET`): refine's one set of knobs, used on every error model,
gets no more than each baseline gets for each error model.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import numpy as np

from posebert_jax.evaluation import metrics
from posebert_jax.evaluation.baseline_tuning import TRIAL_BUDGET, _positions, check_tuning_split
from posebert_jax.inference.refine import RefineOptions, finish_refine, model_stage

__all__ = ["BUDGET", "SEARCH", "coordinate_search", "stages", "objective", "tune_finishing"]

BUDGET = TRIAL_BUDGET
# Knob groups in search order, each with its candidates besides the default. The SG candidates
# are the (window, order) the tuned baselines pick on the validation split's Gaussian and
# dropped-frame error models; the thresholds bracket the defaults.
SEARCH: tuple[tuple[tuple[str, ...], tuple[tuple, ...]], ...] = (
    (("low_sg_window", "low_sg_order"), ((21, 5), (17, 3), (25, 5), (13, 2), (29, 5), (15, 3))),
    (("high_sg_window", "high_sg_order"), ((13, 2), (7, 2), (17, 3), (11, 1))),
    (("smooth_above",), ((0.03,), (0.06,), (0.08,))),
    (("low_noise_sg_weight",), ((0.85,), (0.7,))),
    (("blend_below",), ((0.009,), (0.016,))),
    (("keep_below",), ((0.004,), (0.008,))),
)


def coordinate_search(groups: Sequence[tuple[tuple[str, ...], Sequence[tuple]]],
                      objective: Callable[[dict], float], start: dict, *, budget: int) -> dict:
    """Minimises objective(knobs) one group at a time: the start first, then every candidate
    of each group (the rest at the best so far), until `budget` trials have been scored.
    Returns {"best": knobs, "score", "trials": [(knobs, score), ...] in the order scored}."""
    if budget < 1:
        raise ValueError(f"refine_tuning: the budget must be >= 1 trial, got {budget}")
    for names, _ in groups:
        missing = [n for n in names if n not in start]
        if missing:
            raise ValueError(f"refine_tuning: the start has no value for {missing}")
    trials: list[tuple[dict, float]] = []
    seen: dict[tuple, float] = {}

    def f(knobs):
        key = tuple(sorted(knobs.items()))
        if key not in seen:
            seen[key] = float(objective(dict(knobs)))
            trials.append((dict(knobs), seen[key]))
        return seen[key]

    best, best_score = dict(start), f(start)
    for names, cands in groups:
        for values in cands:
            if len(trials) >= budget:
                break
            knobs = {**best, **dict(zip(names, values))}
            s = f(knobs)
            if s < best_score:
                best, best_score = knobs, s
    return {"best": best, "score": best_score, "trials": trials}


def stages(models, sequences, skeleton, error_models: dict, *, draws: int,
           options: RefineOptions = RefineOptions(), progress: Callable | None = None) -> list:
    """[(error model, ModelStage, ground-truth positions)] over models x error models x draws x
    sequences; the draw of (draw d, sequence k) is seeded 1000 d + k (refine_robustness's)."""
    gts = [_positions(s, skeleton) for s in sequences]
    out = []
    for model in models:
        for name, make in error_models.items():
            for d in range(draws):
                for k, clean in enumerate(sequences):
                    noisy, vis = make(np.random.default_rng(1000 * d + k), clean)
                    st = model_stage(model, np.asarray(noisy, np.float32), vis, options)
                    out.append((name, st, gts[k]))
                    if progress:
                        progress()
    return out


def objective(staged: list, skeleton, options: RefineOptions) -> float:
    """Mean of log(1 + MPJPE mm) of `finish_refine(options)` over the staged entries."""
    logs = []
    for _, st, gt in staged:
        out, _ = finish_refine(st, options)
        pe = metrics.mpjpe(_positions(out, skeleton), gt, reduce=False)
        logs.append(np.log1p(1000.0 * float(np.mean(pe))))
    return float(np.mean(logs))


def tune_finishing(models, sequences, skeleton, error_models: dict, *, split: str, draws: int = 2,
                   budget: int = BUDGET, base: RefineOptions = RefineOptions(),
                   progress: Callable | None = None) -> dict:
    """The finishing knobs searched on `split` (refused if it is the test split):
    {"split", "budget", "models", "error_models", "draws", "best", "score", "default_score",
    "trials"}; best: the knobs to put into RefineOptions."""
    check_tuning_split(split, "refine_tuning")
    staged = stages(models, sequences, skeleton, error_models, draws=draws, options=base,
                    progress=progress)
    start = {n: getattr(base, n) for names, _ in SEARCH for n in names}
    res = coordinate_search(SEARCH, lambda k: objective(staged, skeleton,
                                                        dataclasses.replace(base, **k)),
                            start, budget=budget)
    return {"split": split, "budget": int(budget), "models": len(models),
            "error_models": list(error_models), "draws": int(draws), "best": res["best"],
            "score": res["score"], "default_score": res["trials"][0][1],
            "trials": [[k, s] for k, s in res["trials"]]}
