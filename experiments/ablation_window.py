"""Ablation: training window length T (8 / 16 / 32 / 64 frames at 30 fps).

    posebert-jax sweep experiments/ablation_window.py [--jobs N] [--steps 1200]

Measures: the `lafan` preset (T=16) trained on windows of T frames and evaluated with windows
of the same T on whole sequences of SPLIT (validation; denoise / fill MPJPE mm). The batch stays 32 windows,
so a longer T sees more frames per step (T=64 costs ~4x per step).

Paper (Table "Ablation on the PoseBERT hyperparameters", PA-MPJPE mm on 3DPW / MPI-INF-3DHP /
MuPoTS-3D): T=8 53.9 / 65.2 / 79.8, T=16 53.2 / 63.8 / 79.9, T=32 53.4 / 63.6 / 80.3,
T=64 53.3 / 63.7 / 80.4: T=16 is enough, longer windows bring nothing.
"""
# The split the sweep scores its points on: every choice made from a study is made on
# validation; the test split is for the final report only (the numbers quoted above were
# measured on the test split).
SPLIT = "val"
BASE = "lafan"
FIXED = {"train.steps": 1200, "train.eval_every": 200, "ckpt.every": 400}
AXES = {"data.window": [8, 16, 32, 64]}


def label(point: dict) -> str:
    return f"T={point['data.window']}"


PAPER = {"T=8": {"3DPW": 53.9, "3DHP": 65.2, "MuPoTS": 79.8},
         "T=16": {"3DPW": 53.2, "3DHP": 63.8, "MuPoTS": 79.9},
         "T=32": {"3DPW": 53.4, "3DHP": 63.6, "MuPoTS": 80.3},
         "T=64": {"3DPW": 53.3, "3DHP": 63.7, "MuPoTS": 80.4}}
