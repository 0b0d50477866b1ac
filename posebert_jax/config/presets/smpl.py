"""The paper's body model: SMPL 24 joints x 6D, D=512, L=4, T=16, 8x64 heads, ~7.3M parameters.

    posebert-jax prepare amass /path/to/AMASS --out data/amass
    posebert-jax train --config smpl --workdir runs/smpl --set data.store=data/amass

Mask 0-25% in blocks + 0.05 rad axis-angle noise (the paper's best body setting), Adam 1e-3.
"""
from posebert_jax.config.sections import AugmentConfig
from posebert_jax.config.sections import CkptConfig, Config, OptimConfig, TrainConfig
from posebert_jax.config.sections import DataConfig
from posebert_jax.config.sections import MaskConfig
from posebert_jax.config.sections import PoseBERTConfig
from posebert_jax.common.paths import default_data_dir


def get_config() -> Config:
    return Config(
        name="smpl",
        model=PoseBERTConfig(input_dim=24 * 6, num_joints=24),  # == PoseBERTConfig()
        data=DataConfig(store=str(default_data_dir("amass")), window=16),
        mask=MaskConfig(),
        # AMASS is large: mirroring / warping stay available but the paper used none.
        augment=AugmentConfig(mirror=False, time_warp=False, reverse=False),
        optim=OptimConfig(lr=1e-3),
        train=TrainConfig(steps=200_000, batch_size=32, eval_every=5000, log_every=100),
        ckpt=CkptConfig(every=5000, keep=3),
    )
