"""How many training steps a recipe needs before PoseBERT beats the input and Savitzky-Golay on
both demo tasks (denoise and fill of a LAFAN1 split: validation unless told otherwise).

    taskset -c 0 python benchmarks/steps_to_win.py --out /tmp/stw_base --steps 4000 --every 250
    taskset -c 0 python benchmarks/steps_to_win.py --out /tmp/stw_gate --steps 4000 --every 250 \
        --set model.visible_gate=True [--json stw.json]

It trains the `lafan` preset (plus `--set` overrides) exactly as `posebert-jax demo` trains its
main model (same loop, validation every `--every` steps, the cosine schedule of the preset's own
`train.steps`, so step k of this run is step k of a demo run that the time limit stops at k),
keeping a checkpoint every `--every` steps. Then it scores every checkpoint with the demo's
evaluation code (`evaluate_sequences` with DENOISE / FILL on `--split`, default "val": a recipe
or a budget is chosen on validation; `--split test` only for the final report), against the
input and Savitzky-Golay tuned per task on validation (`tasks.tune_baselines`), and prints, per
step: validation loss, denoise MPJPE, fill MPJPE (all frames, missing and visible frames), and
the demo's pick at that step (the best checkpoint by validation so far, what a demo stopped
there would report). The last line names the first step whose demo pick beats Savitzky-Golay
and the input on both tasks. ms/step is the training loop's own (validation and checkpoint
saves included, evaluation excluded); run it pinned to one core as a stand-in for a slow CPU.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import time
from functools import partial
from pathlib import Path


def _visible_mpjpe(r: dict) -> float:
    """MPJPE of the visible frames, from the all-frames and missing-frames means."""
    n, nm = r["frames"], r.get("frames_missing", 0.0)
    return (r["mpjpe"] * n - r.get("mpjpe_missing", 0.0) * nm) / max(n - nm, 1.0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="work folder (the run goes to OUT/run)")
    p.add_argument("--config", default="lafan")
    p.add_argument("--steps", type=int, default=4000, help="steps to train (stop)")
    p.add_argument("--every", type=int, default=250, help="checkpoint + validation interval")
    p.add_argument("--schedule", type=int, default=0,
                   help="cosine horizon (optim.decay_steps); 0 = the preset's train.steps, as in the demo")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    p.add_argument("--json", help="write every number here")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--split", default="val",
                   help="the split every checkpoint and baseline is scored on (default: %(default)s; "
                        "test only for a final report, never to pick a recipe)")
    return p


def main(argv=None) -> dict:
    a = build_parser().parse_args(argv)

    from posebert_jax.bench.machine import jax_matmul_peak
    from posebert_jax.common.files import write_json
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.data.sources.lafan import ensure_lafan
    from posebert_jax.evaluation.baseline_tuning import markdown_table
    from posebert_jax.evaluation.evaluate import DENOISE, FILL, evaluate_sequences, split_rotmats
    from posebert_jax.evaluation.tasks import score_task, tune_baselines
    from posebert_jax.training.checkpoint import RunCheckpointer
    from posebert_jax.training.train import TrainState, train_and_evaluate

    peak = jax_matmul_peak(4096, "float32", 5)
    store = ensure_lafan(None)
    cfg = load_config(a.config)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, store=str(store.path)))
    cfg = apply_overrides(cfg, list(a.set))
    horizon = a.schedule or cfg.optim.decay_steps or cfg.train.steps
    n_ckpt = a.steps // a.every + 1
    cfg = apply_overrides(cfg, [f"train.steps={a.steps}", f"optim.decay_steps={horizon}",
                                f"train.eval_every={a.every}", f"ckpt.every={a.every}",
                                f"ckpt.keep={n_ckpt}", "train.time_limit_s=0.0",
                                "train.early_stop_patience=0"])
    out = Path(a.out)
    res = train_and_evaluate(cfg, out / "run", store=store, progress=not a.no_progress)
    trainer, window = res["trainer"], res["config"].data.window
    val = {h["step"]: h["loss"] for h in res["history"] if h["kind"] == "val"}

    if a.split not in store.splits:
        raise SystemExit(f"{store.path}: no split {a.split!r} (it has {', '.join(store.splits)})")
    scored = split_rotmats(store, a.split)
    sk = store.skeleton
    t_eval = time.perf_counter()
    # the filters tuned on validation (their values printed below), as every report tunes them
    tuning = tune_baselines(store, tasks=("denoise", "fill"))
    base = {name: score_task(scored, sk, task, model=None, tuning=tuning,
                             methods=("input", "slerp", "savgol"), full_metrics=False)
            for name, task in (("denoise", DENOISE), ("fill", FILL))}
    ckpt = RunCheckpointer(out / "run", keep=n_ckpt, read_only=True)
    like = trainer.checkpoint_tree(TrainState(res["last_params"], trainer.tx.init(res["last_params"]), 0))
    rows = []
    for step in ckpt.steps():
        params = ckpt.restore(like, step=step).state["params"]
        fn = partial(trainer.predict, params)
        r = {"step": step, "val_loss": val.get(step)}
        for name, task in (("denoise", DENOISE), ("fill", FILL)):
            e = evaluate_sequences(scored, sk, task, predict_fn=fn, window=window,
                                   methods=("posebert",), full_metrics=False)["posebert"]
            r[name] = e["mpjpe"]
            if name == "fill":
                r["fill_missing"], r["fill_visible"] = e["mpjpe_missing"], _visible_mpjpe(e)
        rows.append(r)
    eval_s = time.perf_counter() - t_eval

    def beats(r):
        return all(r[t] < min(base[t]["input"]["mpjpe"], base[t]["savgol"]["mpjpe"])
                   for t in ("denoise", "fill"))

    # The demo's pick at step k: the best validation so far (ties: the earlier step).
    best, first_win = None, None
    for r in rows:
        if r["val_loss"] is not None and math.isfinite(r["val_loss"]) and (
                best is None or r["val_loss"] < best["val_loss"]):
            best = r
        pick = best or r
        r["pick_step"], r["pick_denoise"], r["pick_fill"] = pick["step"], pick["denoise"], pick["fill"]
        r["pick_beats_sg_and_input"] = beats(pick)
        r["beats_sg_and_input"] = beats(r)
        if first_win is None and r["pick_beats_sg_and_input"]:
            first_win = r["step"]

    b = {t: {m: round(base[t][m]["mpjpe"], 2) for m in ("input", "slerp", "savgol")} for t in base}
    b["fill_missing"] = {m: round(base["fill"][m]["mpjpe_missing"], 2) for m in ("input", "slerp", "savgol")}
    print(f"\n{a.config} + {a.set or 'nothing'}, scored on the {a.split!r} split: "
          f"{res['steps']} steps, {res['seconds']:.0f} s, "
          f"{res['ms_per_step']:.1f} ms/step (validation + checkpoints included); "
          f"1-core-pinned? see taskset; jitted 4096^3 fp32 matmul {peak:.1f} GFLOP/s; eval {eval_s:.0f} s")
    print(f"baselines: denoise input {b['denoise']['input']} / SG {b['denoise']['savgol']}; "
          f"fill input {b['fill']['input']} / SG {b['fill']['savgol']} / slerp {b['fill']['slerp']} "
          f"(missing frames: input {b['fill_missing']['input']}, slerp {b['fill_missing']['slerp']})\n")
    print(markdown_table(tuning) + "\n")
    print("| step | val loss | denoise | fill | fill missing | fill visible | beats SG+input | "
          "demo pick (best val) | pick denoise | pick fill | pick wins |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        v = "-" if r["val_loss"] is None else f"{r['val_loss']:.3f}"
        print(f"| {r['step']} | {v} | {r['denoise']:.2f} | {r['fill']:.2f} | {r['fill_missing']:.2f} | "
              f"{r['fill_visible']:.2f} | {'yes' if r['beats_sg_and_input'] else 'no'} | "
              f"{r['pick_step']} | {r['pick_denoise']:.2f} | {r['pick_fill']:.2f} | "
              f"{'yes' if r['pick_beats_sg_and_input'] else 'no'} |")
    print(f"\nfirst step whose demo pick beats Savitzky-Golay and the input on both tasks: "
          f"{first_win if first_win is not None else 'none within ' + str(res['steps'])}")
    result = {"config": a.config, "overrides": a.set, "split": a.split, "steps": res["steps"],
              "seconds": round(res["seconds"], 1), "ms_per_step": round(res["ms_per_step"], 2),
              "matmul_peak_gflops": round(peak, 1), "schedule_steps": horizon,
              "baselines": b, "baseline_tuning": tuning, "rows": rows, "first_win_step": first_win,
              "eval_seconds": round(eval_s, 1)}
    if a.json:
        write_json(a.json, result)
    return result


if __name__ == "__main__":
    main()
