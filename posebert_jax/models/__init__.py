"""Flax NNX models, one concept per module.

    layers      Linear / LayerNorm / dropout fast on XLA:CPU (nnx's parameters and masks)
    signal      pure sequence functions: positional encodings, fills of masked frames, filters,
                extrapolation, roughness statistics
    camera      the camera-centric variant's projection and its inverse
    heads       what PoseBERT and the bi-GRU share: regressors, the starting pose, the gates
    posebert    PoseBERT (attention blocks over the heads)
    bigru       the paper's bidirectional-GRU baseline (same contract)
    build       `build_model(cfg, rngs)`: the architecture `cfg.arch` names
    body_model  SMPL / MANO body models (LBS, MANO keypoints) in JAX
"""
