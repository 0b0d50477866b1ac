"""Online refinement: one frame in, the current clean pose (and one h frames ahead) out.

    stream = StreamingRefiner.from_trainer(trainer, params, window=64, horizon=5)
    for frame in frames:                       # (J, 3, 3) local rotations, or None if missing
        current, future = stream.push(frame)   # (J, 3, 3) each (future None when horizon=0)

The last observed T - h frames sit in a ring buffer (static shapes: (T, D) inputs, (T,) mask,
a write index); each push writes one slot and runs one jitted step that reads the buffer in
time order, appends h mask tokens and applies the model once (PoseBERT computes only the two
frames it returns: see `selects_frames`). `current` is the model's output
for the newest frame, `future` its output h frames later -- exactly the offline model on that
window (``predict(window (1, T, D), mask)[0, T-1-h]`` and ``[0, T-1]``). Until T - h frames have
arrived the older slots are masked, as offline padding is. Compiled once, at the first push.

A frame that is not a rotation (offline refine's test, `validity.rotation_frames_valid`: scaled,
zero, sheared or overflowing matrices) is taken as missing, like None or NaN, and counted in
`rejected_frames`; so is a rotation model's 6D input whose two columns are not orthonormal.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from posebert_jax.inference.validity import ROTATION_TOL, orthonormality_error, rotation_frames_valid

__all__ = ["StreamingRefiner"]


class StreamingRefiner:
    """Per-frame refinement over a sliding window of the last `window - horizon` frames.

    apply_fn(params, inputs (1, T, D), mask (1, T)) -> {"rotmats" (1, T, J, 3, 3), ...}: a pure
    model application (e.g. `nnx.merge(graphdef, params)(inputs, mask)`).
    selects_frames: apply_fn also takes `frames=` (a static tuple of frame indices) and returns
    only those frames, (1, len(frames), J, 3, 3) -- PoseBERT's `frames` argument, which skips
    the regressors and the last block's queries on every other frame (the streaming fast path).
    """

    def __init__(self, apply_fn: Callable, params, *, window: int, input_dim: int,
                 num_joints: int, horizon: int = 0, rotation_input: bool = True,
                 selects_frames: bool = False):
        if not 0 <= horizon < window:
            raise ValueError(f"StreamingRefiner: horizon must be in [0, window), got {horizon} "
                             f"for window {window}")
        self.window, self.horizon = int(window), int(horizon)
        self.input_dim, self.num_joints = int(input_dim), int(num_joints)
        self.rotation_input = rotation_input
        self.params = params
        n_obs = self.window - self.horizon
        T, h = self.window, self.horizon

        def step(params, state, x, observed):
            buf, vis, pos = state
            slot = pos % n_obs
            buf = buf.at[slot].set(jnp.where(observed, x, 0.0))
            vis = vis.at[slot].set(observed)
            order = (pos + 1 + jnp.arange(n_obs)) % n_obs        # oldest .. newest
            inputs = jnp.concatenate([buf[order], jnp.zeros((h, x.shape[0]), x.dtype)])
            mask = jnp.concatenate([vis[order], jnp.zeros((h,), bool)])
            args = (params, inputs[None], mask[None].astype(jnp.float32))
            if selects_frames:   # only the two frames we return are computed
                R = apply_fn(*args, frames=(T - 1 - h, T - 1))["rotmats"][0]
                return (buf, vis, pos + 1), R[0], R[1]
            R = apply_fn(*args)["rotmats"][0]
            return (buf, vis, pos + 1), R[T - 1 - h], R[T - 1]

        self._step = jax.jit(step, donate_argnums=(1,))
        self.reset()

    @classmethod
    def from_trainer(cls, trainer, params, *, window: int | None = None, horizon: int = 0):
        """From a `train.Trainer` (or `load_trained`'s) and its params; window = the config's."""
        def apply_fn(p, inputs, mask, **kw):
            return trainer.model(p)(inputs, mask, **kw)   # nnx.merge of the graph and p, traced

        cfg = trainer.cfg
        return cls(apply_fn, params, window=window or cfg.data.window,
                   input_dim=trainer.model_cfg.input_dim, num_joints=trainer.model_cfg.num_joints,
                   horizon=horizon, rotation_input=cfg.data.representation == "rotations",
                   selects_frames=trainer.model_cfg.arch == "posebert")

    def reset(self) -> None:
        """Forget every frame (a new sequence)."""
        n_obs = self.window - self.horizon
        self._state = (jnp.zeros((n_obs, self.input_dim), jnp.float32),
                       jnp.zeros((n_obs,), bool), jnp.zeros((), jnp.int32))
        self.rejected_frames = 0   # finite frames taken as missing: not rotations

    def push_input(self, x) -> tuple[np.ndarray, np.ndarray | None]:
        """One frame's model input (D,) (None or any NaN = missing) -> (current, future)
        rotations (J, 3, 3) as NumPy (future None when horizon = 0)."""
        if x is None:
            x, observed = np.zeros(self.input_dim, np.float32), False
        else:
            x = np.asarray(x, np.float32).reshape(-1)
            if x.shape != (self.input_dim,):
                raise ValueError(f"StreamingRefiner: a frame's input must be ({self.input_dim},), "
                                 f"got {x.shape}")
            observed = bool(np.all(np.isfinite(x)))
            if observed and self.rotation_input and not self._sixd_valid(x):
                observed = False
                self.rejected_frames += 1
            if not observed:
                x = np.zeros_like(x)
        self._state, cur, fut = self._step(self.params, self._state, jnp.asarray(x),
                                           jnp.asarray(observed))
        cur, fut = jax.device_get((cur, fut))
        return cur, (fut if self.horizon else None)

    def _sixd_valid(self, x: np.ndarray) -> bool:
        """A rotation model's (J*6,) input: each joint's two columns (R[:, :2], row-major)
        orthonormal within the offline tolerance."""
        cols = x.reshape(self.num_joints, 3, 2)
        return bool(np.all(orthonormality_error(cols) <= ROTATION_TOL))

    def push(self, rotmats) -> tuple[np.ndarray, np.ndarray | None]:
        """One frame's local rotations (J, 3, 3) (None or NaN = missing), rotation models."""
        if not self.rotation_input:
            raise ValueError("StreamingRefiner.push takes rotations; this model reads another "
                             "representation: encode the frame and call push_input")
        if rotmats is None:
            return self.push_input(None)
        R = np.asarray(rotmats, np.float64)   # checked before float32 could overflow to inf
        if R.shape != (self.num_joints, 3, 3):
            raise ValueError(f"StreamingRefiner: a frame must be ({self.num_joints}, 3, 3), "
                             f"got {R.shape}")
        if np.all(np.isfinite(R)) and not rotation_frames_valid(R[None])[0]:
            self.rejected_frames += 1
            return self.push_input(None)
        return self.push_input(R[:, :, :2].reshape(-1).astype(np.float32))
