"""Prepare a store from bvh: thin wrapper of `posebert-jax prepare bvh` (see posebert_jax/prepare.py).

Usage: python data_prep/prepare_bvh.py --help
"""
import sys

from posebert_jax.prepare import main

if __name__ == "__main__":
    sys.exit(main(["bvh", *sys.argv[1:]]))
