"""baseline_tuning: the search finds brute-force optima, scores exactly its budget, tunes on the
split it is given (never the test split), and the reports use and print the tuned values."""
import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.signal
from motion_fixtures import TINY_SKELETON, qr_orthonormalise, ref_fk, smooth_motion, write_tiny_store

from posebert_jax.data.masking import rotation_noise
from posebert_jax.evaluation import baseline_tuning as bt
from posebert_jax.evaluation import tasks
from posebert_jax.evaluation.evaluate import (DENOISE, FILL, TaskSpec, evaluate_sequences,
                                              make_task_input, random_drop_mask)

ROOT = Path(__file__).resolve().parents[1]
SK = TINY_SKELETON


def _draws(speed, noise, drop=0.0, lengths=(240, 180), seed=3):
    rng = np.random.default_rng(seed)
    seqs = [smooth_motion(rng, n, SK.num_joints, speed=speed)[0] for n in lengths]

    def perturb(i, clean):
        r = np.random.default_rng(100 + i)
        m = random_drop_mask(r, len(clean), drop) if drop else np.ones(len(clean), np.float32)
        return rotation_noise(r, clean, noise).astype(np.float32), m
    return seqs, bt.make_draws(seqs, SK, perturb)


def _reference_sg_mpjpe(seqs, draws, w, o):
    """Independent: scipy's savgol_filter on the 6D columns, QR back to rotations, loop FK."""
    off = SK.offsets.copy()
    off[0] = 0.0
    errs = []
    for clean, x in zip(seqs, draws.noisy):
        six = np.asarray(x, np.float64)[..., :, :2].reshape(len(x), SK.num_joints, 6)
        R = qr_orthonormalise(scipy.signal.savgol_filter(six, w, o, axis=0, mode="interp"))
        zero = np.zeros((len(x), 3))
        p = ref_fk(R, off, SK.parents, zero)
        g = ref_fk(np.asarray(clean, np.float64), off, SK.parents, zero)
        errs.append(np.linalg.norm(p - g, axis=-1).mean(-1))
    return 1000.0 * float(np.concatenate(errs).mean())


def test_savgol_tuning_finds_the_brute_force_optimum():
    seqs, d = _draws(speed=0.4, noise=0.05, lengths=(150,))
    grid = {(w, o): _reference_sg_mpjpe(seqs, d, w, o)
            for w in bt.SG_WINDOWS for o in bt.SG_ORDERS if o < w}
    best = min(grid, key=grid.get)
    assert best != (9, 2) and len(grid) > 5 * bt.TRIAL_BUDGET   # a real search, not the start
    res = bt.tune(d, SK, "savgol")
    assert res["trials"] == bt.TRIAL_BUDGET == len(res["scored"])
    assert (res["params"]["window"], res["params"]["order"]) == best
    assert res["mpjpe"] == pytest.approx(grid[best], rel=1e-4)
    assert res["default"]["mpjpe"] == pytest.approx(grid[(9, 2)], rel=1e-4)


@pytest.mark.parametrize("speed,noise,drop", [(0.05, 0.15, 0.5), (0.15, 0.05, 0.0),
                                              (0.4, 0.02, 0.5), (0.4, 0.15, 0.0)])
def test_tuning_is_near_the_whole_grid_optimum(speed, noise, drop):
    """Over the whole candidate grid (scored by brute force): the median's optimum exactly, SG's
    within 5% (20 of 171 candidates scored)."""
    _, d = _draws(speed, noise, drop)
    for method, tol in (("median", 0.0), ("savgol", 0.05)):
        names, axes, valid, *_ = bt.METHODS[method]
        full = [bt.score(d, SK, method, dict(zip(names, v)))
                for v in itertools.product(*axes) if valid(*v)]
        res = bt.tune(d, SK, method)
        assert res["mpjpe"] <= min(full) * (1 + tol) + 1e-9, method
        assert res["mpjpe"] <= res["default"]["mpjpe"]


@pytest.mark.parametrize("budget", [1, 2, 7, 20, 33])
def test_the_search_scores_exactly_its_budget_of_distinct_valid_candidates(budget):
    calls = []

    def objective(w, o):
        calls.append((w, o))
        return (w - 31) ** 2 + 10 * (o - 2) ** 2

    res = bt.lattice_search((bt.SG_WINDOWS, bt.SG_ORDERS), objective, budget=budget,
                            start=(9, 2), valid=lambda w, o: o < w, families=(1, 3, 5))
    assert len(calls) == budget == len(set(calls)) == len(res["trials"])
    assert all(o < w for w, o in calls) and calls[0] == (9, 2)
    assert res["score"] == min((w - 31) ** 2 + 10 * (o - 2) ** 2 for w, o in calls)
    if budget >= 20:
        assert res["best"] == (31, 2)


def test_a_space_smaller_than_the_budget_is_scored_whole():
    calls = []
    res = bt.lattice_search(((3, 5, 7),), lambda w: calls.append(w) or abs(w - 5), budget=20,
                            start=(7,))
    assert sorted(calls) == [3, 5, 7] and res["best"] == (5,)
    with pytest.raises(ValueError, match="budget"):
        bt.lattice_search(((3, 5),), lambda w: w, budget=0, start=(3,))
    with pytest.raises(ValueError, match="start"):
        bt.lattice_search(((3, 5),), lambda w: w, budget=2, start=(4,))


def test_score_is_the_reports_metric():
    """The tuner's MPJPE of SG / median equals evaluate_sequences' for the same draws."""
    rng = np.random.default_rng(0)
    seqs = [smooth_motion(rng, n, SK.num_joints)[0] for n in (90, 70)]
    for task in (DENOISE, FILL):
        d = bt.make_draws(seqs, SK, lambda i, c, t=task: make_task_input(
            c, TaskSpec(t.name, t.noise_std, t.drop_fraction, seed=t.seed + i)))
        ref = evaluate_sequences(seqs, SK, task, methods=("savgol", "median"), savgol_window=15,
                                 savgol_order=3)
        assert bt.score(d, SK, "savgol", {"window": 15, "order": 3}) == pytest.approx(
            ref["savgol"]["mpjpe"], rel=1e-4)
        assert bt.score(d, SK, "median", {"window": 5}) == pytest.approx(
            ref["median"]["mpjpe"], rel=1e-4)
        # another median window goes through evaluate_sequences' own median_window
        ref9 = evaluate_sequences(seqs, SK, task, methods=("input", "median"), median_window=9)
        assert bt.score(d, SK, "median", {"window": 9}) == pytest.approx(
            ref9["median"]["mpjpe"], rel=1e-4)
        assert ref9["median"]["mpjpe"] != pytest.approx(ref["median"]["mpjpe"], rel=1e-6)
        # a median over one frame is the (nearest-filled) input itself
        one = evaluate_sequences(seqs, SK, task, methods=("input", "median"), median_window=1)
        assert one["median"]["mpjpe"] == pytest.approx(one["input"]["mpjpe"], rel=1e-6)


class SpyStore:
    """A store that records every split it is asked for."""

    def __init__(self, store):
        self._s, self.reads = store, []

    def __getattr__(self, name):
        return getattr(self._s, name)

    def split_sequences(self, split, **kw):
        self.reads.append(split)
        return self._s.split_sequences(split, **kw)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from posebert_jax.data.store import MotionStore
    return MotionStore.open(write_tiny_store(tmp_path_factory.mktemp("s"),
                                             lengths=(300, 150, 200, 60)))


def test_tuning_reads_only_the_split_it_is_given_never_test(store):
    spy = SpyStore(store)
    res = tasks.tune_baselines(spy, tasks=("denoise", "fill", "drop"), rates=(0.0, 0.5))
    assert set(spy.reads) == {"val"} and res["split"] == "val" and res["tuned"]
    assert set(res["error_models"]) == {"denoise", "fill", "drop0", "drop50", "example"}
    for name, by in res["error_models"].items():
        assert by["savgol"]["trials"] == by["median"]["trials"] == bt.TRIAL_BUDGET, name
    spy.reads.clear()
    fut = tasks.tune_baselines(spy, tasks=("future",), horizons=(5, 10))  # the damping too
    assert set(spy.reads) == {"val"}
    assert {"future h=5", "future_clean h=10"} <= set(fut["error_models"])
    assert fut["error_models"]["future h=5"]["damped_velocity"]["trials"] == bt.TRIAL_BUDGET
    with pytest.raises(ValueError, match="test split"):
        bt.tune_on_store(store, {"denoise": lambda i, c: (c, np.ones(len(c)))}, split="test")
    with pytest.raises(ValueError, match="test split"):
        tasks.tune_baselines(store, split="test")
    spy.reads.clear()
    none = tasks.tune_baselines(spy, split="holdout")       # a store without the split: defaults
    assert not none["tuned"] and "holdout" in none["reason"] and "test" not in spy.reads


def test_reports_score_with_the_tuned_values_and_print_them(store, tmp_path):
    from posebert_jax.evaluation.evaluate import split_clips
    from posebert_jax.evaluation.reports import write_report
    res = tasks.run_tasks(None, store, tasks=("denoise", "fill", "drop"), rates=(0.0, 0.5),
                          log=lambda s: None, animation=False)
    t = res["baseline_tuning"]
    assert t["tuned"] and t["split"] == "val"
    seqs, roots = split_clips(store, "test")
    for key, task in (("denoise", DENOISE), ("fill", FILL)):
        sg, med = (t["error_models"][key][m]["params"] for m in ("savgol", "median"))
        ref = evaluate_sequences(seqs, SK, task, roots=roots, methods=("savgol",),
                                 savgol_window=sg["window"], savgol_order=sg["order"])
        assert res[key]["savgol"]["mpjpe"] == pytest.approx(ref["savgol"]["mpjpe"], rel=1e-9)
        d = bt.make_draws(seqs, SK, lambda i, c, t=task: make_task_input(
            c, TaskSpec(t.name, t.noise_std, t.drop_fraction, seed=t.seed + i)))
        assert res[key]["median"]["mpjpe"] == pytest.approx(bt.score(d, SK, "median", med), rel=1e-4)
    md = write_report(res, tmp_path / "rep").read_text()
    data = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert data["baseline_tuning"]["error_models"]["denoise"]["savgol"]["params"] == \
        t["error_models"]["denoise"]["savgol"]["params"]
    sg = t["error_models"]["denoise"]["savgol"]["params"]
    row = next(line for line in md.splitlines() if line.startswith("| denoise |"))
    assert f"({sg['window']}, {sg['order']})" in row
    assert "tuned per error model on the 'val' split" in md and f"{bt.TRIAL_BUDGET} scored" in md
    assert "in-sample" not in md
    from posebert_jax.evaluation.reports import baseline_note
    assert "in-sample" in baseline_note({"baseline_tuning": t, "split": "val"})
    assert "not tuned" in baseline_note({"baseline_tuning": bt.untuned("no val split"), "split": "test"})


def test_the_trial_budget_is_what_the_recipe_studies_tried():
    """TRIAL_BUDGET = the variants of the studies that chose the presets (lafan_levers: the
    `lafan` preset; lafan_long_tasks: `lafan_long`)."""
    import importlib.util
    n = 0
    for name in ("lafan_levers", "lafan_long_tasks"):
        spec = importlib.util.spec_from_file_location(f"_s_{name}", ROOT / "experiments" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        n += len(mod.get_sweep())
    assert n == bt.TRIAL_BUDGET


def test_excluded_clips_are_left_out_of_the_tuning(tmp_path):
    """The demo's cross-clip rows score all of test2.bvh, so their baselines are tuned without
    test2.bvh's part of validation: tuning with exclude_clips equals tuning on a store that
    never had that clip's validation sequence."""
    from motion_fixtures import smooth_motion

    from posebert_jax.data.store import MotionStore, write_store
    rng = np.random.default_rng(3)
    parts = [("train", "a.bvh", 200), ("val", "a.bvh", 120), ("val", "b.bvh", 90),
             ("test", "b.bvh", 80), ("cross_clip", "b.bvh", 300)]
    seqs = []
    for k, (split, clip, n) in enumerate(parts):
        rot, root = smooth_motion(rng, n, TINY_SKELETON.num_joints)
        seqs.append(dict(name=f"{clip}[{k}]", split=split, clip=clip, rotmats=rot,
                         root_translation=root))

    def store_of(keep, path):
        write_store(path, name="two", skeleton=TINY_SKELETON, fps=30.0, sequences=keep,
                    source="generated", extra_manifest={"up_axis": "y"})
        return MotionStore.open(path)
    both = store_of(seqs, tmp_path / "both")
    only_a = store_of([s for s in seqs if not (s["split"] == "val" and s["clip"] == "b.bvh")],
                      tmp_path / "only_a")
    got = tasks.tune_baselines(both, tasks=("denoise", "fill"), exclude_clips=("b.bvh",))
    ref = tasks.tune_baselines(only_a, tasks=("denoise", "fill"))
    assert got["frames"] == ref["frames"] == 120 and got["exclude_clips"] == ["b.bvh"]
    assert got["error_models"] == ref["error_models"]
    full = tasks.tune_baselines(both, tasks=("denoise", "fill"))
    assert full["frames"] == 210
    with pytest.raises(Exception, match="no sequences left"):
        tasks.tune_baselines(both, exclude_clips=("a.bvh", "b.bvh"))
