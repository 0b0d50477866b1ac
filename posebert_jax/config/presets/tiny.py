"""A few-thousand-parameter PoseBERT for tests and smoke runs on a CPU (seconds per run).

    posebert-jax train --config tiny --workdir /tmp/tiny --set data.store=PATH
"""
from posebert_jax.config.sections import AugmentConfig
from posebert_jax.config.sections import CkptConfig, Config, OptimConfig, TrainConfig
from posebert_jax.config.sections import DataConfig
from posebert_jax.config.sections import MaskConfig
from posebert_jax.config.sections import PoseBERTConfig


def get_config() -> Config:
    return Config(
        name="tiny",
        model=PoseBERTConfig(input_dim=4 * 6, num_joints=4, dim=32, depth=2, num_heads=2,
                             head_dim=16, mlp_dim=64, dropout=0.1, max_len=64),
        data=DataConfig(store="", window=8, read_threads=0, prefetch_batches=0),
        mask=MaskConfig(),
        augment=AugmentConfig(),
        optim=OptimConfig(lr=1e-3),
        train=TrainConfig(steps=20, batch_size=4, eval_every=10, log_every=5),
        ckpt=CkptConfig(every=10, keep=2),
    )
