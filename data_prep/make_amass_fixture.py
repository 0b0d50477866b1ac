"""Write a small synthetic AMASS-layout tree (SMPL-H and SMPL-X stage-ii files, both frame-rate key
spellings, a shape.npz, and bad files: truncated, NaN, fps 0, unknown layout, random bytes).

Usage: python data_prep/make_amass_fixture.py ROOT [--seed 0]
Then:  posebert-jax prepare amass ROOT --out STORE
"""
from __future__ import annotations

import argparse
import sys

from posebert_jax.data.sources.amass_fixture import write_amass_fixture


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", help="folder to write")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    info = write_amass_fixture(args.root, seed=args.seed)
    print(f"wrote an AMASS-layout fixture tree in {args.root}: "
          f"{sum(map(len, info['splits'].values()))} good files, {len(info['skipped'])} bad ones")
    return 0


if __name__ == "__main__":
    sys.exit(main())
