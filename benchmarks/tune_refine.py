"""Choose refine's finishing knobs (noise fallback, its Savitzky-Golay filters) on validation.

    python benchmarks/tune_refine.py --model runs/refine_wideval/seed0 runs/refine_wideval/seed1 \
        runs/refine_wideval/seed2 --json runs/refine_wideval/tune_val.json

(the README's models: trained on the default LAFAN1 store, `posebert-jax prepare lafan`, whose
validation split holds both clips: `--test2-val-fraction 0.1`, the default).

Every error model of benchmarks/refine_robustness.py, the same draws, on --split (validation;
the test split is refused: it is for the final report). The search and its objective are
`posebert_jax.inference.refine_tuning`'s (20 trials). Prints the trials and the chosen values;
RefineOptions' defaults are these values (its comment names the run).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from refine_robustness import error_models  # noqa: E402

from posebert_jax.data.store import MotionStore  # noqa: E402
from posebert_jax.evaluation.baseline_tuning import check_tuning_split  # noqa: E402
from posebert_jax.evaluation.evaluate import split_rotmats  # noqa: E402
from posebert_jax.inference.refine import load_refine_model  # noqa: E402
from posebert_jax.inference.refine_tuning import BUDGET, tune_finishing  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", nargs="+", required=True,
                    help="work dirs or exported weights files, one per training seed")
    ap.add_argument("--store", default=None, help="the clips' store (default: the first model's)")
    ap.add_argument("--split", default="val", help="the tuning split (default: %(default)s; "
                                                   "'test' is refused)")
    ap.add_argument("--draws", type=int, default=2, help="noise draws per clip and model")
    ap.add_argument("--budget", type=int, default=BUDGET, help="trials (default: %(default)s)")
    ap.add_argument("--only", default=None, help="substring of the error models to use")
    ap.add_argument("--json", default=None)
    return ap


def main(argv=None):
    a = build_parser().parse_args(argv)
    try:
        check_tuning_split(a.split, "tune_refine")
    except ValueError as e:
        raise SystemExit(str(e)) from None
    models = [load_refine_model(p) for p in a.model]
    store = MotionStore.open(a.store or models[0].data_cfg.store)
    if a.split not in store.splits:
        raise SystemExit(f"{store.path}: no split {a.split!r} (it has {', '.join(store.splits)})")
    seqs = split_rotmats(store, a.split)
    chosen = {n: m for n, m in error_models().items() if not a.only or a.only in n}
    t0 = time.perf_counter()
    res = tune_finishing(models, seqs, store.skeleton, chosen, split=a.split, draws=a.draws,
                         budget=a.budget)
    for k, (knobs, s) in enumerate(res["trials"]):
        print(f"trial {k:2d}  {s:.5f}  {json.dumps(knobs)}")
    print(f"\n{len(models)} model(s), {len(chosen)} error models, {a.draws} draws, split "
          f"{a.split!r}, {time.perf_counter() - t0:.0f} s")
    print(f"default {res['default_score']:.5f} -> best {res['score']:.5f} "
          f"(geometric mean of 1 mm + MPJPE x{np.exp(res['score'] - res['default_score']):.3f})")
    print("RefineOptions(" + ", ".join(f"{k}={v!r}" for k, v in res["best"].items()) + ")")
    if a.json:
        from posebert_jax.common.files import write_json
        write_json(a.json, {**res, "models_paths": [str(p) for p in a.model]})


if __name__ == "__main__":
    main()
