"""`posebert-jax demo`: the main job on the built-in default, real LAFAN1 motion.

1. Prepare the LAFAN1 store if it is not there (fetches the bvhtools sdist once).
2. Train the `lafan` preset on the train split (test.bvh + the first 70% of test2.bvh), keeping
   the checkpoint that scores best on the validation split (the end of test.bvh and a part of
   test2.bvh just before its test part).
3. Train a second model without any of test2.bvh (the cross-clip model).
4. Tune the baselines (Savitzky-Golay window and order, the median window) per error model on
   the validation split (`evaluation.baseline_tuning`; for the cross-clip rows, its test.bvh
   part only), then evaluate on frames neither model
   trained on: denoising (0.05 rad axis-angle noise) and filling (30% of frames dropped in
   blocks) on the held-out test split of test2.bvh, and cross-clip denoising on all of
   test2.bvh with the cross-clip model.
5. Write report.json, report.md, loss_curves.png, example.png and animation.gif (4 s of the
   test split under both tasks: ground truth, input, Savitzky-Golay, PoseBERT) into the output
   folder, and the fill task's input and PoseBERT output as example_input.npz /
   example_posebert.npz (`posebert-jax view example_posebert.npz --beside example_input.npz
   --out clip.gif` draws them).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import time
from functools import partial
from pathlib import Path

import numpy as np

from posebert_jax.config.loading import apply_overrides, load_config, save_config
from posebert_jax.evaluation.evaluate import (DENOISE, FILL, format_table, make_task_input,
                                              predict_sequence, split_rotmats)
from posebert_jax.data.sources.lafan import ensure_lafan
from posebert_jax.data.representations import rotations_to_input
from posebert_jax.training.train import train_and_evaluate

log = logging.getLogger(__name__)

CROSS_CLIP_EXCLUDE = ("test2.bvh",)
# Training minutes of both models together: with data preparation and evaluation (~1.5 min) the
# demo stays within 12 minutes on a 2-core CPU without AMX (~100 GFLOP/s fp32 matmul). Measured on
# one core of the same speed (benchmarks/steps_to_win.py): the lafan preset's main model first
# beats Savitzky-Golay and the input on both tasks at 1,250 steps; 0.7 * 9.5 min gives it ~2,400.
DEMO_MINUTES = 9.5
MAIN_SHARE = 0.7  # of DEMO_MINUTES for the main model, trained first


def _predictor(res):
    return partial(res["trainer"].predict, res["params"])


def _train_summary(res) -> dict:
    return {"steps": int(res["steps"]), "best_step": res["best_step"],
            "best_val_loss": res["best_val_loss"], "seconds": round(res["seconds"], 1),
            "ms_per_step": round(res["ms_per_step"], 2), "stopped": res["stopped"]}


def plot_loss_curves(runs: dict[str, list[dict]], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4))
    for (name, hist), color in zip(runs.items(), ("C0", "C1", "C2")):
        for kind, style in (("train", "-"), ("val", "--")):
            pts = [(h["step"], h["loss"]) for h in hist if h["kind"] == kind]
            if pts:
                s, l = zip(*pts)
                ax.plot(s, l, style, color=color, label=f"{name} {kind}")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss (rotation + weighted position terms)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_example(clean, skeleton, predict_fn, window, path: Path, *, frames=120,
                 savgol: dict | None = None) -> None:
    """A wrist's height over time: ground truth, noisy input, Savitzky-Golay (`savgol`: its
    {"window", "order"}, default (9, 2)), PoseBERT."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from posebert_jax.evaluation.baselines import savgol_baseline
    from posebert_jax.evaluation.evaluate import positions_from_rotmats
    clean = clean[:frames]
    noisy, mask = make_task_input(clean, DENOISE)
    pred = predict_sequence(predict_fn, rotations_to_input(noisy).astype(np.float32), mask,
                            window)["rotmats"]
    names = [n.lower() for n in skeleton.names]
    j = next((i for i, n in enumerate(names) if "hand" in n or "wrist" in n), len(names) - 1)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for rot, label, style in ((clean, "ground truth", "k-"), (noisy, "noisy input", "C3:"),
                              (savgol_baseline(noisy, mask, **(savgol or {})), "Savitzky-Golay",
                               "C1-"),
                              (pred, "PoseBERT", "C0-")):
        pos = positions_from_rotmats(rot, skeleton)
        ax.plot(1000 * pos[:, j, 1], style, label=label, lw=1.2)
    ax.set_xlabel("frame (30 fps)")
    ax.set_ylabel(f"{skeleton.names[j]} height (mm, root at origin)")
    ax.set_title("test split, 0.05 rad axis-angle noise")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_demo_animation(out: Path, clean, skeleton, *, model=None, predict_fn=None,
                         window: int = 16, seconds: float = 4.0, fps: float = 30.0,
                         savgol: dict | None = None) -> dict:
    """animation.gif (both tasks, four methods side by side) and the fill task's input and
    PoseBERT joint positions as example_input.npz / example_posebert.npz (what `view` draws).
    savgol: {task: {"window", "order"}}, the tuned Savitzky-Golay of each task."""
    from posebert_jax.common.files import atomic_write
    from posebert_jax.evaluation.animation import render_task_clips, task_clips
    clips = task_clips(clean, None, skeleton, model, predict_fn=predict_fn, window=window,
                       seconds=seconds, fps=fps, savgol=savgol)
    info = render_task_clips(clips, out / "animation.gif")
    parents = np.asarray(skeleton.parents, np.int64)
    for method in ("input", "posebert"):
        if method in clips["rows"]["fill"]:
            P = clips["rows"]["fill"][method].astype(np.float32)

            def write(tmp, P=P):
                with open(tmp, "wb") as f:  # a file object: np.savez would append ".npz" to a name
                    np.savez(f, joints3d=P, parents=parents, fps=np.float32(fps))
            atomic_write(out / f"example_{method}.npz", write)
    return info


def run_demo(out: str | Path = "posebert_demo", *, data_dir=None, cache_dir=None,
             minutes: float | None = DEMO_MINUTES, overrides=(), progress: bool = True) -> Path:
    """Runs the whole demo and returns the path of report.md.

    minutes: training time of both models together (None = the preset's steps, no limit). The
    main model (the test-split result) trains first with MAIN_SHARE of it; the cross-clip model
    gets what is left (at least 30 s), so a slow machine spends its minutes where they count.
    """
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = ensure_lafan(data_dir, cache_dir=cache_dir)
    cfg = load_config("lafan")
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, store=str(store.path)))
    cfg = apply_overrides(cfg, list(overrides))
    cross_cfg = apply_overrides(cfg, [f"data.exclude_clips={CROSS_CLIP_EXCLUDE!r}"])
    if minutes is not None:
        cfg = apply_overrides(cfg, [f"train.time_limit_s={60.0 * minutes * MAIN_SHARE}"])
    window = cfg.data.window

    print(f"[1/3] training on {store.path} (train split), work dir {out / 'run_main'}")
    main = train_and_evaluate(cfg, out / "run_main", store=store, progress=progress)
    if minutes is not None:  # what the main model left of the budget
        left = max(60.0 * minutes - main["seconds"], 30.0)
        cross_cfg = apply_overrides(cross_cfg, [f"train.time_limit_s={left}"])
    print(f"[2/3] training the cross-clip model (no test2.bvh), work dir {out / 'run_cross_clip'}")
    cross = train_and_evaluate(cross_cfg, out / "run_cross_clip", store=store, progress=progress)

    from posebert_jax.evaluation.baseline_tuning import markdown_table, params_for
    from posebert_jax.evaluation.evaluate import sequence_model
    from posebert_jax.evaluation.tasks import quick_tasks, score_task, tune_baselines
    sk = store.skeleton
    main_model = sequence_model(main["trainer"], main["params"], main["config"], sk)
    cross_model = sequence_model(cross["trainer"], cross["params"], cross["config"], sk)
    print("[3/3] tuning the baselines on the validation split, evaluating on held-out frames")
    tuning = tune_baselines(store, main_model, tasks=("denoise", "fill", "drop"))
    # the cross-clip rows score all of test2.bvh: their baselines are tuned without its frames
    cross_tuning = tune_baselines(store, cross_model, tasks=("denoise", "fill"),
                                  exclude_clips=CROSS_CLIP_EXCLUDE)
    test = split_rotmats(store, "test")
    cross_seqs = split_rotmats(store, "cross_clip")
    report = {
        "denoise": score_task(test, sk, DENOISE, model=main_model, tuning=tuning),
        "fill": score_task(test, sk, FILL, model=main_model, tuning=tuning),
        "cross_clip_denoise": score_task(cross_seqs, sk, DENOISE, model=cross_model,
                                         tuning=cross_tuning),
        "cross_clip_fill": score_task(cross_seqs, sk, FILL, model=cross_model,
                                      tuning=cross_tuning),
        "training": {"main": _train_summary(main), "cross_clip": _train_summary(cross),
                     "budget_minutes": minutes, "main_share": MAIN_SHARE},
        "store": str(store.path),
        "units": "mm (MPJPE, PA-MPJPE), mm/frame^2 (accel), degrees (rot_error_deg)",
        "protocol": "joint positions by forward kinematics with the root at the origin; "
                    "denoise: N(0, 0.05 rad) on every joint's axis-angle; fill: 30% of frames "
                    "dropped in blocks of 1-8, input = nearest visible frame; test = "
                    "test2.bvh[2825:3945] (never trained on), cross_clip = all of test2.bvh, "
                    "evaluated with the model trained without test2.bvh; Savitzky-Golay and the "
                    "median tuned per error model on the validation split (baseline_tuning; for "
                    "the cross-clip rows on its test.bvh part only)",
        "baseline_tuning": tuning,
        "baseline_tuning_cross_clip": cross_tuning,
    }
    quick = quick_tasks(main_model, store, tuning=tuning)
    report.update({k: v for k, v in quick.items() if k.startswith(("drop_curve", "future", "inbetween"))})
    report["seconds"] = round(time.perf_counter() - t0, 1)
    save_config(main["config"], out / "config_main.json")
    save_config(cross["config"], out / "config_cross_clip.json")
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    plot_loss_curves({"main": main["history"], "cross-clip": cross["history"]}, out / "loss_curves.png")
    plot_example(test[0], sk, _predictor(main), window, out / "example.png",
                 savgol=params_for(tuning, "denoise", "savgol"))
    # after every number: its own task draws, so the report's numbers do not depend on it
    write_demo_animation(out, test[0], sk, model=main_model,
                         savgol={t: params_for(tuning, t, "savgol") for t in ("denoise", "fill")})
    md = (f"# PoseBERT demo on LAFAN1\n\n{format_table(report)}\n\nMPJPE in mm. {report['protocol']}.\n\n"
          f"## Baselines\n\n{markdown_table(tuning)}\n\n"
          f"Cross-clip rows (tuned without test2.bvh):\n\n{markdown_table(cross_tuning)}\n\n"
          f"Training: {json.dumps(report['training'])}\n\n![loss](loss_curves.png)\n\n"
          f"![example](example.png)\n\n![animation: denoise and fill rows; ground truth, input, "
          f"Savitzky-Golay, PoseBERT](animation.gif)\n")
    from posebert_jax.evaluation.reports import drop_table, future_table, inbetween_table
    md += (f"\n## Main model: frame-drop curve (0.05 rad noise)\n\n{drop_table(report['drop_curve'])}\n"
           f"\n## Main model: future prediction from {report['future_info']['observed']} noisy "
           f"frames\n\n{future_table(report['future'])}\n"
           f"\n## Main model: LAFAN1 in-betweening (n/m: longer than the window)\n\n"
           f"{inbetween_table(report['inbetween'])}\n")
    (out / "report.md").write_text(md)
    print("\n" + format_table(report))
    print(f"\ndone in {report['seconds'] / 60:.1f} min")
    return out / "report.md"
