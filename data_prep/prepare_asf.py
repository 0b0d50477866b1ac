"""Prepare a store from asf: thin wrapper of `posebert-jax prepare asf` (see posebert_jax/prepare.py).

Usage: python data_prep/prepare_asf.py --help
"""
import sys

from posebert_jax.prepare import main

if __name__ == "__main__":
    sys.exit(main(["asf", *sys.argv[1:]]))
