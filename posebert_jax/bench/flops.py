"""FLOPs of the train step: an analytic count of its matmuls and XLA's count of the compiled step.

GFLOP/s, and a fraction of the machine's matmul peak, need the work per step; counting it from
the model config (checked against XLA's cost analysis in the tests) gives the same number for
our step and for the PyTorch twin, which has no cost analysis of its own.
"""
from __future__ import annotations


def forward_matmul_flops(m, B: int, T: int) -> dict:
    """Multiply-add FLOPs (2 per MAC) of PoseBERT's forward matmuls, by part."""
    N = B * T
    inner = m.num_heads * m.head_dim
    block = (2 * N * m.dim * 3 * inner                      # to_qkv
             + 2 * 2 * B * m.num_heads * T * T * m.head_dim  # logits and attn @ v
             + 2 * N * inner * m.dim                         # to_out
             + 2 * 2 * N * m.dim * m.mlp_dim)                # fc1, fc2
    applications = m.regressor_iters * (1 if m.regressor_at_end else m.depth)
    out = m.output_dim
    reg = applications * 2 * N * ((m.dim + out) * m.mlp_dim + m.mlp_dim * out)
    if m.predict_translation:
        reg += applications * 2 * N * ((m.dim + 3) * m.mlp_dim + m.mlp_dim * 3)
    return {"embed": 2 * N * m.input_dim * m.dim, "blocks": m.depth * block, "regressors": reg,
            "noise_embed": 2 * N * m.dim if m.noise_conditioning else 0}


def train_step_flops(m, B: int, T: int) -> int:
    """Analytic matmul FLOPs of one train step: forward + backward (2x forward, less the
    embedding's input gradient, which nothing needs). Elementwise work is not counted."""
    f = forward_matmul_flops(m, B, T)
    total = sum(f.values())
    return int(3 * total - f["embed"] - f["noise_embed"])


def xla_flops(compiled) -> float | None:
    """FLOPs of a compiled program by XLA's cost analysis, None where the backend gives none."""
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float(ca["flops"]) if ca and "flops" in ca else None
