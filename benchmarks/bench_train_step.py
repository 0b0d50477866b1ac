"""Train-step speed of presets, ours only: ms/step and sequences/s of the jitted train step.

    python benchmarks/bench_train_step.py --preset smpl --batch 32 --window 16 [--repeats 30]
                                          [--precision fp32] [--set section.key=value ...]

`posebert_jax.bench.step.bench_case` without the torch twin (`posebert-jax bench` has the twin,
the peaks and the table), on random inputs of the right shapes (the data pipeline is measured by
bench_data.py), with `--set` overrides of the preset; the median and quartiles over repeats after
one untimed step. The machine is shared: compare ratios measured in one run.
"""
from __future__ import annotations

import argparse


def main(argv=None) -> int:
    import jax

    from posebert_jax.bench.step import bench_case
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", nargs="+", default=["smpl", "lafan"])
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--window", type=int, default=16)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    p.add_argument("--set", dest="overrides", nargs="*", default=[])
    a = p.parse_args(argv)
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {jax.device_count()} device(s)")
    print(f"{'preset':<8}{'B':>4}{'T':>4}{'compile s':>11}{'ms/step':>10}{'[q1, q3]':>18}{'seq/s':>9}")
    for name in a.preset:
        r = bench_case(name, f"B{a.batch}xT{a.window}", a.precision, steps=a.repeats, warmup=1,
                       peaks={}, with_torch=False, overrides=a.overrides)
        q1, q3 = r["jax_ms_iqr"]
        print(f"{name:<8}{a.batch:>4}{a.window:>4}{r['jax_compile_s']:>11.1f}"
              f"{r['jax_ms_median']:>10.1f}   [{q1:6.1f}, {q3:6.1f}]{r['jax_seq_per_s']:>9.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
