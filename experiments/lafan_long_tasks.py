"""Study: levers for the tasks beyond denoise / fill (future prediction, in-betweening) on the
`lafan_long` recipe (T=48), and the paper's recurrent baseline on the same recipe.

    posebert-jax sweep experiments/lafan_long_tasks.py [--jobs 2]     # runs/sweeps/lafan_long_tasks/
    posebert-jax sweep experiments/lafan_long_tasks.py --print-commands
    # then every task, the variants side by side (same validation windows and draws):
    cd runs/sweeps/lafan_long_tasks && posebert-jax evaluate --workdir model.extrapolate=0.0 \
        --splits val --compare tail=mask.tail_prob=0.3,model.extrapolate=0.0 ext=base ... --no-report
    # over seeds: train points per seed, then their future / in-betweening rows side by side
    python benchmarks/seed_spread.py sweep experiments/lafan_long_tasks.py --seeds 3 --jobs 2 \
        --only base model.extrapolate=0.0
    python benchmarks/seed_spread.py points experiments/lafan_long_tasks.py --main base \
        --compare off=model.extrapolate=0.0

The base point is the preset as it is now (`model.extrapolate=0.8`) at 3,000 steps; the others
turn the extrapolation off, as the preset was when they were measured. The bi-GRU point shares
the "extrapolation off" point's recipe (3,000 steps, no extrapolation): compare it with that
row, not with the 9,000-step preset. For the preset's own recipe, both models trained alike
(9,000 steps, the extrapolation, best-by-validation checkpoint) over seeds:
`python benchmarks/seed_spread.py tasks --config lafan_long --compare bigru --seeds 3`.

The sweep's own table scores denoise / fill on SPLIT (validation, where a lever is chosen);
`evaluate --splits val --compare` (or `seed_spread.py points` over seeds) gives the rest.

The preset's lever, re-made on validation over 3 seeds (base against `model.extrapolate=0.0`,
3,000 steps; ~10 min a run on one core of a 2-core AMD EPYC; MPJPE mm, mean (min-max); win: the
margin beyond the larger spread):

| row | model.extrapolate=0.8 | 0.0 | verdict |
|---|---|---|---|
| future clean h = 5 / 10 / 15 / 30 | 61.1 (59.5-63.2) / 101.3 / 132.2 / 186.1 | 66.7 (65.4-67.5) / 107.0 / 137.2 / 200.8 | 0.8 ahead at every horizon |
| future noisy h = 5 / 10 / 15 / 30 | 80.9 (80.2-82.3) / 113.0 / 138.1 / 188.0 | 73.1 (72.7-73.8) / 109.2 / 138.2 / 199.0 | h = 5: 0.0 by 7.8; 10, 15: within; 30: 0.8 by 11.0 |
| in-betweening L2P 5 / 15 / 30 | 1.4 / 2.4 / 3.1 | 1.1 / 2.3 / 3.2 | within spread |
| denoise / fill (missing) | 21.4 / 9.2 (29.8) | 21.4 / 9.1 (29.5) | within spread |

Baselines on the same windows (tuned on validation): damped velocity 53.0 clean h = 5; no
velocity 90.2 noisy h = 5. The preset keeps 0.8 (5 wins, 1 loss of 8 future rows).

The older single-seed table below was measured on the test split (`--splits test`) and is kept
for the levers not re-measured (tail and transition masking, 9,000 steps). Measured on one
core of a 2-core Xeon (3,000 steps each, ~11 min; 1 seed; MPJPE mm of the h-th future frame
after 15 observed ones, 108 test windows; in-betweening L2P / Interpolation's, 27 windows):

| variant | future clean h = 5 / 10 / 15 / 30 | future noisy h = 5 / 10 / 15 / 30 | in-betweening 5 / 15 / 30 |
|---|---|---|---|
| baselines | const. velocity 73.0, then no-velocity 139.3 / 175.4 / 201.0 | no-velocity 100.4 / 150.1 / 183.3 / 208.7 | Interpolation 1.00 |
| extrapolation off (the preset until now) | 76.0 / 114.5 / 147.7 / 198.4 | 83.8 / 119.3 / 149.9 / 196.6 | 1.04 / 0.92 / 0.95 |
| extrapolation off, 9,000 steps (by hand: `--set train.steps=9000`) | 73.3 / 117.4 / 155.4 / 197.5 | 80.5 / 119.0 / 153.7 / 194.8 | 1.08 / 0.87 / 0.93 |
| off + mask.tail_prob=0.3 | 80.2 / 120.2 / 145.1 / 185.2 | 88.5 / 125.3 / 148.2 / 185.2 | 1.06 / 1.04 / 0.99 |
| off + mask.transition_prob=0.3 | 76.7 / 116.2 / 143.9 / 187.0 | 83.2 / 120.2 / 146.0 / 186.9 | 1.27 / 0.93 / 0.91 |
| model.extrapolate=0.8 (base) | **65.7 / 109.8 / 143.5 / 185.0** | 86.1 / 121.0 / 148.9 / 186.9 | 1.17 / 1.05 / 0.94 |
| off + model.arch=bigru | 79.6 / 121.3 / 147.8 / 188.5 | 87.8 / 127.6 / 150.0 / 187.9 | 0.97 / 0.96 / 0.94 |
| model.extrapolate=0.8, 9,000 steps (the preset: `train --config lafan_long`) | **68.0 / 107.2 / 139.1 / 186.0** | **83.7 / 116.0 / 143.9 / 187.0** | 1.36 / 0.92 / 0.90 |
| damped velocity alone (0.8, no model) | 62.7 / 126.1 / 172.4 / 213.5 | 219.3 / 289.6 / 321.8 / 346.6 | |

Only `model.extrapolate` (the starting pose of missing trailing frames continues the last
step, damped) beats constant velocity at h = 5 from clean observations, and it does so at every
horizon, clean and noisy; the damped extrapolation alone (no model) scores 62.7 / 126.1 / 172.4 /
213.5 clean and 219 at h = 5 noisy. None of the masking levers moves in-betweening beyond the
run-to-run spread (~0.05x): the transitions are limited by the rotations the model predicts
(with the true root path its L2P is still 0.85-0.89x Interpolation's; the true rotations with
the interpolated root score 0.40x / 0.42x at 15 / 30), and minutes of MoCap do not teach
30-frame transitions of an unseen clip. The bi-GRU is within the spread of PoseBERT on
in-betweening and behind it on short-horizon future prediction.
"""
# The split the sweep scores its points on: every choice made from a study is made on
# validation; the test split is for the final report only (the numbers quoted above were
# measured on the test split).
SPLIT = "val"
BASE = "lafan_long"
FIXED = {"train.steps": 3000, "train.eval_every": 250}


OFF = {"model.extrapolate": 0.0}


def get_sweep() -> list[dict]:
    return [OFF, {**OFF, "mask.tail_prob": 0.3}, {**OFF, "mask.transition_prob": 0.3}, {},
            {**OFF, "model.arch": "bigru"}]


def label(point: dict) -> str:
    rest = {k: v for k, v in point.items() if k != "model.extrapolate"}
    if not point:
        return "model.extrapolate=0.8 (the preset)"
    return ", ".join(f"{k}={v}" for k, v in rest.items()) or "lafan_long before model.extrapolate"
