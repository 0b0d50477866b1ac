"""Ablation: how much of the input to mask during training, and masking + Gaussian noise.

    posebert-jax sweep experiments/ablation_masking.py [--jobs N] [--steps 1200]
    posebert-jax sweep experiments/ablation_masking.py --print-commands      # for a cluster
    posebert-jax sweep experiments/ablation_masking.py --set data.store="'PATH/amass'"  # AMASS

Measures: each point is the `lafan` preset's model trained with exactly p% of every window's
frames masked (in blocks, as the paper's "2 frames out of 16" for 12.5%), no other
perturbation (no noise, no random poses), then scored on SPLIT (validation) on denoising
(0.05 rad noise on every frame) and filling (30% of the frames dropped). The last row adds the
paper's Gaussian noise (0.05 rad axis-angle, every window) to 12.5% masking.

Paper (Table "Ablation on the PoseBERT pretraining strategy", SPIN + PoseBERT trained on AMASS,
PA-MPJPE mm / acceleration error on 3DPW; the full table also has MPI-INF-3DHP and MuPoTS-3D):
0% 53.3 / 9.6, 12.5% 53.2 / 7.8, 25% 53.3 / 8.3, 37.5% 53.9 / 9.0, 12.5% + noise 52.9 / 8.3:
12.5% is the best masking (mainly smoother output), noise adds a small gain. Note that the
paper evaluates on a video model's noisy estimates with every frame present, while our test
tasks are synthetic noise and dropped frames on held-out MoCap: a model never shown noise or
masking learns the identity, so expect much larger differences here than in the paper.
"""
# The split the sweep scores its points on: every choice made from a study is made on
# validation; the test split is for the final report only (the numbers quoted above were
# measured on the test split).
SPLIT = "val"
BASE = "lafan"
FIXED = {"train.steps": 1200, "train.eval_every": 200, "ckpt.every": 400,
         "mask.random_pose": False, "mask.noise": False, "mask.noise_prob": 1.0,
         "mask.joint_perturb": False}
AXIS = "mask.mask_upper"


def _masked(p: float) -> dict:
    return {"mask.mask": p > 0, "mask.mask_lower": p, "mask.mask_upper": p}


def get_sweep() -> list[dict]:
    return [_masked(0.0), _masked(0.125), _masked(0.25), _masked(0.375),
            {**_masked(0.125), "mask.noise": True}]


def label(point: dict) -> str:
    text = f"{100 * point['mask.mask_upper']:g}%"
    return text + (" + noise" if point.get("mask.noise") else "")


# 3DPW / MPI-INF-3DHP / MuPoTS-3D PA-MPJPE (mm) and 3DPW acceleration error.
PAPER = {"0%": {"3DPW": 53.3, "3DPW accel": 9.6, "3DHP": 62.3, "MuPoTS": 80.0},
         "12.5%": {"3DPW": 53.2, "3DPW accel": 7.8, "3DHP": 63.8, "MuPoTS": 80.3},
         "25%": {"3DPW": 53.3, "3DPW accel": 8.3, "3DHP": 64.2, "MuPoTS": 80.3},
         "37.5%": {"3DPW": 53.9, "3DPW accel": 9.0, "3DHP": 65.0, "MuPoTS": 80.8},
         "12.5% + noise": {"3DPW": 52.9, "3DPW accel": 8.3, "3DHP": 63.3, "MuPoTS": 79.9}}
