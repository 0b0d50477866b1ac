"""Study: which levers make PoseBERT generalise from minutes of LAFAN1 MoCap.

    posebert-jax sweep experiments/lafan_levers.py [--only paper_from_input ...] [--jobs N]
    posebert-jax sweep experiments/lafan_levers.py --print-commands

Each variant = the `lafan` preset + overrides, trained for the same number of steps on the
train split, best checkpoint by val, then scored on SPLIT (validation: a lever is chosen there;
denoise with 0.05 rad noise, fill 30% dropped frames; MPJPE mm). The tables below were measured
on the test split; rerun on validation before choosing from them. The runner writes results.md / .csv;
finished variants are skipped on a rerun, interrupted ones resume. (Work dirs are named after
the overrides, hashed since they are long; `--only` also takes the variant names below.)

Measured on a shared 2-core CPU (1200 steps, B=32, T=16; input 48.6 / 11.7, Savitzky-Golay
24.9 / 12.4; ms/step includes validation and other jobs on the machine):

| variant (cumulative, see VARIANTS) | denoise | fill | ms/step |
|---|---|---|---|
| paper_mean_start | 59.9 | 67.7 | 134 |
| paper_from_input | 41.4 | 35.0 | 130 |
| no_random_poses | 35.7 | 26.8 | 140 |
| matched_tasks (half the windows clean, mask <= 40%) | 40.1 | 21.5 | 128 |
| linear_fill | 40.4 | 18.1 | 148 |
| linear_fill_small (D=128) | 41.3 | 18.3 | 66 |
| start_filter | 33.9 | 16.8 | 181 |
| start_filter_sine | 33.5 | 17.2 | 160 |
| position_loss_small | 29.6 | 17.0 | 74 |
| gated_filter_small | 28.3 | 17.0 | 80 |
| noise_conditioning_small (the lafan preset until session 3) | 29.0 | 12.9 | 73 |
| no_augmentation (measured before visible_gate) | 28.7 | 13.2 | 74 |

At 1200 steps nothing overfits yet, so augmentation shows no effect here; the demo trains the
preset for 5000 steps (best validation step near the end, see its report).

visible_gate_small (= the lafan preset since session 3) was measured with
benchmarks/steps_to_win.py instead (`--split test`; the demo's 5000-step cosine schedule, checkpoints every 250
steps, the best-by-validation pick a demo stopped there would report; 1 core of a 2-core Xeon):

| steps | noise_conditioning_small: denoise / fill (visible frames) | visible_gate_small |
|---|---|---|
| 1250 | 24.6 / 13.2 (7.0) | 23.3 / 9.1 (0.1) |
| 2000 | 23.2 / 13.3 (7.1) | 21.9 / 8.9 (0.1) |
| 2750 | 22.5 / 11.8 (5.6) | 21.1 / 8.5 (0.1) |
| first step beating SG and the input on both tasks | 3500 | 1250 |

The gate keeps clean visible frames within 0.1 mm of their input; the fill task's missing
frames get worse (28-30 mm against 26-28 at the same steps; slerp 26.0), so slerp still fills
best overall (7.8).
"""
# The split the sweep scores its points on: every choice made from a study is made on
# validation; the test split is for the final report only (the numbers quoted above were
# measured on the test split).
SPLIT = "val"
# The starting point: the paper's recipe (12.5% average block masking, 0.05 rad noise on every
# window, 10% random poses, rotation loss only) on a D=256 model that regresses from its input
# (the measured lever), masked frames copied from the nearest visible one. The preset's later
# levers are switched off here explicitly (the variants below add them back one by one).
PAPER_FROM_INPUT = ["model.dim=256", "model.num_heads=4", "model.head_dim=64", "model.mlp_dim=512",
                    "model.init_fill='nearest'", "model.start_filter=0", "model.visible_gate=False",
                    "model.start_filter_gate=False", "model.noise_conditioning=False",
                    "mask.random_pose=True", "mask.noise_prob=1.0", "mask.mask_upper=0.25",
                    "train.position_weight=0.0"]
NO_RANDOM_POSES = PAPER_FROM_INPUT + ["mask.random_pose=False"]
MATCHED = NO_RANDOM_POSES + ["mask.noise_prob=0.5", "mask.mask_upper=0.4"]
LINEAR = MATCHED + ["model.init_fill='linear'"]
SMALL = ["model.dim=128", "model.num_heads=4", "model.head_dim=32", "model.mlp_dim=256"]
FILTER = LINEAR + ["model.start_filter=9"]

# The `lafan` preset's recipe until session 3, then with clean visible frames passed through.
NOISE_CONDITIONING = FILTER + ["train.position_weight=10.0", "model.start_filter_gate=True",
                               "model.noise_conditioning=True"] + SMALL
PRESET = NOISE_CONDITIONING + ["model.visible_gate=True"]

# Cumulative; each row adds one lever to an earlier one. The `lafan` preset is
# "visible_gate_small".
VARIANTS: dict[str, list[str]] = {
    "paper_mean_start": PAPER_FROM_INPUT + ["model.init_from='mean'"],
    "paper_from_input": PAPER_FROM_INPUT,
    "no_random_poses": NO_RANDOM_POSES,
    "matched_tasks": MATCHED,
    "linear_fill": LINEAR,
    "linear_fill_small": LINEAR + SMALL,
    "sine_pe": LINEAR + ["model.pos_encoding='sine'"],
    "start_filter": FILTER,
    "start_filter_sine": FILTER + ["model.pos_encoding='sine'"],
    "position_loss": FILTER + ["train.position_weight=10.0"],
    "position_loss_small": FILTER + ["train.position_weight=10.0"] + SMALL,
    "gated_filter_small": FILTER + ["train.position_weight=10.0", "model.start_filter_gate=True"] + SMALL,
    "noise_conditioning_small": NOISE_CONDITIONING,
    "visible_gate_small": PRESET,
    "no_augmentation": PRESET + ["augment.yaw=False", "augment.mirror=False",
                                 "augment.time_warp=False", "augment.reverse=False"],
}


BASE = "lafan"
FIXED = {"train.steps": 1200, "train.eval_every": 200, "train.time_limit_s": 0.0}


def _as_dict(overrides: list[str]) -> dict:
    """["k=v", ...] -> {k: v} as --set parses them (a later repeat of a key wins, as there)."""
    from posebert_jax.config.loading import _parse_value
    return {k: _parse_value(v) for k, _, v in (o.partition("=") for o in overrides)}


def get_sweep() -> list[dict]:
    return [_as_dict(v) for v in VARIANTS.values()]


def label(point: dict) -> str:
    return next(name for name, v in VARIANTS.items() if _as_dict(v) == point)
