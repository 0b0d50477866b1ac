"""Every evaluation task of the paper on one path (`evaluate.SequenceModel` + baselines):

* ``denoise`` / ``fill``: whole test sequences with 0.05 rad axis-angle noise / 30% of frames
  dropped in blocks (input = nearest visible frame), against slerp fill, Savitzky-Golay, median;
* ``drop``: the frame-drop curve: 0, 10, ..., 90% of the frames of a noisy (0.05 rad) input
  dropped uniformly at random; PoseBERT vs nearest, slerp, Savitzky-Golay and median (the two
  filters after nearest fill), and each one's relative gain over the nearest-filled input;
* ``future``: observe k frames (paper: 15), predict the next h with mask tokens (horizons
  5 / 10 / 15 / 30), vs no-velocity (hold the last pose) and constant angular velocity
  propagation, from clean and from noisy (0.05 rad) observations; the error is the MPJPE of the
  h-th future frame; horizons with k + h > the model's window are reported as not measurable;
* ``inbetween``: the LAFAN1 transition benchmark (`posebert_jax.evaluation.inbetween`): L2Q,
  L2P and NPSS of 5 / 15 / 30-frame transitions between 10 context frames and a target frame,
  against the Zero-Velocity and Interpolation baselines;
* ``mpvpe``: with an SMPL(-like) body model file whose joints match the store's skeleton, the
  mean per-vertex error (mm, zero betas, root joint at the origin) of the denoise task.

Savitzky-Golay and the median filter are tuned per error model (denoise, fill, each drop rate,
the per-frame example) on the store's validation split first (`tune_baselines`,
`evaluation.baseline_tuning`), and every task then scores them with those values.

Every error is in mm on forward-kinematics joint positions with the root at the origin unless
named otherwise. `run_tasks` runs a selection and returns one JSON-serialisable dict (plus plot
material under "_plot", which `reports.write_report` draws and drops).
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from posebert_jax.common.files import atomic_write
from posebert_jax.data.masking import rotation_noise
from posebert_jax.evaluation.arguments import (  # the parser needs no JAX
    FUTURE_HORIZONS, TASKS, add_evaluate_arguments)
from posebert_jax.evaluation import baseline_tuning, baselines, metrics
from posebert_jax.evaluation.baseline_tuning import params_for
from posebert_jax.evaluation.evaluate import (DENOISE, FILL, METHODS, SequenceModel, TaskSpec,
                                              evaluate_sequences, make_task_input,
                                              positions_from_rotmats, split_clips)
from posebert_jax.evaluation.inbetween import INBETWEEN_LENGTHS, inbetween
from posebert_jax.maths.skeleton import Skeleton

__all__ = ["TASKS", "drop_curve", "future", "tune_damping", "mpvpe", "run_tasks", "merge_compared",
           "per_frame_example", "clip_windows", "quick_tasks", "add_evaluate_arguments",
           "evaluate_command", "error_models", "tune_baselines", "score_task"]

DROP_RATES = tuple(round(0.1 * i, 1) for i in range(10))
DROP_METHODS = ("nearest", "slerp", "savgol", "median", "posebert")
NOISE_STD = 0.05
TUNE_SPLIT = "val"


def _mpjpe_mm(pred_rot: np.ndarray, gt_pos: np.ndarray, skeleton: Skeleton) -> float:
    J = pred_rot.shape[-3]
    pos = positions_from_rotmats(pred_rot.reshape(-1, J, 3, 3), skeleton).reshape(gt_pos.shape)
    return 1000.0 * float(metrics.mpjpe(pos, gt_pos))


# ============================================================================================
# frame-drop curve


def drop_task(rate: float, noise_std: float = NOISE_STD, seed: int = 0) -> TaskSpec:
    """The drop curve's error model at one rate (its name is the error model's)."""
    return TaskSpec(f"drop{int(round(100 * rate))}", noise_std=noise_std, drop_fraction=float(rate),
                    drop_mode="random", seed=seed)


def example_task(noise_std: float = NOISE_STD, drop: float = 0.3, seed: int = 0) -> TaskSpec:
    """The per-frame example's error model (noise and dropped frames together)."""
    return TaskSpec("example", noise_std=noise_std, drop_fraction=drop, seed=seed)


def error_models(tasks=TASKS, rates=DROP_RATES) -> dict[str, TaskSpec]:
    """Every error model `run_tasks` scores the filters on, by name: denoise and fill (also the
    animation's and MPVPE's), each drop rate of the drop curve, the per-frame example."""
    specs = {"denoise": DENOISE, "fill": FILL}
    if "drop" in tasks:
        specs.update({t.name: t for t in map(drop_task, rates)})
    specs["example"] = example_task()
    return specs


def tune_baselines(store, model: SequenceModel | None = None, *, tasks=TASKS, rates=DROP_RATES,
                   split: str | None = TUNE_SPLIT, observed: int = 15, horizons=FUTURE_HORIZONS,
                   budget: int = baseline_tuning.TRIAL_BUDGET, exclude_clips=()) -> dict:
    """Savitzky-Golay and the median tuned per error model (`error_models`) on the store's
    `split` (validation; `baseline_tuning.tune_on_store` refuses the test split), the sequences
    placed in the model's frame first as the evaluation places them, without the sequences of
    `exclude_clips`; with "future" in `tasks`, the damped velocity's damping per future row too
    (`tune_damping`, the horizons that fit the split's longest sequence). A store without that
    split gets the fixed defaults, and the result says why."""
    if split is None or split not in store.splits or not store.split_sequences(split):
        return baseline_tuning.untuned(f"{store.path} has no {split!r} split to tune on")

    def perturb(task):
        return lambda i, clean: make_task_input(clean, dataclasses.replace(task, seed=task.seed + i))
    out = baseline_tuning.tune_on_store(
        store, {name: perturb(t) for name, t in error_models(tasks, rates).items()}, split=split,
        place=None if model is None else model.place, budget=budget, exclude_clips=exclude_clips)
    if "future" in tasks:
        seqs, roots = split_clips(store, split, exclude_clips=exclude_clips)
        hs = tuple(h for h in horizons if observed + h <= max(map(len, seqs)))
        for noise in ((NOISE_STD, 0.0) if hs else ()):
            out["error_models"].update(tune_damping(seqs, store.skeleton, model, roots=roots,
                                                    observed=observed, horizons=hs,
                                                    noise_std=noise, budget=budget))
    return out


def score_task(sequences, skeleton: Skeleton, task: TaskSpec, *, model: SequenceModel | None,
               roots=None, tuning: dict | None = None, methods=METHODS, name: str | None = None,
               full_metrics: bool = True, **kw) -> dict:
    """`evaluate_sequences` with the filters' tuned values for the error model `name` (default
    task.name; see `error_models`) from `tuning` (`tune_baselines`' result; None: defaults)."""
    name = name or task.name
    sg, med = params_for(tuning, name, "savgol"), params_for(tuning, name, "median")
    return evaluate_sequences(sequences, skeleton, task, model=model, roots=roots, methods=methods,
                              savgol_window=sg["window"], savgol_order=sg["order"],
                              median_window=med["window"], full_metrics=full_metrics, **kw)


def drop_curve(sequences, skeleton: Skeleton, model: SequenceModel | None, *, roots=None,
               rates=DROP_RATES, noise_std: float = NOISE_STD, seed: int = 0,
               progress: bool = False, tuning: dict | None = None) -> list[dict]:
    """[{"rate", "nearest", "slerp", "savgol", "median", "posebert", "gain": {...}}, ...]:
    MPJPE (mm, every frame) per method at each drop rate of a noisy input; gain = relative
    improvement over the nearest-filled input, (nearest - method) / nearest. tuning: the
    filters' values per rate (`tune_baselines`; None: the defaults)."""
    from tqdm.auto import tqdm
    out = []
    for r in tqdm(rates, desc="drop curve", unit="rate", disable=not progress, leave=False):
        task = drop_task(r, noise_std, seed)
        res = score_task(sequences, skeleton, task, model=model, roots=roots, tuning=tuning,
                         full_metrics=False)
        row = {"rate": float(r)}
        for m in DROP_METHODS:
            key = "input" if m == "nearest" else m
            row[m] = res[key]["mpjpe"] if key in res else None
        base = row["nearest"]
        row["gain"] = {m: (None if row[m] is None else (base - row[m]) / base)
                       for m in DROP_METHODS if m != "nearest"}
        out.append(row)
    return out


# ============================================================================================
# future prediction


def clip_windows(sequences, roots, length: int, stride: int):
    """Stack every window of `length` frames starting every `stride` frames of each sequence:
    (W, length, J, 3, 3), (W, length, 3); sequences shorter than `length` give none."""
    rots, trs = [], []
    for i, rot in enumerate(sequences):
        root = np.zeros((len(rot), 3), np.float32) if roots is None else roots[i]
        for s in range(0, len(rot) - length + 1, stride):
            rots.append(rot[s:s + length])
            trs.append(root[s:s + length])
    if not rots:
        return None, None
    return np.stack(rots).astype(np.float32), np.stack(trs).astype(np.float32)


# The damped-velocity baseline's per-frame decay where it is not tuned (below 1 so that a long
# horizon does not run away with the last frame's velocity); `tune_baselines` tunes it per
# horizon on validation.
DAMPING = baseline_tuning.DEFAULTS["damped_velocity"]["damping"]


def _future_windows(sequences, skeleton, model, roots, observed, horizons, noise_std, stride,
                    seed):
    """The future task's windows of observed + max(horizons) frames, placed in the model's frame:
    (observations, mask (W, L), roots, ground-truth positions (W, L, J, 3))."""
    L = observed + max(horizons)
    rot, root = clip_windows(sequences, roots, L, stride)
    if rot is None:
        raise ValueError(f"tasks.future: no sequence has {L} frames ({observed} observed + "
                         f"{max(horizons)} ahead)")
    if model is not None:
        rot, root = model.place(rot, root)
    obs = rotation_noise(np.random.default_rng(seed), rot, noise_std) if noise_std > 0 else rot
    mask = np.zeros((len(rot), L), np.float32)
    mask[:, :observed] = 1.0
    J = rot.shape[-3]
    gt_pos = positions_from_rotmats(rot.reshape(-1, J, 3, 3), skeleton).reshape(len(rot), L, J, 3)
    return np.asarray(obs, np.float32), mask, root, gt_pos


def _future_name(noise_std: float, horizon: int) -> str:
    """The future rows' error-model names in a tuning: "future h=5", "future_clean h=30"."""
    return f"{'future' if noise_std > 0 else 'future_clean'} h={horizon}"


def tune_damping(sequences, skeleton, model=None, *, roots=None, observed: int = 15,
                 horizons=FUTURE_HORIZONS, noise_std: float = NOISE_STD, stride: int = 10,
                 seed: int = 0, budget: int = baseline_tuning.TRIAL_BUDGET) -> dict:
    """The damped velocity's damping tuned per horizon on tuning `sequences` (validation), each
    scored as its future row is (MPJPE of the h-th predicted frame): {error model name: entry}."""
    obs, mask, _, gt_pos = _future_windows(sequences, skeleton, model, roots, observed,
                                           horizons, noise_std, stride, seed)
    preds: dict = {}

    def objective(h):
        def f(d):
            if d not in preds:
                preds[d] = baselines.velocity_baseline(obs, mask, damping=d)
            return _mpjpe_mm(preds[d][:, observed + h - 1], gt_pos[:, observed + h - 1], skeleton)
        return f
    return {_future_name(noise_std, h): {"damped_velocity": baseline_tuning.tune_knob(
        "damping", baseline_tuning.DAMPINGS, objective(h), default=DAMPING, budget=budget)}
        for h in horizons}


def future(sequences, skeleton: Skeleton, model: SequenceModel | None, *, roots=None,
           observed: int = 15, horizons=FUTURE_HORIZONS, noise_std: float = NOISE_STD,
           stride: int = 10, seed: int = 0, tuning: dict | None = None) -> dict:
    """Future prediction from `observed` frames, per horizon h: the MPJPE (mm) of frame
    observed + h (the h-th predicted one) over every window of observed + max(h) frames.

    Baselines: no velocity (the last pose held), constant velocity, and damped velocity (the
    last step continued with weights d^k: a stronger short-horizon baseline than either; d per
    horizon from `tuning`, `tune_damping`'s, DAMPING where not tuned).
    Returns {"rows": [{"horizon", "posebert", "no_velocity", "velocity", "damped_velocity"}], "windows",
    "observed", "noise_std", "damping": {h: d}, "not_measurable": [h, ...]} (posebert None where
    observed + h > the model's window)."""
    horizons = tuple(int(h) for h in horizons)
    obs, mask, root, gt_pos = _future_windows(sequences, skeleton, model, roots, observed,
                                              horizons, noise_std, stride, seed)
    W = len(obs)
    damping = {h: params_for(tuning, _future_name(noise_std, h), "damped_velocity")["damping"]
               for h in horizons}
    preds = {"no_velocity": baselines.no_velocity_baseline(obs, mask),
             "velocity": baselines.velocity_baseline(obs, mask)}
    damped = {d: baselines.velocity_baseline(obs, mask, damping=d) for d in set(damping.values())}
    fits = [h for h in horizons if model is not None and observed + h <= model.window]
    if fits:
        Lm = observed + max(fits)
        preds["posebert"] = model.run_windows(obs[:, :Lm], root[:, :Lm], mask[:, :Lm])
    rows = []
    for h in horizons:
        t = observed + h - 1
        row = {"horizon": h}
        for m in ("posebert", "no_velocity", "velocity", "damped_velocity"):
            pred = damped[damping[h]] if m == "damped_velocity" else preds.get(m)
            ok = pred is not None and (m != "posebert" or h in fits)
            row[m] = _mpjpe_mm(pred[:, t], gt_pos[:, t], skeleton) if ok else None
        rows.append(row)
    return {"rows": rows, "windows": W, "observed": observed, "noise_std": noise_std,
            "damping": damping,
            "not_measurable": [h for h in horizons if h not in fits] if model is not None else []}


# ============================================================================================
# MPVPE


def mpvpe(sequences, skeleton: Skeleton, model: SequenceModel | None, body_model_path, *,
          roots=None, task: TaskSpec = DENOISE, methods=("input", "savgol", "posebert"),
          tuning: dict | None = None) -> dict:
    """Mean per-vertex position error (mm) of `task` on a body model's mesh (zero betas, root
    joint at the origin): {"input": mm, "savgol": mm, "posebert": mm, "vertices": V}.
    The body model must have the store skeleton's joint count (its joints in the same order)."""
    import jax

    from posebert_jax.models.body_model import lbs, load_body_model
    bm = load_body_model(body_model_path)
    J = skeleton.num_joints
    if bm.num_joints != J:
        raise ValueError(f"{body_model_path}: the body model has {bm.num_joints} joints, the "
                         f"store's skeleton {J}; MPVPE needs the same joints")
    res = score_task(sequences, skeleton, task, model=model, roots=roots, methods=methods,
                     tuning=tuning, return_outputs=True)
    betas = np.zeros((bm.num_betas,), np.float32)
    skin = jax.jit(lambda R: lbs(bm, betas, R))

    def verts(R):
        chunks = []
        for b in range(0, len(R), 256):
            v, j = skin(R[b:b + 256])
            chunks.append(np.asarray(v) - np.asarray(j)[:, :1])
        return np.concatenate(chunks)

    gt_v = [verts(g) for g in res["gt"]]
    out = {"vertices": int(bm.num_vertices), "task": task.name}
    for m, preds in res["outputs"].items():
        errs = [metrics.mpvpe(verts(p), g, reduce=False) for p, g in zip(preds, gt_v)]
        out[m] = 1000.0 * float(np.concatenate(errs).mean())
    return out


# ============================================================================================
# plot material and the runner


def per_frame_example(clean, root, skeleton: Skeleton, model: SequenceModel | None, *,
                      frames: int = 180, noise_std: float = NOISE_STD, drop: float = 0.3,
                      strip: int = 6, seed: int = 0, tuning: dict | None = None) -> dict:
    """Material for the per-frame error plot and the skeleton strip: one test sequence (its
    first `frames`) with noise and dropped frames; per-frame MPJPE (mm) of each method, and
    FK positions (root at origin) of input / PoseBERT / ground truth at `strip` frames."""
    clean = np.asarray(clean[:frames], np.float32)
    root = np.asarray(root[:frames], np.float32)
    if model is not None:
        clean, root = model.place(clean, root)
    task = example_task(noise_std, drop, seed)
    res = score_task([clean], skeleton, task, model=model, roots=[root], tuning=tuning,
                     methods=("input", "slerp", "savgol", "posebert"), return_outputs=True)
    gt_pos = positions_from_rotmats(clean, skeleton)
    pos = {m: positions_from_rotmats(v[0], skeleton) for m, v in res["outputs"].items()}
    err = {m: (1000.0 * metrics.mpjpe(p, gt_pos, reduce=False)).tolist() for m, p in pos.items()}
    mask = res["masks"][0]
    miss = np.flatnonzero(mask == 0)
    pick = miss[np.linspace(0, len(miss) - 1, strip).astype(int)] if len(miss) >= strip else \
        np.linspace(0, len(clean) - 1, strip).astype(int)
    return {"per_frame": {"mpjpe": err, "mask": mask.astype(int).tolist(), "noise_std": noise_std,
                          "drop": drop},
            "strip": {"frames": pick.tolist(), "input": pos["input"][pick], "gt": gt_pos[pick],
                      **({"posebert": pos["posebert"][pick]} if "posebert" in pos else {})},
            "parents": list(skeleton.parents)}


def run_tasks(model: SequenceModel | None, store, *, tasks=TASKS, split: str = "test",
              train_split: str = "train", body_model=None, observed: int = 15,
              horizons=FUTURE_HORIZONS, rates=DROP_RATES, lengths=INBETWEEN_LENGTHS,
              forward_axis=(0.0, 1.0, 0.0), log=print, progress: bool = False,
              tuning: dict | None = None, tune_split: str | None = TUNE_SPLIT,
              animation: bool = True) -> dict:
    """Runs `tasks` (names from TASKS) on a store's `split` -> one report dict (JSON-ready but
    for "_plot"). mpvpe runs only with a body model file.

    tuning: the filters' values (`tune_baselines`' result, e.g. shared by compared models);
    None: tuned here on `tune_split` (validation) first; under "baseline_tuning" in the result.
    animation: add the report's animation material (`_plot["animation"]`, both tasks)."""
    unknown = sorted(set(tasks) - set(TASKS))
    if unknown:
        raise ValueError(f"tasks: unknown task(s) {unknown}; known: {', '.join(TASKS)}")
    sk = store.skeleton
    seqs, roots = split_clips(store, split)
    if not seqs:
        raise ValueError(f"{store.path}: split {split!r} has no sequences")
    up = (store.manifest or {}).get("up_axis", "y")
    out: dict = {"split": split, "num_frames": int(sum(len(s) for s in seqs)),
                 "model": None if model is None else {"window": model.window,
                                                       "representation": model.representation,
                                                       "camera": model.camera}}
    timings = {}

    def timed(name, fn):
        t0 = time.perf_counter()
        log(f"[evaluate] {name} ...")
        r = fn()
        timings[name] = round(time.perf_counter() - t0, 2)
        return r

    if tuning is None:
        tuning = timed("baseline tuning", lambda: tune_baselines(
            store, model, tasks=tasks, rates=rates, split=tune_split, observed=observed,
            horizons=horizons))
    out["baseline_tuning"] = tuning
    if "denoise" in tasks:
        out["denoise"] = timed("denoise", lambda: score_task(seqs, sk, DENOISE, model=model,
                                                             roots=roots, tuning=tuning))
    if "fill" in tasks:
        out["fill"] = timed("fill", lambda: score_task(seqs, sk, FILL, model=model, roots=roots,
                                                       tuning=tuning))
    if "drop" in tasks:
        out["drop_curve"] = timed("drop", lambda: drop_curve(seqs, sk, model, roots=roots, rates=rates,
                                                        progress=progress, tuning=tuning))
    if "future" in tasks:
        longest = max(len(s) for s in seqs)
        hs = tuple(h for h in horizons if observed + h <= longest)
        for key, noise in (("future", NOISE_STD), ("future_clean", 0.0)):
            f = timed(key, lambda: future(seqs, sk, model, roots=roots, observed=observed,
                                          horizons=hs, noise_std=noise, tuning=tuning))
            out[key] = f["rows"]
            out[f"{key}_info"] = {k: v for k, v in f.items() if k != "rows"}
    if "inbetween" in tasks:
        tr_seqs, tr_roots = split_clips(store, train_split)
        ib = timed("inbetween", lambda: inbetween(seqs, roots, tr_seqs, tr_roots, sk, model,
                                                  lengths=lengths, up_axis=up,
                                                  forward_axis=forward_axis))
        out["inbetween"] = ib["rows"]
        out["inbetween_info"] = {k: v for k, v in ib.items() if k != "rows"}
    if "mpvpe" in tasks and body_model is not None:
        out["mpvpe"] = timed("mpvpe", lambda: mpvpe(seqs, sk, model, body_model, roots=roots,
                                                    tuning=tuning))
    out["_plot"] = per_frame_example(seqs[0], roots[0], sk, model, tuning=tuning)
    if animation:
        from posebert_jax.evaluation.animation import task_clips
        out["_plot"]["animation"] = timed("animation", lambda: task_clips(
            seqs[0], roots[0], sk, model,
            savgol={t: params_for(tuning, t, "savgol") for t in ("denoise", "fill")}))
    out["seconds"] = timings
    return out


# names a compared model cannot take: the baselines' and the rows' own keys
RESERVED_LABELS = frozenset({"posebert", "input", "nearest", "slerp", "savgol", "median",
                             "no_velocity", "velocity", "damped_velocity", "interp", "zero_vel",
                             "rate", "gain", "horizon", "length", "num_frames", "task", "vertices"})


def check_label(label: str) -> str:
    """A compared model's column name: letters, digits, '_' or '-', not a reserved key."""
    import re
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_-]{0,31}", label or "") or label in RESERVED_LABELS:
        raise ValueError(f"compared model label {label!r}: use 1-32 letters, digits, '_' or '-' "
                         f"starting with a letter, none of {', '.join(sorted(RESERVED_LABELS))}")
    return label


def merge_compared(res: dict, other: dict, label: str, *, source: str = "") -> dict:
    """Adds a second model's `run_tasks` results (same store, split and tasks) to `res` as the
    method `label` beside PoseBERT, in place: every row of drop_curve / future / future_clean /
    inbetween, the denoise / fill entries, MPVPE and the per-frame example. The baselines of
    both are the same draws (same seeds); a mismatch (another store or split, other rates or
    horizons) is an error, not a silently misaligned table. Returns `res`."""
    check_label(label)
    if label in {c["label"] for c in res.get("compared", [])}:
        raise ValueError(f"compared model label {label!r} is used twice")

    def same(a, b, what, *, close=False):
        equal = np.allclose(_leaves(a), _leaves(b), rtol=1e-6, equal_nan=True) if close else a == b
        if not equal:
            raise ValueError(f"compared model {label!r} ({source}): its {what} {b!r} differs from "
                             f"the main model's {a!r}; evaluate both on the same store and split")

    same(res.get("split"), other.get("split"), "split")
    same(res.get("num_frames"), other.get("num_frames"), "number of frames")
    tables = [(key, ref, base) for key, ref, base in (
        ("drop_curve", "rate", "nearest"), ("future", "horizon", "no_velocity"),
        ("future_clean", "horizon", "no_velocity"), ("inbetween", "length", "interp")) if key in res]
    for key, ref, base in tables:   # every check first: a refused merge leaves `res` as it was
        rows, orows = res[key], other.get(key) or []
        same([r[ref] for r in rows], [r[ref] for r in orows], f"{key} {ref}s")
        for r, o in zip(rows, orows):
            same(r[base], o[base], f"{key} {base} baseline at {ref} {r[ref]}", close=True)
    for key, _, _ in tables:
        for r, o in zip(res[key], other[key]):
            r[label] = o.get("posebert")
            if "gain" in r:
                r["gain"][label] = (o.get("gain") or {}).get("posebert")
    for key in [k for k in res if k in ("denoise", "fill", "mpvpe") or k.endswith(("_denoise", "_fill"))]:
        if isinstance(res[key], dict) and isinstance(other.get(key), dict) and "posebert" in other[key]:
            res[key][label] = other[key]["posebert"]
    ex, oex = res.get("_plot"), other.get("_plot")
    if ex is not None and oex is not None and "posebert" in oex["per_frame"]["mpjpe"]:
        ex["per_frame"]["mpjpe"][label] = oex["per_frame"]["mpjpe"]["posebert"]
    res.setdefault("compared", []).append({"label": label, "source": source,
                                           "model": other.get("model")})
    return res


def _leaves(x) -> np.ndarray:
    """A baseline's number(s) as a float array (a dict of metrics: its values in key order)."""
    return np.asarray([x[k] for k in sorted(x)] if isinstance(x, dict) else [x], float)


# ============================================================================================
# the `evaluate` sub-command


def evaluate_command(args) -> int:
    """Body of `posebert-jax evaluate`: load the run, run the tasks, print, write the report."""
    import json
    import sys
    from pathlib import Path

    from posebert_jax.evaluation import reports
    from posebert_jax.evaluation.evaluate import load_sequence_model
    from posebert_jax.evaluation.trained import chosen_checkpoint
    tasks = TASKS if "all" in args.task else tuple(args.task)
    if "mpvpe" in tasks and args.body_model is None and "all" not in args.task:
        print("posebert-jax evaluate: error: --task mpvpe needs --body-model", file=sys.stderr)
        return 2
    out_dir = Path(args.out or args.workdir)
    if not args.no_report and not args.force:  # refuse before the (minutes of) work
        clash = [f for f in reports.REPORT_FILES if (out_dir / f).exists()]
        if clash:
            print(f"posebert-jax evaluate: error: {out_dir}: {', '.join(clash)} already exist; "
                  "pass --force to replace them", file=sys.stderr)
            return 2
    if args.json and Path(args.json).exists() and not args.force:
        print(f"posebert-jax evaluate: error: {args.json} exists; pass --force to replace it",
              file=sys.stderr)
        return 2
    if args.json and not Path(args.json).absolute().parent.is_dir():
        print(f"posebert-jax evaluate: error: {args.json}: folder "
              f"{Path(args.json).absolute().parent} does not exist", file=sys.stderr)
        return 2
    compared = [_compare_spec(c) for c in args.compare]   # bad ones: exit 2 before any work
    model, cfg, store = load_sequence_model(args.workdir, best=not args.last, store=args.store)
    scored = chosen_checkpoint(args.workdir, best=not args.last)
    first, *more = args.splits
    run = dict(tasks=tasks, split=first, train_split=args.train_split, body_model=args.body_model,
               observed=args.observed, horizons=tuple(args.horizons))
    others, used = [], set()
    for label, path in compared:
        other, ocfg, _ = load_sequence_model(path, best=not args.last, store=store.path)
        if label is None:
            arch = ocfg.model.arch
            label = arch if arch != "posebert" and arch not in used else _safe_label(Path(path).name)
        used.add(label)
        others.append((label, path, other))
    # tuned once (validation), the same values for every compared model: same baselines
    print(f"[evaluate] tuning the baselines on the {TUNE_SPLIT!r} split ...")
    run["tuning"] = tune_baselines(store, model, tasks=tasks, observed=args.observed,
                                   horizons=run["horizons"])
    res = run_tasks(model, store, progress=True, **run)
    for label, path, other in others:
        print(f"[evaluate] compared model {label!r}: {path}")
        merge_compared(res, run_tasks(other, store, log=lambda s: None, animation=False, **run),
                       label, source=str(path))
    for split in [first] + more:  # denoise / fill of every split under "<split>_<task>"
        for name, spec in (("denoise", DENOISE), ("fill", FILL)):
            if name not in tasks:
                continue
            if split == first:
                res[f"{split}_{name}"] = res.pop(name)
                continue
            seqs, roots = split_clips(store, split)
            res[f"{split}_{name}"] = r = score_task(seqs, store.skeleton, spec, model=model,
                                                    roots=roots, tuning=run["tuning"])
            for label, _, other in others:
                r[label] = evaluate_sequences(seqs, store.skeleton, spec, model=other,
                                              roots=roots, methods=("posebert",))["posebert"]
    res["meta"] = {"workdir": str(args.workdir), "config": cfg.name, "store": str(store.path),
                   **scored}
    print(reports.markdown({k: v for k, v in res.items() if k != "_plot"},
                           f"PoseBERT evaluation of {args.workdir}"))
    data = {k: v for k, v in res.items() if k != "_plot"}
    if not args.no_report:
        md = reports.write_report(res, out_dir, title=f"PoseBERT evaluation: {cfg.name}",
                                  force=args.force,
                                  up_axis=(store.manifest or {}).get("up_axis", "y"))
        print(f"report: {md}")
    if args.json:
        data["goals"] = reports.goals(data)
        atomic_write(args.json, json.dumps(data, indent=2, default=reports._json_default) + "\n")
        print(f"wrote {args.json}")
    return 0


def _safe_label(name: str) -> str:
    import re
    label = re.sub(r"[^A-Za-z0-9_-]", "_", name)[:32]
    return label if label[:1].isalpha() and label not in RESERVED_LABELS else f"m_{label}"[:32]


def _compare_spec(spec: str):
    """'LABEL=RUN' or 'RUN' -> (label or None, run folder); the folder must exist."""
    from pathlib import Path
    label, sep, path = spec.partition("=")
    if not sep:
        label, path = None, spec
    else:
        check_label(label)
    if not Path(path).is_dir():
        raise ValueError(f"--compare {spec}: {path} is not a run folder")
    return label, path


def quick_tasks(model: SequenceModel, store, *, split: str = "test", train_split: str = "train",
                log=lambda s: None, tuning: dict | None = None) -> dict:
    """The drop curve, future prediction and in-betweening at sizes that fit `model`'s window
    (observed = min(15, T/2) frames, horizons that fit; in-betweening lengths with
    10 + n + 1 <= T measured, the others reported as not measurable): a few seconds on a CPU,
    for the demo's report (same keys as `run_tasks`)."""
    T = model.window
    observed = min(15, T // 2)
    horizons = sorted({h for h in (1, 5, 10, 15, 30) if observed + h <= T} | {T - observed})
    res = run_tasks(model, store, tasks=("drop", "future", "inbetween"), split=split,
                    train_split=train_split, observed=observed, horizons=horizons, log=log,
                    tuning=tuning, animation=False)
    res.pop("_plot", None)
    return res
