"""refine's finishing knobs tuned on validation: the staged pipeline equals the whole one, the
search scores what it says in the order it says, and the test split is refused."""
import dataclasses

import numpy as np
import pytest
from motion_fixtures import TINY_SKELETON, smooth_motion
from scipy.spatial.transform import Rotation
from test_refine import _identity_model

from posebert_jax.evaluation import metrics
from posebert_jax.evaluation.baseline_tuning import _positions
from posebert_jax.inference.refine import (RefineOptions, finish_refine, model_stage,
                                           refine_rotmats)
from posebert_jax.inference.refine_tuning import (BUDGET, SEARCH, coordinate_search, objective,
                                                  stages, tune_finishing)

J = TINY_SKELETON.num_joints


def _noisy(rng, R, std):
    rv = rng.normal(0, std, R.shape[:2] + (3,))
    return (R @ Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(R.shape)).astype(
        np.float32)


def _error_models():
    def gauss(s):
        return lambda rng, R: (_noisy(rng, R, s), np.ones(len(R), bool))

    def gaps(rng, R):
        m = np.ones(len(R), bool)
        m[30:60] = False
        return _noisy(rng, R, 0.03), m
    return {"gauss 0.02": gauss(0.02), "gauss 0.08": gauss(0.08), "gaps": gaps}


def _clips():
    rng = np.random.default_rng(0)
    return [smooth_motion(rng, n, J, speed=0.05)[0].astype(np.float32) for n in (120, 90)]


@pytest.mark.parametrize("opts", [
    RefineOptions(),
    RefineOptions(low_sg_window=21, low_sg_order=5, high_sg_window=7, high_sg_order=1,
                  smooth_above=0.06, low_noise_sg_weight=0.7, blend_start=2.0, blend_end=3.0),
    RefineOptions(noise_fallback=False)])
def test_the_staged_pipeline_is_refine_rotmats(opts):
    """finish_refine(model_stage(x)) is refine_rotmats(x) bit for bit, for any finishing knobs
    (so the search scores exactly what refine does)."""
    R = _clips()[0]
    rng = np.random.default_rng(3)
    noisy = _noisy(rng, R, 0.05)
    vis = np.ones(len(R), bool)
    vis[40:75] = False                        # a long gap for the blend
    model = _identity_model(window=16)
    whole, info = refine_rotmats(model, noisy, vis, opts)
    staged, info2 = finish_refine(model_stage(model, noisy, vis, opts), opts)
    np.testing.assert_array_equal(whole, staged)
    assert {k: v for k, v in info.items() if "ms" not in k and "seconds" not in k} == \
        {k: v for k, v in info2.items() if "ms" not in k and "seconds" not in k}


def test_the_search_order_budget_and_best_on_a_hand_objective():
    """A separable objective with a known minimum among the candidates: the start first, each
    group in turn (the others at the best so far), exactly `budget` distinct trials."""
    groups = [(("a",), ((1,), (3,), (2,))), (("b", "c"), ((0, 0), (5, 1))), (("d",), ((7,),))]
    target = {"a": 3, "b": 5, "c": 1, "d": 0}
    f = lambda k: sum((k[n] - target[n]) ** 2 for n in target)  # noqa: E731
    start = {"a": 0, "b": 0, "c": 0, "d": 0}
    res = coordinate_search(groups, f, start, budget=10)
    assert res["best"] == target and res["score"] == 0
    scored = [k for k, _ in res["trials"]]
    assert scored[0] == start
    # a=1, a=3 (best so far), a=2 (worse), then b,c at a=3: (0, 0) is the start's (not rescored)
    assert scored[1:4] == [{**start, "a": 1}, {**start, "a": 3}, {**start, "a": 2}]
    assert scored[4] == {"a": 3, "b": 5, "c": 1, "d": 0}
    assert scored[5] == {"a": 3, "b": 5, "c": 1, "d": 7}
    assert len(scored) == 6                    # every distinct candidate, fewer than the budget
    assert [s for _, s in res["trials"]] == [f(k) for k in scored]
    short = coordinate_search(groups, f, start, budget=3)
    assert len(short["trials"]) == 3 and short["best"] == {**start, "a": 3}
    with pytest.raises(ValueError, match="budget"):
        coordinate_search(groups, f, start, budget=0)
    with pytest.raises(ValueError, match="no value"):
        coordinate_search(groups, f, {"a": 0}, budget=5)


def test_tuning_refuses_the_test_split():
    with pytest.raises(ValueError, match="test split"):
        tune_finishing([_identity_model()], _clips(), TINY_SKELETON, _error_models(),
                       split="test")


def test_tune_finishing_scores_each_trial_as_refine_does():
    """Every trial's score is the objective recomputed independently (refine_rotmats with those
    knobs, MPJPE by FK); the best is no worse than the defaults; exactly the budget is used."""
    model = _identity_model(window=16)
    clips, ems = _clips(), _error_models()
    res = tune_finishing([model], clips, TINY_SKELETON, ems, split="val", draws=1, budget=4)
    assert len(res["trials"]) == 4 and res["split"] == "val"
    assert res["score"] <= res["default_score"]
    assert res["trials"][0][0] == {n: getattr(RefineOptions(), n) for g, _ in SEARCH for n in g}
    for knobs, score in (res["trials"][0], res["trials"][-1]):
        opts = dataclasses.replace(RefineOptions(), **knobs)
        logs = []
        for name, make in ems.items():
            for k, clean in enumerate(clips):
                noisy, vis = make(np.random.default_rng(k), clean)
                out, _ = refine_rotmats(model, noisy, vis, opts)
                pe = metrics.mpjpe(_positions(out, TINY_SKELETON),
                                   _positions(clean, TINY_SKELETON), reduce=False)
                logs.append(np.log1p(1000 * pe.mean()))
        assert score == pytest.approx(float(np.mean(logs)), rel=1e-9)


def test_the_objective_prefers_the_better_filter():
    """Gaussian 0.02 rad on smooth motion: SG of the input over a wider window (21, 5) beats the
    unsmoothed input, and the objective says so."""
    model = _identity_model(window=16)
    staged = stages([model], _clips(), TINY_SKELETON, {"g": _error_models()["gauss 0.02"]},
                    draws=1)
    keep = objective(staged, TINY_SKELETON, RefineOptions(keep_below=1.0, blend_below=2.0,
                                                          smooth_above=3.0))
    smooth = objective(staged, TINY_SKELETON, RefineOptions(
        keep_below=0.0, blend_below=1e-6, smooth_above=3.0, low_sg_window=21, low_sg_order=5))
    assert smooth < keep


def test_the_search_budget_matches_the_baselines():
    from posebert_jax.evaluation.baseline_tuning import TRIAL_BUDGET
    assert BUDGET == TRIAL_BUDGET
    assert 1 + sum(len(c) for _, c in SEARCH) <= BUDGET  # every candidate gets scored
    # the search moves only knobs that act after the model (one model run per clip)
    assert {n for g, _ in SEARCH for n in g} <= set(RefineOptions.FINISHING)
