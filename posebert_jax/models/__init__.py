"""Flax NNX models: fast layers, PoseBERT, the bi-GRU, SMPL/MANO body models."""
