"""End to end: `posebert-jax refine` on a file made from a real test clip (noise + a long gap).

    python benchmarks/refine_real_clip.py --model RUN_DIR [--gap 40] [--noise 0.05] [--out DIR]

Writes DIR/in.npz (the run's test split, first sequence: rotmats with Gaussian axis-angle noise,
`--gap` frames set to NaN and mask 0, trans), runs the real command line on it, and prints the
MPJPE (mm, FK root at the origin) of the input (nearest fill), nearest + Savitzky-Golay, slerp
interpolation (+ SG) and the refined file, on all frames, inside the gap and on the observed
frames within one window of it. Files derived from real clips stay in DIR (never commit them).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from posebert_jax.evaluation import baselines
from posebert_jax.evaluation import metrics
from posebert_jax.evaluation.evaluate import positions_from_rotmats
from posebert_jax.data.masking import rotation_noise
from posebert_jax.inference.refine import load_refine_model
from posebert_jax.data.store import MotionStore


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True, help="a work dir or an exported weights file")
    ap.add_argument("--store", default=None, help="the clips' store (default: the run's)")
    ap.add_argument("--gap", type=int, default=40)
    ap.add_argument("--noise", type=float, default=0.05)
    ap.add_argument("--start", type=int, default=500, help="first frame of the gap")
    ap.add_argument("--out", default="/tmp/refine_real_clip")
    ap.add_argument("--split", default="val",
                    help="the split whose first clip is used (default: %(default)s; the test split only for a final report)")
    args = ap.parse_args()
    model = load_refine_model(args.model)
    store = MotionStore.open(args.store or model.data_cfg.store)
    i = store.split_sequences(args.split)[0]
    clean = np.asarray(store.sequence_rotmats(i), np.float32)
    trans = np.asarray(store.sequence_root_translation(i), np.float32)
    F = len(clean)
    noisy = rotation_noise(np.random.default_rng(0), clean, args.noise)
    vis = np.ones(F, bool)
    g0, g1 = args.start, args.start + args.gap
    vis[g0:g1] = False
    noisy[~vis] = np.nan
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    inp, out = out_dir / "in.npz", out_dir / "refined.npz"
    np.savez(inp, rotmats=noisy, trans=trans, mask=vis.astype(np.float32))
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "posebert_jax.cli", "refine", "--model", args.model,
           "--input", str(inp), "--out", str(out), "--force"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    print(res.stdout.strip(), res.stderr.strip()[-2000:], sep="\n")
    print(f"command wall time {time.perf_counter() - t0:.1f}s (incl. start-up and compile)")
    if res.returncode:
        sys.exit(res.returncode)
    with np.load(out) as z:
        refined = z["rotmats"]
        assert np.all(np.isfinite(refined)) and np.all(np.isfinite(z["trans"]))
    obs = np.where(vis[:, None, None, None], noisy, 0.0)
    preds = {"input (nearest)": baselines.fill_nearest(obs, vis),
             "nearest + SG": baselines.savgol_baseline(obs, vis),
             "slerp": baselines.fill_slerp(obs, vis),
             "slerp + SG": baselines.savgol_baseline(baselines.fill_slerp(obs, vis)),
             "refine": refined}
    gt = positions_from_rotmats(clean, store.skeleton)
    T = model.window
    sel = {"all": np.ones(F, bool), "inside gap": ~vis,
           f"around (+-{T} observed)": vis & (np.arange(F) >= g0 - T) & (np.arange(F) < g1 + T)}
    print(f"\n{store.sequences[i].name}: {F} frames, noise {args.noise} rad, gap {g0}:{g1}\n")
    print("| method | " + " | ".join(sel) + " |")
    print("|---|" + "---|" * len(sel))
    for name, R in preds.items():
        pe = 1000 * metrics.mpjpe(positions_from_rotmats(R, store.skeleton), gt, reduce=False)
        print(f"| {name} | " + " | ".join(f"{pe[m].mean():.1f}" for m in sel.values()) + " |")


if __name__ == "__main__":
    main()
