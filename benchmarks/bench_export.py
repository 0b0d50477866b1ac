"""Per-window inference latency of an exported PoseBERT: JAX (jitted) vs onnxruntime vs NumPy.

    python benchmarks/bench_export.py --weights weights.npz [--onnx model.onnx] [--batch 1]
    python benchmarks/bench_export.py --preset lafan          # random weights of a preset

Measured side by side in one process, interleaved rounds, medians; prints ms per window and
ratios to JAX. (The graph is converted here when --onnx is not given.) Numbers from a shared
machine: read the ratios.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--weights", help="an .npz / .safetensors export")
    src.add_argument("--preset", help="a model preset with random weights")
    p.add_argument("--onnx", help="its ONNX graph (default: converted now)")
    p.add_argument("--batch", type=int, default=1, help="windows per call (default %(default)s)")
    p.add_argument("--window", type=int, default=None, help="T (default: the export's window)")
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    args = p.parse_args(argv)

    import jax
    from flax import nnx

    from posebert_jax.inference import export as ex
    from posebert_jax.inference import numpy_forward as npf
    from posebert_jax.inference import onnx_export as ox
    if args.weights:
        model, config = ex.load_export(args.weights)
        weights = npf.load_weights(args.weights)
        window = args.window or config.get("window") or 16
    else:
        from posebert_jax.config.presets import model_preset
        from posebert_jax.models.posebert import PoseBERT
        model = PoseBERT(model_preset(args.preset), rngs=nnx.Rngs(0))
        arrays, config = ex.make_export(model)
        weights = dict(arrays, config_json=json.dumps(config))
        window = args.window or 16
    cfg = model.cfg
    with tempfile.TemporaryDirectory() as tmp:
        onnx_path = args.onnx or ox.export_onnx(model, Path(tmp) / "m.onnx", window=window)
        sess = ox.onnx_session(onnx_path, threads=args.threads)

        rng = np.random.default_rng(0)
        B, T = args.batch, window
        x = rng.normal(size=(B, T, cfg.input_dim)).astype(np.float32)
        mask = (rng.random((B, T)) > 0.2).astype(np.float32)
        graphdef, state = nnx.split(model)
        jf = jax.jit(lambda s, a, m: nnx.merge(graphdef, s)(a, m)["rotmats"])

        runners = {
            "jax (jit, CPU)": lambda: jax.block_until_ready(jf(state, x, mask)),
            "onnxruntime (CPU)": lambda: ox.run_onnx(sess, x, mask),
            "numpy float64": lambda: npf.numpy_forward(weights, x, mask),
        }
        ref = np.asarray(jf(state, x, mask))
        errs = {"onnxruntime (CPU)": ex.max_relative_error(ox.run_onnx(sess, x, mask)["rotmats"], ref),
                "numpy float64": ex.max_relative_error(npf.numpy_forward(weights, x, mask)["rotmats"], ref)}
        for f in runners.values():      # warm up (compile, allocate)
            f(), f()
        times = {k: [] for k in runners}
        for _ in range(args.rounds):
            for k, f in runners.items():
                t0 = time.perf_counter()
                f()
                times[k].append(time.perf_counter() - t0)
    med = {k: 1e3 * float(np.median(v)) / B for k, v in times.items()}
    base = med["jax (jit, CPU)"]
    print(f"model D={cfg.dim} L={cfg.depth} input_dim={cfg.input_dim} J={cfg.num_joints}; "
          f"batch {B} x T={T}; {args.rounds} interleaved rounds, medians")
    print(f"{'runtime':<20s}{'ms / window':>12s}{'vs jax':>9s}{'max rel err vs jax':>22s}")
    for k, v in med.items():
        e = errs.get(k)
        print(f"{k:<20s}{v:>12.3f}{v / base:>8.2f}x{'' if e is None else f'{e:>22.2e}'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
