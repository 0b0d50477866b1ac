"""Ablation: architecture choices -- positional encoding, regressor sharing, iterations, placement.

    posebert-jax sweep experiments/ablation_architecture.py [--jobs N] [--steps 1200]

Measures: the `lafan` preset (learned PE, one regressor shared by the 4 layers, 1 iteration per
layer) with one change per row: no positional encoding at all (model.pos_encoding='none'), fixed
sine encoding, one regressor per layer, 2 or 4 regressor iterations per layer, and the common
practice the paper compares against: the transformer first, then an iterative regressor on its
last output only (model.regressor_at_end, 3 iterations as in HMR). Denoise / fill MPJPE (mm)
on SPLIT (validation).

Paper (PA-MPJPE mm on 3DPW / MPI-INF-3DHP / MuPoTS-3D): PoseBERT 53.2 / 63.8 / 79.9; w/o pos.
encoding 54.8 / 64.0 / 80.8; w/o shared regressor 54.0 / 65.0 / 81.0; 2 iterations 53.3 / 64.0
/ 80.5; 4 iterations 53.4 / 64.2 / 80.5; Transformer + Regressor (at the end) 54.5 / 65.2 /
80.7 (from the "additional ablation" table).
"""
# The split the sweep scores its points on: every choice made from a study is made on
# validation; the test split is for the final report only (the numbers quoted above were
# measured on the test split).
SPLIT = "val"
BASE = "lafan"
FIXED = {"train.steps": 1200, "train.eval_every": 200, "ckpt.every": 400}
ROWS = {
    "PoseBERT (preset)": {},
    "w/o pos. encoding": {"model.pos_encoding": "none"},
    "sine pos. encoding": {"model.pos_encoding": "sine"},
    "w/o shared regressor": {"model.share_regressor": False},
    "2 regressor iterations": {"model.regressor_iters": 2},
    "4 regressor iterations": {"model.regressor_iters": 4},
    "regressor at the end (3 it.)": {"model.regressor_at_end": True, "model.regressor_iters": 3},
}


def get_sweep() -> list[dict]:
    return list(ROWS.values())


def label(point: dict) -> str:
    return next(k for k, v in ROWS.items() if v == point)


PAPER = {"PoseBERT (preset)": {"3DPW": 53.2, "3DHP": 63.8, "MuPoTS": 79.9},
         "w/o pos. encoding": {"3DPW": 54.8, "3DHP": 64.0, "MuPoTS": 80.8},
         "w/o shared regressor": {"3DPW": 54.0, "3DHP": 65.0, "MuPoTS": 81.0},
         "2 regressor iterations": {"3DPW": 53.3, "3DHP": 64.0, "MuPoTS": 80.5},
         "4 regressor iterations": {"3DPW": 53.4, "3DHP": 64.2, "MuPoTS": 80.5},
         "regressor at the end (3 it.)": {"3DPW": 54.5, "3DHP": 65.2, "MuPoTS": 80.7}}
