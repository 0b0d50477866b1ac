"""`refine` against the baselines on the error models real per-frame estimators make.

    python benchmarks/refine_robustness.py --model /tmp/refine_run [--split test] [--seeds 3]

For each error model applied to the clean test clips (MPJPE mm, FK root at the origin, mean over
seeds): the input (missing frames = nearest observed), nearest-fill + Savitzky-Golay (9, 2),
slerp interpolation of missing frames (+ SG), the model alone (sliding windows, no refine
steps) and `refine` (outlier rejection, long-gap prefill + blend, noise fallback). For gap
models also the error inside the gaps and on the observed frames around them (+-T).
Prints one Markdown table; numbers depend on the model, so rerun after training.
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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True, help="a work dir or an exported weights file")
    ap.add_argument("--store", default=None, help="the clips' store (default: the run's)")
    ap.add_argument("--split", default="val",
                    help="split to score (default: %(default)s: refine's thresholds are chosen here; --split test for the final report)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--only", default=None, help="substring of the error models to run")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    model = load_refine_model(args.model)
    store = MotionStore.open(args.store or model.data_cfg.store)
    seqs = split_rotmats(store, args.split)
    skel = store.skeleton
    T = model.window
    gts = [positions_from_rotmats(s, skel) for s in seqs]
    rows = []
    for name, make in error_models().items():
        if args.only and args.only not in name:
            continue
        acc: dict[str, list] = {}
        t_model = []
        for seed in range(args.seeds):
            for k, clean in enumerate(seqs):
                rng = np.random.default_rng(1000 * seed + k)
                noisy, vis = make(rng, clean)
                noisy = noisy.astype(np.float32)
                preds = {
                    "input": baselines.fill_nearest(noisy, vis),
                    "savgol": baselines.savgol_baseline(noisy, vis),
                    "slerp": baselines.fill_slerp(noisy, vis),
                    "slerp+sg": baselines.savgol_baseline(baselines.fill_slerp(noisy, vis)),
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
        row = {"error model": name, **{k: float(np.mean(v)) for k, v in acc.items()},
               "refine ms/frame": 1000 * float(np.median(t_model))}
        rows.append(row)
        print(json.dumps(row), flush=True)
    meths = ["input", "savgol", "slerp", "slerp+sg", "model", "refine"]
    print("\n| error model | frames | " + " | ".join(meths) + " | refine/SG | noise est. | outliers |")
    print("|---|---|" + "---|" * (len(meths) + 3))
    for r in rows:
        for s_name in ("all", "missing", "around"):
            if f"input/{s_name}" not in r:
                continue
            vals = " | ".join(f"{r[f'{m}/{s_name}']:.1f}" for m in meths)
            print(f"| {r['error model']} | {s_name} | {vals} | "
                  f"{r[f'refine/{s_name}'] / r[f'savgol/{s_name}']:.2f} | "
                  f"{r['info/noise']:.3f} | {r['info/outliers']:.0f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
