"""LAFAN1 with 48-frame windows: the `lafan` model on windows long enough for the LAFAN1
in-betweening benchmark (10 context frames + up to 30 missing + 1 target = 41 frames) and for
future prediction from 15 observed frames up to 30 frames ahead (45 frames).

    posebert-jax train --config lafan_long --workdir runs/lafan_long   # ~31 min on one core
    posebert-jax evaluate --workdir runs/lafan_long        # every task, report.md + plots

Masking reaches 70% of a window in blocks of up to 32 frames, so the model sees gaps as long as
the benchmark's 30-frame transitions and windows whose end is missing (future prediction).
Missing trailing frames start from the last step continued, damped (`model.extrapolate=0.8`):
the start keeps moving the way the motion went for a few frames and then settles, instead of
freezing on the last visible frame, so the model corrects a motion rather than invents one.
9,000 steps (~204 ms each on one core of a 2-core Xeon): longer windows and harder masks need
more steps than `lafan`'s 5,000.
"""
import dataclasses

from posebert_jax.config.presets.lafan import get_config as _lafan


def get_config():
    cfg = _lafan()
    return dataclasses.replace(
        cfg, name="lafan_long",
        data=dataclasses.replace(cfg.data, window=48),
        model=dataclasses.replace(cfg.model, extrapolate=0.8),
        mask=dataclasses.replace(cfg.mask, mask_upper=0.7, block_min=2, block_max=32),
        train=dataclasses.replace(cfg.train, steps=9000))
