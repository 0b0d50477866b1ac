"""Prepare a store from lafan: thin wrapper of `posebert-jax prepare lafan` (see posebert_jax/prepare.py).

Usage: python data_prep/prepare_lafan.py --help
"""
import sys

from posebert_jax.prepare import main

if __name__ == "__main__":
    sys.exit(main(["lafan", *sys.argv[1:]]))
