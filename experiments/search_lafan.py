"""Optuna search on the `lafan` preset: learning rate, depth, width, masking and noise.

    pip install 'posebert-jax[sweep]'
    posebert-jax sweep experiments/search_lafan.py --search 20 --storage runs/search.journal
    # the same command on more processes / hosts (shared file system, or a database URL such as
    # --storage postgresql://user@host/db) adds workers to the same study

Each trial is a point like a grid's (its own work dir named after its values, its own process);
its validation losses are reported to Optuna as they are logged, and the median pruner stops a
trial whose curve is worse than the median of earlier trials at the same step. The objective is
the best validation loss (OBJECTIVE; e.g. "test_fill:mpjpe" would select on test scores, which is
not what a held-out test split is for).
"""
# The split the sweep scores its points on: every choice made from a study is made on
# validation; the test split is for the final report only (the numbers quoted above were
# measured on the test split).
SPLIT = "val"
BASE = "lafan"
FIXED = {"train.steps": 1500, "train.eval_every": 150, "ckpt.every": 500}
SEARCH = {
    "optim.lr": ("log", 3e-4, 3e-3),
    "model.depth": ("int", 2, 6),
    "model.dim": ("cat", [64, 128, 192]),
    "mask.mask_upper": ("float", 0.2, 0.6),
    "mask.noise_prob": ("float", 0.2, 1.0),
}
OBJECTIVE = "best_val_loss"
