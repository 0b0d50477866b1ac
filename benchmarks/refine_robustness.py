"""`refine` against the baselines on the error models real per-frame estimators make.

    python benchmarks/refine_robustness.py --model RUN [RUN ...] [--split test] [--draws 2]
    python benchmarks/refine_robustness.py --seeds 3 --train-out runs/refine_seeds  # trains them

For each error model applied to the clean clips of --split (MPJPE mm, FK root at the origin,
mean over noise draws and clips): the input (missing frames = nearest observed), nearest-fill +
Savitzky-Golay, slerp interpolation of missing frames (+ SG), the model alone (sliding
windows, no refine steps) and `refine` (outlier rejection, long-gap prefill + blend, noise
fallback). Both SG baselines are tuned per error model on --tune-split (validation;
`evaluation.baseline_tuning`, the same draws scheme). For gap models also the error inside the
gaps and on the observed frames around them (+-T). With several models (one per training seed)
every cell is the mean (min-max) over them and the verdict applies the win rule
(`evaluation.spread`). Prints one Markdown table; numbers depend on the model.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from posebert_jax.evaluation import baselines
from posebert_jax.evaluation import metrics
from posebert_jax.evaluation.evaluate import positions_from_rotmats, split_rotmats
from posebert_jax.data.masking import rotation_noise
from posebert_jax.inference.refine import RefineOptions, gap_structure, load_refine_model, refine_rotmats
from posebert_jax.data.store import MotionStore

RAW = RefineOptions(reject_outliers=False, long_gap=10 ** 9, noise_fallback=False)


def drop(rng, F, rate, max_block=8):
    m = np.ones(F, bool)
    while (~m).sum() < int(round(rate * F)):
        L = int(rng.integers(1, max_block + 1))
        s = int(rng.integers(0, F - L + 1))
        m[s:s + L] = False
    m[rng.integers(0, F)] = True
    return m


def error_models():
    """name -> f(rng, clean (F, J, 3, 3)) -> (noisy rotmats, visible (F,) bool)."""
    F_ = lambda R: len(R)  # noqa: E731
    out = {}
    for s in (0.0, 0.02, 0.05, 0.1, 0.15):
        out[f"gauss {s:g}"] = (lambda s: lambda rng, R: (rotation_noise(rng, R, s),
                                                         np.ones(F_(R), bool)))(s)
    for r in (0.1, 0.3, 0.5, 0.7, 0.9):
        out[f"drop {r:.0%} +0.05"] = (lambda r: lambda rng, R: (
            rotation_noise(rng, R, 0.05), drop(rng, F_(R), r)))(r)
    for L in (40, 80):
        def gaps(rng, R, L=L):
            m = np.ones(F_(R), bool)
            for c in range(100, F_(R) - L - 100, 300):
                m[c:c + L] = False
            return rotation_noise(rng, R, 0.05), m
        out[f"gaps {L} +0.05"] = gaps

    def bursts(rng, R):
        noisy = rotation_noise(rng, R, 0.02)
        F = F_(R)
        for s in rng.choice(F - 10, size=F // 60, replace=False):
            L = int(rng.integers(3, 10))
            noisy[s:s + L] = rotation_noise(rng, R[s:s + L], 0.3)
        return noisy, np.ones(F, bool)
    out["jitter bursts 0.3 on 0.02"] = bursts

    def outliers(rng, R):
        noisy = rotation_noise(rng, R, 0.02)
        F = F_(R)
        idx = rng.choice(F, size=max(F // 30, 1), replace=False)
        noisy[idx] = noisy[rng.integers(0, F, size=len(idx))]
        return noisy, np.ones(F, bool)
    out["outlier frames 3% +0.02"] = outliers

    def frozen(rng, R):
        noisy = rotation_noise(rng, R, 0.02)
        F, J = R.shape[:2]
        for s in range(50, F - 60, 200):
            j = int(rng.integers(1, J))
            noisy[s:s + 60, j] = noisy[s, j]
        return noisy, np.ones(F, bool)
    out["frozen joint 60f +0.02"] = frozen

    def flips(rng, R):  # a limb rotated by a large random angle on single (frame, joint)s
        from posebert_jax.data.masking import perturb_random_joints
        return perturb_random_joints(rng, rotation_noise(rng, R, 0.02), 0.02, 1.0), \
            np.ones(F_(R), bool)
    out["joint flips 2% 1rad +0.02"] = flips
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", nargs="+", default=None,
                    help="work dirs or exported weights files, one per training seed (default: "
                         "train --seeds of --config into --train-out)")
    ap.add_argument("--seeds", type=int, default=3,
                    help="without --model: training seeds of --config (train.seed = 0..N-1; "
                         "default: %(default)s)")
    ap.add_argument("--train-out", default="runs/refine_seeds", help="where --seeds trains")
    ap.add_argument("--config", default="lafan", help="the recipe --seeds trains (default: the "
                    "demo's main model, %(default)s)")
    ap.add_argument("--steps", type=int, default=2600,
                    help="train.steps of each seed (default: %(default)s, the demo's main model "
                         "on the README's stand-in machine)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--store", default=None, help="the clips' store (default: the run's)")
    ap.add_argument("--split", default="val",
                    help="split to score (default: %(default)s: refine's thresholds are chosen here; --split test for the final report)")
    ap.add_argument("--tune-split", default="val",
                    help="split the Savitzky-Golay baselines are tuned on, per error model "
                         "(default: %(default)s)")
    ap.add_argument("--draws", type=int, default=2, help="noise draws per clip and model")
    ap.add_argument("--only", default=None, help="substring of the error models to run")
    ap.add_argument("--json", default=None)
    return ap


def train_seeds(a) -> list[str]:
    """The work dirs of --seeds runs of --config (trained, or resumed / reused when there)."""
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.training.train import train_and_evaluate
    cfg = load_config(a.config)
    store = None
    if a.store is None and a.config.startswith("lafan"):
        from posebert_jax.data.sources.lafan import ensure_lafan
        store = ensure_lafan(None)
    sets = ([f"data.store={a.store or str(store.path)!r}"] if (a.store or store) else []) + list(a.set)
    dirs = []
    for k in range(a.seeds):
        wd = f"{a.train_out}/seed{k}"
        train_and_evaluate(apply_overrides(cfg, sets + [f"train.seed={k}", f"train.steps={a.steps}"]),
                           wd, store=store)
        dirs.append(wd)
    return dirs


def _draw_set(clips, draws):
    """The clips once per noise draw, and the seed of each (draw, clip): 1000 * draw + clip."""
    return [c for _ in range(draws) for c in clips], \
        [1000 * d + k for d in range(draws) for k in range(len(clips))]


def tune_filters(store, split, skel, models, draws) -> dict:
    """SG after nearest fill and after slerp fill, tuned per error model on `split`."""
    from posebert_jax.evaluation.baseline_tuning import check_tuning_split, tune_error_models
    check_tuning_split(split, store.path)
    clips, seeds = _draw_set(split_rotmats(store, split), draws)

    def perturb(make):
        def f(i, clean):
            noisy, vis = make(np.random.default_rng(seeds[i]), clean)
            return noisy.astype(np.float32), vis
        return f
    return tune_error_models(clips, skel, {n: perturb(m) for n, m in models.items()}, split=split,
                             methods=("savgol", "slerp_savgol"))


def score_model(model, seqs, skel, models, tuning, draws) -> dict:
    """{error model: {"<method>/<frames>": MPJPE mm (mean over draws and clips), "info/...", ...}}."""
    from posebert_jax.evaluation.baseline_tuning import params_for
    T = model.window
    gts = [positions_from_rotmats(s, skel) for s in seqs]
    out = {}
    for name, make in models.items():
        sg, ssg = params_for(tuning, name, "savgol"), params_for(tuning, name, "slerp_savgol")
        acc: dict[str, list] = {}
        t_model = []
        for seed in range(draws):
            for k, clean in enumerate(seqs):
                rng = np.random.default_rng(1000 * seed + k)
                noisy, vis = make(rng, clean)
                noisy = noisy.astype(np.float32)
                preds = {
                    "input": baselines.fill_nearest(noisy, vis),
                    "savgol": baselines.savgol_baseline(noisy, vis, **sg),
                    "slerp": baselines.fill_slerp(noisy, vis),
                    "slerp+sg": baselines.savgol_baseline(baselines.fill_slerp(noisy, vis), **ssg),
                }
                preds["model"] = refine_rotmats(model, noisy, vis, RAW)[0]
                t0 = time.perf_counter()
                preds["refine"], info = refine_rotmats(model, noisy, vis)
                t_model.append((time.perf_counter() - t0) / len(clean))
                _, _, gap_len, dist = gap_structure(vis)
                sel = {"all": np.ones(len(clean), bool)}
                if not vis.all():
                    sel["missing"] = ~vis
                if "gaps" in name:
                    sel["around"] = vis & (dist <= T) & (np.convolve(~vis, np.ones(2 * T + 1),
                                                                     "same") > 0)
                for meth, R in preds.items():
                    pe = metrics.mpjpe(positions_from_rotmats(R, skel), gts[k], reduce=False)
                    for s_name, m in sel.items():
                        acc.setdefault(f"{meth}/{s_name}", []).append(1000 * pe[m].mean())
                acc.setdefault("info/outliers", []).append(info["outliers"])
                acc.setdefault("info/noise", []).append(info["noise_estimate_rad"])
        out[name] = {**{k: float(np.mean(v)) for k, v in acc.items()},
                     "refine ms/frame": 1000 * float(np.median(t_model))}
        print(json.dumps({"error model": name, **out[name]}), flush=True)
    return out


METHODS = ["input", "savgol", "slerp", "slerp+sg", "model", "refine"]


def table(per_model: list[dict], tuning: dict) -> str:
    """One Markdown line per (error model, frames): mean (min-max) over the models, refine / SG
    of the means, the tuned SG values and the win rule's verdict."""
    from posebert_jax.evaluation.baseline_tuning import params_for
    from posebert_jax.evaluation.spread import format_cell, summarise, verdict
    lines = [f"{len(per_model)} model(s) (training seeds); SG tuned per error model on the "
             f"{tuning['split']!r} split ({tuning['budget']} trials each); cells: mean (min-max) "
             "over the models; verdict: the win rule (margin > the larger spread).", "",
             "| error model | frames | " + " | ".join(METHODS) + " | refine/SG | SG (w, o) | "
             "slerp+SG (w, o) | noise est. | outliers | verdict |",
             "|---|---|" + "---|" * (len(METHODS) + 6)]
    for name in per_model[0]:
        rows = [m[name] for m in per_model]
        sg = tuple(params_for(tuning, name, "savgol").values())
        ssg = tuple(params_for(tuning, name, "slerp_savgol").values())
        for s_name in ("all", "missing", "around"):
            if f"input/{s_name}" not in rows[0]:
                continue
            vals = {m: summarise(r[f"{m}/{s_name}"] for r in rows) for m in METHODS}
            ratio = vals["refine"]["mean"] / vals["savgol"]["mean"]
            v = verdict(vals)
            lines.append(f"| {name} | {s_name} | " + " | ".join(format_cell(vals[m]) for m in METHODS)
                         + f" | {ratio:.2f} | {sg} | {ssg} | "
                           f"{np.mean([r['info/noise'] for r in rows]):.3f} | "
                           f"{np.mean([r['info/outliers'] for r in rows]):.0f} | {v['text']} |")
    return "\n".join(lines)


def main(argv=None):
    args = build_parser().parse_args(argv)
    paths = args.model or train_seeds(args)
    models = [load_refine_model(p) for p in paths]
    store = MotionStore.open(args.store or models[0].data_cfg.store)
    for split in (args.split, args.tune_split):
        if split not in store.splits:
            raise SystemExit(f"{store.path}: no split {split!r} (it has {', '.join(store.splits)})")
    seqs = split_rotmats(store, args.split)
    skel = store.skeleton
    chosen = {n: m for n, m in error_models().items() if not args.only or args.only in n}
    tuning = tune_filters(store, args.tune_split, skel, chosen, args.draws)
    per_model = [score_model(m, seqs, skel, chosen, tuning, args.draws) for m in models]
    print("\n" + table(per_model, tuning))
    if args.json:
        from posebert_jax.common.files import write_json
        write_json(args.json, {"models": [str(p) for p in paths], "split": args.split,
                               "tuning": tuning, "per_model": per_model})


if __name__ == "__main__":
    main()
