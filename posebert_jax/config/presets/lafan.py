"""LAFAN1 (22-joint BVH skeleton, 30 fps, a few minutes of MoCap): the demo's preset.

    posebert-jax prepare lafan            # once: fetches the clips, writes the store
    posebert-jax train --config lafan --workdir runs/lafan

Minutes of data, not AMASS's 40 hours. What each change bought on the held-out test split
is measured by experiments/lafan_levers.py (numbers in its docstring): regression from the
input with linear fill of masked frames, a learnable start filter gated by the window's
roughness, noise-level conditioning of the tokens, clean visible frames passed through
(`model.visible_gate`), no random-pose replacement, half the windows noise-free with up to 40%
masked (the demo's two tasks), a joint-position loss next to the rotation loss, a small fast
model (more steps per minute), every augmentation on, and the best checkpoint by the validation
split carved from test.bvh (set train.early_stop_patience to also stop early). 5000 steps take
~5.5 min on 2 cores (the demo adds a time limit, `--minutes`, so a slower machine still finishes).

What the visible gate bought (benchmarks/steps_to_win.py, 1 core, the demo's schedule; test
split MPJPE mm, Savitzky-Golay 24.9 / 12.4, input 48.6 / 11.7, slerp fill 7.8): without it the
model first beats Savitzky-Golay and the input on both tasks at step 3,500 (denoise 22.1, fill
11.1: it added ~5 mm to the clean visible frames of the fill task); with it at step 1,250 (23.3 /
9.1, visible frames within 0.1 mm of their input), and 21.1 / 8.5 at 2,750 steps (22.5 / 11.8
without). Its cost: the fill task's missing frames, 28-30 mm against 26-28 without at the same
steps (slerp 26.0), so slerp interpolation still fills best overall.
"""
from posebert_jax.config.sections import AugmentConfig
from posebert_jax.config.sections import CkptConfig, Config, OptimConfig, TrainConfig
from posebert_jax.config.sections import DataConfig
from posebert_jax.config.sections import MaskConfig
from posebert_jax.config.sections import PoseBERTConfig
from posebert_jax.common.paths import default_data_dir


def get_config() -> Config:
    return Config(
        name="lafan",
        # 22 joints, minutes of data: a small fast model that starts its regression from the
        # (noisy) input, masked frames linearly interpolated, through a learnable temporal filter
        # gated by the window's roughness, which also conditions the tokens; visible frames of
        # clean windows pass through unchanged (a second roughness gate).
        model=PoseBERTConfig(input_dim=22 * 6, num_joints=22, dim=128, depth=4, num_heads=4,
                             head_dim=32, mlp_dim=256, dropout=0.1, init_from="input",
                             init_fill="linear", start_filter=9, start_filter_gate=True,
                             noise_conditioning=True, visible_gate=True),
        data=DataConfig(store=str(default_data_dir("lafan")), train_split="train", window=16),
        mask=MaskConfig(random_pose=False, noise_prob=0.5, mask_upper=0.4),
        augment=AugmentConfig(),
        optim=OptimConfig(lr=1e-3, schedule="cosine", warmup_steps=200, clip_norm=1.0),
        train=TrainConfig(steps=5000, batch_size=32, eval_every=250, log_every=50,
                          position_weight=10.0),
        ckpt=CkptConfig(every=1000, keep=2),
    )
