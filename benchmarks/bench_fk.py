"""The two forward-kinematics traversals side by side: `posebert_jax.bench.fk.main`.

    python benchmarks/bench_fk.py [--runs 200] [--grad]
"""
from posebert_jax.bench.fk import main

if __name__ == "__main__":
    raise SystemExit(main())
