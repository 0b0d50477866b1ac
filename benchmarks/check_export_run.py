"""End-to-end export check of a trained work dir: every format, each checked against the model.

    python benchmarks/check_export_run.py --workdir runs/a --out /tmp/exports

Exports the best checkpoint through the CLI as .npz, .safetensors and ONNX (and official-pt when
the architecture has an official equivalent), then on the held-out windows of the run's store
(random ones when the store is gone), with random masks:
* runs numpy_forward.py copied alone into an empty folder, in a fresh interpreter where jax,
  flax and posebert_jax are unimportable, and compares it with the Flax model;
* compares load_model(npz / safetensors) with the checkpoint's model (must be bit-identical);
* compares the ONNX graph in onnxruntime with JAX;
* official-pt: writes it, imports it back (import-official), compares arrays and outputs.
Prints the max relative errors (max |a - b| / max |b|) and the per-window latencies.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np


def _windows(cfg, n: int, seed: int = 0):
    """(inputs, mask) of n windows from the run's test split (random when unavailable)."""
    rng = np.random.default_rng(seed)
    T = cfg.data.window
    try:
        from posebert_jax.data.store import MotionStore
        if cfg.data.representation != "rotations":
            raise ValueError("not a rotation input")
        store = MotionStore.open(cfg.data.store)
        seqs = [np.asarray(store.sequence_rotations(i))
                for i in store.split_sequences("test")]
        seqs = [r for r in seqs if len(r) > T]
        picks = rng.integers(0, len(seqs), n)
        x = np.stack([seqs[k][s:s + T].reshape(T, -1) for k in picks
                      for s in [int(rng.integers(0, len(seqs[k]) - T))]]).astype(np.float32)
        x += 0.02 * rng.normal(size=x.shape).astype(np.float32)
        source = "test split (+ noise 0.02)"
    except Exception as e:
        x = rng.normal(size=(n, T, cfg.model.input_dim)).astype(np.float32)
        source = f"random (store unusable: {e})"
    mask = rng.random((n, T)) > 0.25
    mask[0] = True
    return x, mask, source


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", required=True)
    p.add_argument("--out", required=True, help="folder for the exported files (created)")
    p.add_argument("--windows", type=int, default=8)
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    from posebert_jax.inference import export as ex
    from posebert_jax.inference import numpy_forward as npf
    from posebert_jax.cli import main as cli
    model, cfg, source = ex.load_run(args.workdir)
    print(f"work dir {args.workdir}: {source}; model {cfg.model.dim}x{cfg.model.depth}, "
          f"init_from={cfg.model.init_from}, start_filter={cfg.model.start_filter}, "
          f"noise_conditioning={cfg.model.noise_conditioning}")
    files = {"npz": out / "weights.npz", "safetensors": out / "weights.safetensors",
             "onnx": out / "posebert.onnx"}
    for fmt, path in files.items():
        assert cli(["export", args.workdir, "--out", str(path), "--format", fmt, "--force"]) == 0
    x, mask, xsrc = _windows(cfg, args.windows)
    np.savez(out / "inputs.npz", x=x, mask=mask)
    ref = {k: np.asarray(v) for k, v in model(x, mask).items()}
    print(f"inputs: {args.windows} windows of T={cfg.data.window} from the {xsrc}, "
          f"{1 - mask.mean():.0%} of frames masked")

    # NumPy forward, alone, JAX unimportable
    alone = Path(tempfile.mkdtemp(prefix="numpy_forward_alone-", dir=out))  # fresh, never a user's folder
    shutil.copy(npf.__file__, alone / "numpy_forward.py")
    script = textwrap.dedent(f"""
        import sys, time
        for name in ("jax", "jaxlib", "flax", "posebert_jax"):
            sys.modules[name] = None
        sys.path.insert(0, {str(alone)!r})
        import numpy as np, numpy_forward as f
        z = np.load({str(out / 'inputs.npz')!r})
        w = f.load_weights({str(files['npz'])!r})
        t0 = time.perf_counter(); o = f.numpy_forward(w, z["x"], z["mask"]); dt = time.perf_counter() - t0
        np.savez({str(out / 'numpy_out.npz')!r}, **o)
        print(f"{{1e3 * dt / len(z['x']):.2f}}")
    """)
    res = subprocess.run([sys.executable, "-I", "-c", script], cwd=alone, capture_output=True,
                         text=True, timeout=600)
    if res.returncode:
        print(res.stderr)
        return 1
    got = np.load(out / "numpy_out.npz")
    print(f"numpy_forward.py alone (jax unimportable) vs Flax: rotmats max rel err "
          f"{ex.max_relative_error(got['rotmats'], ref['rotmats']):.2e} "
          f"({float(res.stdout.strip()):.2f} ms/window in float64)")

    for fmt in ("npz", "safetensors"):
        back = ex.load_model(files[fmt])(x, mask)
        same = all(np.array_equal(np.asarray(back[k]), ref[k]) for k in ("rotmats", "sixd"))
        print(f"load_model({fmt}) vs checkpoint model: {'bit-identical' if same else 'DIFFERENT'}")

    from posebert_jax.inference import onnx_export as ox
    sess = ox.onnx_session(files["onnx"])
    o = ox.run_onnx(sess, np.nan_to_num(x), mask)
    print(f"ONNX in onnxruntime vs JAX: rotmats max rel err "
          f"{ex.max_relative_error(o['rotmats'], ref['rotmats']):.2e}")
    T2 = min(cfg.data.window * 2, cfg.model.max_len)
    if cfg.model.pos_encoding != "sine":
        x2, m2, _ = _windows(cfg, 2, seed=1)
        x2 = np.concatenate([x2, x2], axis=1)[:, :T2]
        m2 = np.concatenate([m2, m2], axis=1)[:, :T2]
        print(f"  dynamic window T={T2}, B=2: max rel err "
              f"{ex.max_relative_error(ox.run_onnx(sess, x2, m2)['rotmats'], np.asarray(model(x2, m2)['rotmats'])):.2e}")

    from posebert_jax.inference.official import official_incompatibilities
    bad = official_incompatibilities(cfg.model)
    if bad:
        print("official-pt: not applicable to this model (" + ", ".join(bad) + ")")
    else:
        pt, back = out / "posebert.pt", out / "from_official.npz"
        assert cli(["export", args.workdir, "--out", str(pt), "--format", "official-pt",
                    "--force"]) == 0
        assert cli(["import-official", str(pt), "--out", str(back), "--heads",
                    str(cfg.model.num_heads), "--force"]) == 0
        a, _ = ex.read_export(files["npz"])
        b, _ = ex.read_export(back)
        same = set(a) == set(b) and all(np.array_equal(a[k], b[k]) for k in a)
        o = ex.load_model(back)(x, mask)
        print(f"official-pt round trip: arrays {'identical' if same else 'DIFFERENT'}; outputs "
              f"max rel err {ex.max_relative_error(o['rotmats'], ref['rotmats']):.2e}")

    sys.path.insert(0, str(Path(__file__).parent))
    from bench_export import main as bench
    bench(["--weights", str(files["npz"]), "--onnx", str(files["onnx"])])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
