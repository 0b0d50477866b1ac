"""Ablation: width D of the transformer (128 / 256 / 512 / 1024 channels).

    posebert-jax sweep experiments/ablation_width.py [--jobs N] [--steps 1200]

Measures: the `lafan` preset with D channels, 4 heads of D/4, feed-forward (and regressor)
hidden size 2D (the preset's proportions; it is the D=128 point), scored on SPLIT
(validation; denoise / fill MPJPE mm). D=1024 is ~40x the preset's compute per step: slow on a CPU.

Paper (Table "Ablation on the PoseBERT hyperparameters", PA-MPJPE mm on 3DPW / MPI-INF-3DHP /
MuPoTS-3D, L=4, AMASS): D=128 55.6 / 69.4 / 82.0, D=256 53.7 / 64.0 / 80.4, D=512 53.2 / 63.8 /
79.9, D=1024 53.4 / 62.9 / 79.9: gains up to 512, then flat.

Measured over 3 seeds (`benchmarks/seed_spread.py sweep ... --only D=128 D=256`, validation;
denoise / fill / fill on missing frames, mean (min-max)): D=128 26.8 (26.5-27.0) / 9.4 (9.2-9.5)
/ 29.6 (29.1-30.0); D=256 26.5 (26.1-26.6) / 9.1 (8.9-9.2) / 28.6 (28.3-29.0), ahead beyond the
spread on both fill metrics, at 1.9x the time per step; D=512 28.1 (28.0-28.2) / 9.4 (9.2-9.6) /
29.7 (29.1-30.5), behind on denoise at 8x the time per step (not trained enough in 1,200
steps). D=1024 not run with seeds.
"""
# The split the sweep scores its points on: every choice made from a study is made on
# validation; the test split is for the final report only (the numbers quoted above were
# measured on the test split).
SPLIT = "val"
BASE = "lafan"
FIXED = {"train.steps": 1200, "train.eval_every": 200, "ckpt.every": 400}
AXIS = "model.dim"


def get_sweep() -> list[dict]:
    return [{"model.dim": d, "model.num_heads": 4, "model.head_dim": d // 4, "model.mlp_dim": 2 * d}
            for d in (128, 256, 512, 1024)]


def label(point: dict) -> str:
    return f"D={point['model.dim']}"


PAPER = {"D=128": {"3DPW": 55.6, "3DHP": 69.4, "MuPoTS": 82.0},
         "D=256": {"3DPW": 53.7, "3DHP": 64.0, "MuPoTS": 80.4},
         "D=512": {"3DPW": 53.2, "3DHP": 63.8, "MuPoTS": 79.9},
         "D=1024": {"3DPW": 53.4, "3DHP": 62.9, "MuPoTS": 79.9}}
