"""LAFAN1 with 48-frame windows: the `lafan` model on windows long enough for the LAFAN1
in-betweening benchmark (10 context frames + up to 30 missing + 1 target = 41 frames) and for
future prediction from 15 observed frames up to 30 frames ahead (45 frames).

    posebert-jax train --config posebert_jax/configs/lafan_long.py --workdir runs/lafan_long
    posebert-jax evaluate --workdir runs/lafan_long        # every task, report.md + plots

Masking reaches 70% of a window in blocks of up to 32 frames, so the model sees gaps as long as
the benchmark's 30-frame transitions and windows whose end is missing (future prediction).
A step costs ~3x the T=16 preset's on a CPU.
"""
import dataclasses

from posebert_jax.configs.lafan import get_config as _lafan


def get_config():
    cfg = _lafan()
    return dataclasses.replace(
        cfg, name="lafan_long",
        data=dataclasses.replace(cfg.data, window=48),
        mask=dataclasses.replace(cfg.mask, mask_upper=0.7, block_min=2, block_max=32),
        train=dataclasses.replace(cfg.train, steps=2000))
