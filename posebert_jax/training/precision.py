"""Which precision the trainer computes in (`train.precision`): fp32, bf16, or bf16 where it is
faster on this machine ("auto")."""
from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from posebert_jax.config.sections import PoseBERTConfig


def bf16_hardware() -> str | None:
    """What makes bf16 matmuls fast here: an accelerator, or the CPU flags amx_bf16 /
    avx512_bf16 (/proc/cpuinfo); None when bf16 would be emulated (slower than fp32)."""
    platform = jax.devices()[0].platform
    if platform != "cpu":
        return platform
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    flags = set(next((l.split(":", 1)[1].split() for l in text.splitlines()
                      if l.startswith("flags")), []))
    return next((f for f in ("amx_bf16", "avx512_bf16") if f in flags), None)


@functools.lru_cache(maxsize=None)
def bf16_is_faster(m: int, k: int, n: int, reps: int = 5) -> bool:
    """Probe: is the forward + backward of a (m, k) -> GELU(n) -> (m, k) MLP faster with bf16
    matmuls (f32 weights and loss) than in fp32? The backward's weight-gradient matmuls matter
    (with autodiff's layout XLA:CPU can run them as f32 dots, making the bf16 step the slower
    one), so the probe uses the model's own `layers.dense`. Min of `reps` timings; cached."""
    from posebert_jax.models.layers import dense

    def best(dtype):
        x = jnp.ones((m, k), jnp.float32)
        w1, w2 = jnp.full((k, n), 0.01, jnp.float32), jnp.full((n, k), 0.01, jnp.float32)

        def loss(w1, w2):
            h = jax.nn.gelu(dense(x.astype(dtype), w1, None, jnp.dtype(dtype)), approximate=False)
            return jnp.sum(dense(h, w2, None, jnp.dtype(dtype)).astype(jnp.float32) ** 2)

        f = jax.jit(jax.grad(loss, argnums=(0, 1)))
        jax.block_until_ready(f(w1, w2))
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(f(w1, w2))
            ts.append(time.perf_counter() - t0)
        return min(ts)
    return best(jnp.bfloat16) < best(jnp.float32)


def resolve_precision(precision: str, model_cfg: PoseBERTConfig, tokens: int) -> PoseBERTConfig:
    """The model config the trainer computes with, for `train.precision`:
    "fp32" keeps `model.dtype` (float32 unless set); "bf16" sets bfloat16 (bf16 matmuls and
    activations, f32 master weights, f32 residual stream and loss); "auto" sets bfloat16 only
    where `bf16_hardware()` exists and `bf16_is_faster` on the model's widest matmul at
    `tokens` rows (B * T), so it never picks the slower one."""
    if precision == "bf16" or (
            precision == "auto" and bf16_hardware() is not None and bf16_is_faster(
                max(tokens, 64), model_cfg.dim, 3 * model_cfg.num_heads * model_cfg.head_dim)):
        return dataclasses.replace(model_cfg, dtype="bfloat16")
    return model_cfg
