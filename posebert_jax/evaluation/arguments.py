"""The `posebert-jax evaluate` command line: its task names and options, without JAX.

`posebert-jax --help` and the parsing of every command's arguments build this parser, so it
imports nothing beyond the standard library: loading the evaluation code (and JAX with it)
here cost a `train` ~4 s before its first step. `evaluation.tasks` runs what it parses.
"""
from __future__ import annotations

__all__ = ["TASKS", "FUTURE_HORIZONS", "add_evaluate_arguments"]

TASKS = ("denoise", "fill", "drop", "future", "inbetween", "mpvpe")
FUTURE_HORIZONS = (5, 10, 15, 30)


def add_evaluate_arguments(p) -> None:
    """The `posebert-jax evaluate` options (argparse parser `p`)."""
    p.add_argument("--workdir", required=True, help="a trained run folder")
    p.add_argument("--task", nargs="+", default=["all"], choices=("all",) + TASKS,
                   help="tasks to run (default: all; mpvpe needs --body-model)")
    p.add_argument("--store", default=None, help="store to evaluate on (default: the run's)")
    p.add_argument("--splits", nargs="+", default=["test"],
                   help="splits for denoise / fill (the other tasks use the first; default: "
                        "%(default)s)")
    p.add_argument("--train-split", default="train",
                   help="split whose windows give L2P's normalisation (default: %(default)s)")
    p.add_argument("--last", action="store_true", help="use the last checkpoint, not best/")
    p.add_argument("--body-model", default=None, help="SMPL-like .pkl/.npz for MPVPE")
    p.add_argument("--observed", type=int, default=15,
                   help="observed frames for future prediction (default: %(default)s)")
    p.add_argument("--horizons", type=int, nargs="+", default=list(FUTURE_HORIZONS),
                   help="future horizons in frames (default: %(default)s)")
    p.add_argument("--compare", nargs="+", default=[], metavar="[LABEL=]RUN",
                   help="other trained run folders (e.g. a model.arch=bigru run) evaluated on "
                        "the same store, split and draws; each becomes a column beside PoseBERT "
                        "in every table and plot (LABEL default: the run's arch if not posebert, "
                        "else its folder name)")
    p.add_argument("--out", default=None, help="report folder (default: the work dir)")
    p.add_argument("--no-report", action="store_true", help="print the tables, write no report")
    p.add_argument("--force", action="store_true", help="replace an existing report")
    p.add_argument("--json", default=None, help="also write the results to this JSON file")
