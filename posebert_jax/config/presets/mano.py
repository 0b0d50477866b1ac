"""Hands: 21 MANO keypoints in (bone-normalised, canonical frame, 3K+6), 16 MANO rotations out,
T=76, noise on joints and 25% random poses, as in the paper's hand model.

    posebert-jax train --config mano --workdir runs/mano --set data.store=PATH_TO_HAND_STORE
"""
from posebert_jax.config.sections import AugmentConfig
from posebert_jax.config.sections import CkptConfig, Config, OptimConfig, TrainConfig
from posebert_jax.config.sections import DataConfig
from posebert_jax.config.sections import MaskConfig
from posebert_jax.config.sections import PoseBERTConfig
from posebert_jax.common.paths import default_data_dir


def get_config() -> Config:
    return Config(
        name="mano",
        # Input 21 MANO keypoints, bone-length normalised and canonicalised, + the 6D of the
        # canonicalising rotation (3K+6 = 69, paper "Input 3D representation"); output the 16
        # MANO joint rotations (root + 15) as 6D. The camera-centric variant adds the 2D
        # keypoints: input_dim=69+42=111, predict_translation=True.
        model=PoseBERTConfig(input_dim=21 * 3 + 6, num_joints=16),
        data=DataConfig(store=str(default_data_dir("mano")), window=76, representation="keypoints3d"),
        mask=MaskConfig(noise=False, keypoint_noise=True, keypoint_noise_std=1e-2,
                        random_pose=True, random_pose_fraction=0.25),
        augment=AugmentConfig(mirror=False),
        optim=OptimConfig(lr=1e-3),
        train=TrainConfig(steps=100_000, batch_size=32, eval_every=5000, log_every=100),
        ckpt=CkptConfig(every=5000, keep=3),
    )
