"""Seeds x learning rate on the `lafan` preset: how much of a difference is noise?

    posebert-jax sweep experiments/seeds_lr.py --vmap 8      # 8 runs per jitted program
    posebert-jax sweep experiments/seeds_lr.py --jobs 2      # or lone runs, 2 at a time

Measures: the spread of the test denoise / fill MPJPE (mm) over 4 seeds at each of 2 learning
rates (peak of the preset's warmup-cosine schedule), 1200 steps each. The points differ only in
values a vmapped program lets differ (seed, lr), so `--vmap 8` trains all 8 in one program
(posebert_jax.training.multirun; on a 2-core CPU that measured *slower* than lone runs, 0.6-0.85x, so
prefer `--jobs` there; vmap is meant for accelerators). Read an ablation's gap against this
spread. Not in the paper (it reports
single runs).
"""
# The split the sweep scores its points on: every choice made from a study is made on
# validation; the test split is for the final report only (the numbers quoted above were
# measured on the test split).
SPLIT = "val"
BASE = "lafan"
FIXED = {"train.steps": 1200, "train.eval_every": 200, "ckpt.every": 400}
AXES = {"optim.lr": [1e-3, 2e-3], "train.seed": [0, 1, 2, 3]}
AXIS = "train.seed"
