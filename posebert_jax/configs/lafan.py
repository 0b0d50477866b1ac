"""LAFAN1 (22-joint BVH skeleton, 30 fps, a few minutes of MoCap): the demo's preset.

    posebert-jax prepare lafan            # once: fetches the clips, writes the store
    posebert-jax train --config lafan --workdir runs/lafan

Minutes of data, not AMASS's 40 hours: a smaller model that regresses from its (noisy) input,
every augmentation on, and early stopping on the validation split carved from test.bvh.
"""
from posebert_jax.augment import AugmentConfig
from posebert_jax.config import CkptConfig, Config, OptimConfig, TrainConfig
from posebert_jax.data import DataConfig
from posebert_jax.masking import MaskConfig
from posebert_jax.model import preset
from posebert_jax.prepare import default_data_dir


def get_config() -> Config:
    return Config(
        name="lafan",
        model=preset("lafan"),
        data=DataConfig(store=str(default_data_dir("lafan")), train_split="train", window=16),
        mask=MaskConfig(),
        augment=AugmentConfig(),
        optim=OptimConfig(lr=1e-3, schedule="cosine", warmup_steps=200, clip_norm=1.0),
        train=TrainConfig(steps=6000, batch_size=32, eval_every=250, log_every=50),
        ckpt=CkptConfig(every=1000, keep=2),
    )
