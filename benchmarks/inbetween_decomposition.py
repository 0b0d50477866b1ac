"""Where a model's in-betweening error comes from: its rotations or the root path.

    python benchmarks/inbetween_decomposition.py --workdir runs/lafan_long [--split test] [--last]

On the LAFAN1 transition windows of `evaluation.inbetween` (10 context frames, one target, 5 / 15 /
30 missing frames between; canonicalised; L2P normalised by the train split), L2P of global
positions for each mix of local rotations {Interpolation (slerp), the model, ground truth} and
root path {linear interpolation, ground truth}, as a ratio to Interpolation's:

    model rot + interp root   what `evaluate` reports for the model
    model rot + true root     what a model that also predicted the root perfectly would score
    true rot + interp root    what perfect rotations with the interpolated root score (the
                              bound for a rotations-only model such as PoseBERT)
"""
from __future__ import annotations

import argparse
import os

import numpy as np

from posebert_jax.evaluation import baselines, inbetween, metrics
from posebert_jax.evaluation.evaluate import load_sequence_model, split_clips
from posebert_jax.maths import np_rotations as npr


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", required=True, help="a trained run folder (window >= 41 frames)")
    p.add_argument("--split", default="val", help="split to score (default: %(default)s; the test split only for a final report)")
    p.add_argument("--last", action="store_true", help="last checkpoint instead of best/")
    p.add_argument("--lengths", type=int, nargs="+", default=list(inbetween.INBETWEEN_LENGTHS))
    a = p.parse_args(argv)
    best = not a.last and os.path.isdir(os.path.join(a.workdir, "best"))
    model, _, store = load_sequence_model(a.workdir, best=best)
    sk, up = store.skeleton, (store.manifest or {}).get("up_axis", "y")
    seqs, roots = split_clips(store, a.split)
    tr, trr = split_clips(store, "train")
    fwd = (0.0, 1.0, 0.0)
    rot, root = inbetween.lafan_windows(seqs, roots, 65, 40)
    if rot is None:
        p.error(f"{a.workdir}: split {a.split!r} has no sequence longer than 65 frames")
    rot, root = inbetween.canonicalise_windows(rot, root, sk, n_past=10, up_axis=up, forward_axis=fwd)
    mean, std = inbetween.lafan_position_stats(tr, trr, sk, n_past=10, up_axis=up, forward_axis=fwd)
    print(f"{a.workdir}: {len(rot)} windows of split {a.split!r}; L2P / Interpolation's\n")
    print("| transition | interp L2P | model rot + interp root | model rot + true root | "
          "true rot + interp root |\n|---|---|---|---|---|")
    for n in a.lengths:
        L = 10 + n + 1
        if L > model.window:
            print(f"| {n} | not measurable: {L} frames > the model's window {model.window} | | | |")
            continue
        r, t = rot[:, :L], root[:, :L]
        _, P = npr.forward_kinematics(r, sk.offsets, sk.parents, t)
        trans = slice(10, 10 + n)
        mask = np.zeros((len(r), L), np.float32)
        mask[:, :10] = 1.0
        mask[:, -1] = 1.0
        interp_r, interp_t = baselines.fill_slerp(r, mask), baselines.fill_linear(t, mask, axis=1)
        pb = model.run_windows(r.astype(np.float32), t.astype(np.float32), mask).astype(np.float64)

        def l2p(rr, tt):
            _, PP = npr.forward_kinematics(rr, sk.offsets, sk.parents, tt)
            return float(metrics.l2p(PP[:, trans], P[:, trans], mean, std))
        base = l2p(interp_r, interp_t)
        print(f"| {n} | {base:.3f} | {l2p(pb, interp_t) / base:.2f}x | {l2p(pb, t) / base:.2f}x | "
              f"{l2p(r, interp_t) / base:.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
