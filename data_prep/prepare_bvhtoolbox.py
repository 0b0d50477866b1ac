"""Prepare a store from bvhtoolbox: thin wrapper of `posebert-jax prepare bvhtoolbox` (see posebert_jax/prepare.py).

Usage: python data_prep/prepare_bvhtoolbox.py --help
"""
import sys

from posebert_jax.prepare import main

if __name__ == "__main__":
    sys.exit(main(["bvhtoolbox", *sys.argv[1:]]))
