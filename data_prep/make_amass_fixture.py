"""Write a small synthetic AMASS-layout tree (SMPL-H and SMPL-X stage-ii files, both frame-rate key
spellings, a shape.npz, and four bad files: truncated, NaN, fps 0, unknown layout).

Usage: python data_prep/make_amass_fixture.py ROOT [--seed 0]
Then:  posebert-jax prepare amass ROOT --out STORE
"""
import sys

from posebert_jax.prepare import main

if __name__ == "__main__":
    sys.exit(main(["amass-fixture", *sys.argv[1:]]))
