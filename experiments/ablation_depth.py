"""Ablation: depth L of the transformer (1 / 2 / 4 / 8 blocks).

    posebert-jax sweep experiments/ablation_depth.py [--jobs N] [--steps 1200]
    posebert-jax sweep experiments/ablation_depth.py --print-commands

Measures: the `lafan` preset (D=128, its recipe otherwise unchanged; L=4 is its default) at
each depth, same number of steps, best checkpoint by validation loss, scored on SPLIT
(validation; denoise 0.05 rad, fill 30% dropped frames; MPJPE mm).

Paper (Table "Ablation on the PoseBERT hyperparameters", PA-MPJPE mm on 3DPW / MPI-INF-3DHP /
MuPoTS-3D, D=512, AMASS): L=1 54.5 / 67.0 / 81.2, L=2 53.9 / 65.5 / 81.0, L=4 53.2 / 63.8 /
79.9, L=8 53.4 / 63.3 / 79.8: gains up to L=4, then flat.
"""
# The split the sweep scores its points on: every choice made from a study is made on
# validation; the test split is for the final report only (the numbers quoted above were
# measured on the test split).
SPLIT = "val"
BASE = "lafan"
FIXED = {"train.steps": 1200, "train.eval_every": 200, "ckpt.every": 400}
AXES = {"model.depth": [1, 2, 4, 8]}


def label(point: dict) -> str:
    return f"L={point['model.depth']}"


PAPER = {"L=1": {"3DPW": 54.5, "3DHP": 67.0, "MuPoTS": 81.2},
         "L=2": {"3DPW": 53.9, "3DHP": 65.5, "MuPoTS": 81.0},
         "L=4": {"3DPW": 53.2, "3DHP": 63.8, "MuPoTS": 79.9},
         "L=8": {"3DPW": 53.4, "3DHP": 63.3, "MuPoTS": 79.8}}
