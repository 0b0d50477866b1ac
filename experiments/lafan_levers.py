"""Study: which levers make PoseBERT generalise from minutes of LAFAN1 MoCap.

    posebert-jax sweep experiments/lafan_levers.py [--only paper_from_input ...] [--jobs N]
    posebert-jax sweep experiments/lafan_levers.py --print-commands
    python benchmarks/seed_spread.py sweep experiments/lafan_levers.py --seeds 3 --jobs 2

Each variant = the `lafan` preset + overrides, trained for the same number of steps on the
train split, best checkpoint by val, then scored on SPLIT (validation: a lever is chosen there;
denoise with 0.05 rad noise, fill 30% dropped frames; MPJPE mm). The runner writes results.md /
.csv; finished variants are skipped on a rerun, interrupted ones resume. (Work dirs are named
after the overrides, hashed since they are long; `--only` also takes the variant names below.)

Measured over 3 training seeds on the validation split of the default store (985 frames of both
clips; 1,200 steps, B=32, T=16; one core per job of a 2-core AMD EPYC, both cores busy; input
49.3 / 12.3, tuned Savitzky-Golay 22.8 / 12.2 on the same frames). Cells: mean (min-max); "vs
parent": the change of the mean against the variant it adds one lever to, * where it exceeds the
larger of the two spreads (`posebert_jax.evaluation.spread`). Each lever the preset carries was
kept on these numbers:

| variant (parent) | denoise | fill | fill (missing frames) | vs parent | ms/step |
|---|---|---|---|---|---|
| paper_mean_start | 63.0 (59.0-66.8) | 67.7 (64.0-71.5) | 81.5 (77.9-84.2) | | 136 |
| paper_from_input (paper_mean_start) | 40.7 (39.0-41.7) | 35.3 (33.0-37.5) | 58.6 (56.4-63.0) | -22.3* / -32.3* / -22.9* | 136 |
| no_random_poses (paper_from_input) | 35.2 (34.2-36.3) | 27.6 (26.8-28.2) | 44.1 (44.1-44.2) | -5.5* / -7.7* / -14.5* | 124 |
| matched_tasks (no_random_poses) | 39.5 (39.2-39.7) | 22.4 (21.1-23.3) | 42.2 (40.7-43.1) | +4.3* / -5.2* / -1.9 | 124 |
| linear_fill (matched_tasks) | 39.6 (39.3-39.7) | 18.9 (18.1-19.6) | 33.1 (32.4-33.6) | +0.1 / -3.5* / -9.1* | 141 |
| linear_fill_small (linear_fill) | 40.7 (40.5-41.1) | 18.9 (18.5-19.3) | 32.4 (31.7-33.0) | +1.2* / +0.0 / -0.7 | 73 |
| sine_pe (linear_fill) | 39.0 (38.7-39.4) | 18.7 (18.3-19.5) | 33.1 (32.5-33.8) | -0.5 / -0.1 / -0.1 | 139 |
| start_filter (linear_fill) | 33.6 (33.4-33.8) | 17.5 (16.9-18.1) | 32.2 (31.7-32.6) | -6.0* / -1.4 / -1.0 | 143 |
| start_filter_sine (start_filter) | 33.0 (32.9-33.1) | 16.9 (16.6-17.4) | 31.9 (31.3-32.9) | -0.6* / -0.6 / -0.2 | 135 |
| position_loss (start_filter) | 27.7 (27.7-27.8) | 17.1 (16.5-17.4) | 30.7 (30.5-31.1) | -5.9* / -0.4 / -1.5* | 148 |
| position_loss_small (position_loss) | 28.7 (28.6-29.0) | 17.3 (16.5-17.8) | 30.9 (30.1-31.4) | +1.0* / +0.2 / +0.2 | 86 |
| gated_filter_small (position_loss_small) | 27.5 (27.3-27.7) | 17.2 (16.4-17.8) | 30.8 (30.0-31.3) | -1.2* / -0.1 / -0.1 | 74 |
| noise_conditioning_small (gated_filter_small) | 27.6 (27.4-27.7) | 12.7 (12.5-12.8) | 28.1 (28.1-28.2) | +0.0 / -4.6* / -2.7* | 74 |
| visible_gate_small = the `lafan` preset (noise_conditioning_small) | 26.8 (26.5-27.0) | 9.4 (9.2-9.5) | 29.6 (29.1-30.0) | -0.8* / -3.3* / +1.5* | 74 |
| no_augmentation (visible_gate_small) | 28.4 (27.8-28.8) | 9.8 (9.7-9.9) | 30.6 (30.2-31.1) | +1.6* / +0.4* / +1.0* | 72 |

What the levers buy, judged on validation: regressing from the input, no random poses, linear
filling of masked frames, the start filter, the position loss, the filter's gate, noise
conditioning and the visible-frame gate each win beyond the spread on at least one task and lose
on none, except two trades: matched tasks (half the windows clean, masks up to 40%) cost 4.3 mm
of denoise for 5.2 of fill, and the visible gate costs 1.5 mm on the missing frames for 3.3 on
fill overall (clean visible frames pass through). The small model (D=128) costs ~1 mm of denoise
at equal steps (+1.2, +1.0) for half the time per step: the preset takes it for the steps a time
budget buys (the demo). Sine positional encoding is within the spread of learned without the
filter and 0.6 mm ahead on denoise with it; on the finished preset (`ablation_architecture`)
it is within the spread. Augmentation (yaw, mirror, time warp, reverse) helps beyond the spread
on every task already at 1,200 steps.

An older table here was one seed on the test split, and the study then inherited the preset's
start-filter gate and noise conditioning in every variant (three variants were one config;
`tests/test_sweep.py` now fails on that); the table above replaces it.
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
