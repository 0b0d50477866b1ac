"""Shared helpers of the export tests: models with non-trivial weights, realistic random inputs."""
import jax
import numpy as np
from flax import nnx

from posebert_jax.models.posebert import PoseBERT
from posebert_jax.maths.np_rotations import rotmat_to_sixd, rotvec_to_rotmat


def perturbed_model(cfg, seed: int = 0, scale: float = 0.05) -> PoseBERT:
    """A PoseBERT whose every parameter is moved off its init (the regressors' last layers start
    ~0, which would hide any error in the regressor path). Those last layers move less, so the
    estimate stays near valid 6D, as in a trained model: far from it (tiny or near-parallel
    columns) Gram-Schmidt amplifies float32 rounding of the JAX reference itself."""
    model = PoseBERT(cfg, rngs=nnx.Rngs(seed))
    state = nnx.state(model, nnx.Param)
    key = jax.random.key(seed + 1000)
    flat = []
    for i, (path, v) in enumerate(nnx.to_flat_state(state)):
        s = scale * (0.05 if "regressors" in str(path[0]) and path[-2] == "fc2" else 1.0)
        flat.append((path, v[...] + s * jax.random.normal(jax.random.fold_in(key, i), v.shape)))
    nnx.update(model, nnx.from_flat_state(flat))
    return model


def jit_forward(model):
    """model(x, mask) jitted (one compile instead of one per op)."""
    graphdef, state = nnx.split(model)
    f = jax.jit(lambda s, x, m: nnx.merge(graphdef, s)(x, m))
    return lambda x, m: f(state, x, m)


def random_inputs(cfg, B: int, T: int, seed: int = 0):
    """(inputs (B, T, input_dim) float32, mask (B, T) bool) of the representation the model
    reads: noisy 6D of random rotations in the first J*6 entries of a rotation input, Gaussian
    elsewhere. Rows: 0 all visible, 1 ends masked, 2 nothing visible, the rest random."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(B, T, cfg.input_dim)).astype(np.float32)
    J6 = 6 * cfg.num_joints
    if cfg.input_dim >= J6:
        R = rotvec_to_rotmat(rng.normal(size=(B, T, cfg.num_joints, 3)))
        x[..., :J6] = rotmat_to_sixd(R).reshape(B, T, J6) + 0.05 * rng.normal(size=(B, T, J6))
    mask = rng.random((B, T)) > 0.35
    mask[0] = True
    if B > 1:
        mask[1, :2] = mask[1, -2:] = False
    if B > 2:
        mask[2] = False
    x[~mask] = np.nan  # masked frames' contents must never reach the outputs
    return x, mask


def torch_twin_outputs(model, x, mask) -> dict:
    """The PyTorch twin of `model`, on its weights, in eval mode: outputs on (x, mask) as NumPy.
    (Callers skip first when torch is absent.)"""
    import torch

    from posebert_jax.bench.torch_twin import TorchPoseBERT, load_jax_params
    twin = TorchPoseBERT(model.cfg)
    load_jax_params(twin, nnx.split(model, nnx.Param)[1])
    twin.eval()
    with torch.no_grad():
        out = twin(torch.from_numpy(np.asarray(x, np.float32)),
                   torch.from_numpy(np.asarray(mask, np.float32)))
    return {k: v.numpy() for k, v in out.items() if hasattr(v, "numpy")}
