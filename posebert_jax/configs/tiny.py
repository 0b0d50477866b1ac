"""A few-thousand-parameter PoseBERT for tests and smoke runs on a CPU (seconds per run).

    posebert-jax train --config tiny --workdir /tmp/tiny --set data.store=PATH
"""
from posebert_jax.augment import AugmentConfig
from posebert_jax.config import CkptConfig, Config, OptimConfig, TrainConfig
from posebert_jax.data import DataConfig
from posebert_jax.masking import MaskConfig
from posebert_jax.model import preset


def get_config() -> Config:
    return Config(
        name="tiny",
        model=preset("tiny"),
        data=DataConfig(store="", window=8, read_threads=0, prefetch_batches=0),
        mask=MaskConfig(),
        augment=AugmentConfig(),
        optim=OptimConfig(lr=1e-3),
        train=TrainConfig(steps=20, batch_size=4, eval_every=10, log_every=5),
        ckpt=CkptConfig(every=10, keep=2),
    )
