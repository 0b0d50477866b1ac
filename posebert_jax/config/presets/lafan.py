"""LAFAN1 (22-joint BVH skeleton, 30 fps, a few minutes of MoCap): the demo's preset.

    posebert-jax prepare lafan            # once: fetches the clips, writes the store
    posebert-jax train --config lafan --workdir runs/lafan

Minutes of data, not AMASS's 40 hours, so every setting makes the most of few examples:

- model: small and fast (D=128, 4 layers, 4 heads of 32): a few minutes give thousands of steps.
- `init_from="input"`, `init_fill="linear"`: the regression starts from the input's own pose,
  masked frames linearly interpolated between their visible neighbours; the model learns
  corrections instead of whole poses.
- `start_filter=9` with `start_filter_gate`: a learnable 9-tap temporal filter over that start,
  blended in per window by its roughness, a cheap path to smoothing noisy windows that leaves
  clean ones alone.
- `noise_conditioning`: every token knows how rough the visible frames are (noisy or clean).
- `visible_gate`: clean visible frames pass through unchanged, so the fill task need not learn
  the identity on them.
- mask: no random-pose replacement (the demo's inputs have no outlier frames to reject), half the
  windows noise-free and up to 40% masked: the demo's two tasks, denoising and filling in.
- augment: every augmentation on, to stretch minutes of motion.
- train: a joint-position loss next to the rotation loss (`position_weight`: errors are judged
  on joint positions), and the best checkpoint by the validation split carved from test.bvh (set
  train.early_stop_patience to also stop early). 5000 steps take ~5.5 min on 2 cores (the demo
  adds a time limit, `--minutes`, so a slower machine still finishes).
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
