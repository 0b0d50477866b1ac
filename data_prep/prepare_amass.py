"""Prepare a store from amass: thin wrapper of `posebert-jax prepare amass` (see posebert_jax/prepare.py).

Usage: python data_prep/prepare_amass.py --help
"""
import sys

from posebert_jax.prepare import main

if __name__ == "__main__":
    sys.exit(main(["amass", *sys.argv[1:]]))
