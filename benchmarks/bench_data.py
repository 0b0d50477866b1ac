"""Throughput of the training data pipeline (windows/s): `posebert_jax.bench.data.main`.

    python benchmarks/bench_data.py [--store DIR] [--batch 32] [--window 16] [--batches 60]
                                    [--workers 0 2] [--representation rotations keypoints3d]
"""
from posebert_jax.bench.data import main

if __name__ == "__main__":  # grain workers are spawned: this guard is required
    raise SystemExit(main())
