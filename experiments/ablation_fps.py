"""Ablation: frame rate of the model's input at a fixed window length (30 / 15 / 7.5 / 3.75 fps).

    posebert-jax sweep experiments/ablation_fps.py [--jobs N] [--steps 1200]

Measures: the `lafan` preset (T=16) trained on every k-th frame of the 30 fps store
(data.frame_step = k = 1, 2, 4, 8: the same 16 tokens span 0.5 s to 4 s). On SPLIT (validation) the
model is run on the k interleaved phases of each window of 16k frames, so denoise / fill MPJPE
(mm) are at 30 fps for every point and the tasks are identical across points.

Paper (Table "Additional ablation on the PoseBERT hyperparameters", PA-MPJPE mm on 3DPW /
MPI-INF-3DHP / MuPoTS-3D): 30 fps 53.2 / 63.8 / 80.3, 15 fps 53.4 / 63.4 / 80.4, 7.5 fps
54.0 / 64.5 / 80.5, 3.75 fps 55.0 / 66.0 / 81.0: a longer time span does not help, and at
3.75 fps it hurts.
"""
# The split the sweep scores its points on: every choice made from a study is made on
# validation; the test split is for the final report only (the numbers quoted above were
# measured on the test split).
SPLIT = "val"
BASE = "lafan"
FIXED = {"train.steps": 1200, "train.eval_every": 200, "ckpt.every": 400}
AXES = {"data.frame_step": [1, 2, 4, 8]}


def label(point: dict) -> str:
    return f"fps={30 / point['data.frame_step']:g}"


PAPER = {"fps=30": {"3DPW": 53.2, "3DHP": 63.8, "MuPoTS": 80.3},
         "fps=15": {"3DPW": 53.4, "3DHP": 63.4, "MuPoTS": 80.4},
         "fps=7.5": {"3DPW": 54.0, "3DHP": 64.5, "MuPoTS": 80.5},
         "fps=3.75": {"3DPW": 55.0, "3DHP": 66.0, "MuPoTS": 81.0}}
