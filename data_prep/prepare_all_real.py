"""Prepare a store from all-real: thin wrapper of `posebert-jax prepare all-real` (see posebert_jax/prepare.py).

Usage: python data_prep/prepare_all_real.py --help
"""
import sys

from posebert_jax.prepare import main

if __name__ == "__main__":
    sys.exit(main(["all-real", *sys.argv[1:]]))
