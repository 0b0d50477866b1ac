"""Ablation: random poses and random joints as training perturbations (5 / 10 / 20 / 40%).

    posebert-jax sweep experiments/ablation_perturbation.py [--jobs N] [--steps 1200]

Measures: the paper's setting of that table -- 12.5% masking (exactly 2 of 16 frames) plus the
0.05 rad Gaussian noise on every window -- on the `lafan` preset's model, then either a fraction
of the frames replaced by the pose of another sequence of the batch (mask.random_pose) or a
fraction of the (frame, joint) rotations perturbed by 0.5 rad axis-angle noise
(mask.joint_perturb). Denoise / fill MPJPE (mm) on SPLIT (validation). The first row has neither.

Paper (Table "Additional ablation on the PoseBERT hyperparameters", PA-MPJPE mm on 3DPW /
MPI-INF-3DHP / MuPoTS-3D; default 0%): random poses 5% 53.2 / 63.5 / 80.0, 10% 53.2 / 63.7 /
80.0, 20% 53.2 / 64.3 / 80.2, 40% 53.6 / 64.5 / 80.4; random joints 5% 53.2 / 62.7 / 80.1,
10% 53.4 / 63.6 / 80.2, 20% 53.3 / 64.9 / 81.0, 40% 55.8 / 70.0 / 83.0: small gains at 5%,
losses at 40%.
"""
# The split the sweep scores its points on: every choice made from a study is made on
# validation; the test split is for the final report only (the numbers quoted above were
# measured on the test split).
SPLIT = "val"
BASE = "lafan"
FIXED = {"train.steps": 1200, "train.eval_every": 200, "ckpt.every": 400,
         "mask.mask_lower": 0.125, "mask.mask_upper": 0.125, "mask.noise": True,
         "mask.noise_prob": 1.0, "mask.random_pose": False, "mask.joint_perturb": False}
FRACTIONS = (0.05, 0.1, 0.2, 0.4)


def get_sweep() -> list[dict]:
    return ([{}] + [{"mask.random_pose": True, "mask.random_pose_fraction": f} for f in FRACTIONS]
            + [{"mask.joint_perturb": True, "mask.joint_perturb_fraction": f} for f in FRACTIONS])


def label(point: dict) -> str:
    if point.get("mask.random_pose"):
        return f"random poses {100 * point['mask.random_pose_fraction']:g}%"
    if point.get("mask.joint_perturb"):
        return f"random joints {100 * point['mask.joint_perturb_fraction']:g}%"
    return "12.5% + noise"


PAPER = {"12.5% + noise": {"3DPW": 53.2, "3DHP": 63.8, "MuPoTS": 80.3},
         "random poses 5%": {"3DPW": 53.2, "3DHP": 63.5, "MuPoTS": 80.0},
         "random poses 10%": {"3DPW": 53.2, "3DHP": 63.7, "MuPoTS": 80.0},
         "random poses 20%": {"3DPW": 53.2, "3DHP": 64.3, "MuPoTS": 80.2},
         "random poses 40%": {"3DPW": 53.6, "3DHP": 64.5, "MuPoTS": 80.4},
         "random joints 5%": {"3DPW": 53.2, "3DHP": 62.7, "MuPoTS": 80.1},
         "random joints 10%": {"3DPW": 53.4, "3DHP": 63.6, "MuPoTS": 80.2},
         "random joints 20%": {"3DPW": 53.3, "3DHP": 64.9, "MuPoTS": 81.0},
         "random joints 40%": {"3DPW": 55.8, "3DHP": 70.0, "MuPoTS": 83.0}}
