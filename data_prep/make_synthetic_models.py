"""Write synthetic SMPL- and MANO-format model files (exact real layout, procedural contents).

    python data_prep/make_synthetic_models.py --out DIR [--seed 0] [--format pkl npz]

writes DIR/SMPL_SYNTHETIC.{pkl,npz} and DIR/MANO_RIGHT_SYNTHETIC.{pkl,npz}, readable by
`posebert_jax.models.body_model.load_body_model` like the real (licence-gated) SMPL / MANO files.
See posebert_jax/data/synthetic_models.py for what the files contain.
"""
from __future__ import annotations

import argparse
import os
import sys

try:
    from posebert_jax.data.synthetic_models import write_synthetic_mano, write_synthetic_smpl
except ImportError:  # run from a checkout without the package installed
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    from posebert_jax.data.synthetic_models import write_synthetic_mano, write_synthetic_smpl


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Write synthetic SMPL (6890 vertices, 24 joints) and MANO (778 vertices, "
                    "16 joints) model files in the layout of the real ones: .pkl (latin1-readable "
                    "protocol-2 pickle, chumpy-style arrays, sparse J_regressor) and/or .npz.")
    p.add_argument("--out", required=True, help="output folder (created if missing)")
    p.add_argument("--seed", type=int, default=0, help="seed of the procedural contents (default 0)")
    p.add_argument("--format", nargs="+", choices=("pkl", "npz"), default=["pkl", "npz"],
                   help="file formats to write (default: both)")
    p.add_argument("--only", choices=("smpl", "mano"), default=None, help="write just one model")
    return p


def main(argv=None) -> list[str]:
    args = build_parser().parse_args(argv)
    written = []
    for fmt in args.format:
        if args.only in (None, "smpl"):
            written.append(write_synthetic_smpl(os.path.join(args.out, f"SMPL_SYNTHETIC.{fmt}"), args.seed))
        if args.only in (None, "mano"):
            written.append(write_synthetic_mano(os.path.join(args.out, f"MANO_RIGHT_SYNTHETIC.{fmt}"), args.seed))
    for w in written:
        print(w)
    return written


if __name__ == "__main__":
    main()
