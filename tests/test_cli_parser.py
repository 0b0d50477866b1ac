"""The `posebert-jax` parser loads no JAX: `--help` and the parsing of `train` / `evaluate`
arguments cost a fraction of a second, not the ~4 s of importing the evaluation code, and every
sub-command still gets all of its options (added when that sub-command is used)."""
import json
import subprocess
import sys

import pytest

from posebert_jax import cli
from posebert_jax.evaluation import arguments, tasks

# A fresh interpreter: what the parser (and parsing `train` and `evaluate`) imported.
CHILD = r"""
import contextlib, io, json, sys
from posebert_jax.cli import build_parser
parser = build_parser()
seen = {"build": sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "flax"))}
train = parser.parse_args(["train", "--config", "tiny", "--workdir", "w", "--set", "a.b=1"])
ev = parser.parse_args(["evaluate", "--workdir", "w", "--task", "denoise", "--horizons", "5"])
with contextlib.redirect_stdout(io.StringIO()) as text:
    for argv in (["--help"], ["train", "--help"], ["evaluate", "--help"]):
        try:
            parser.parse_args(argv)
        except SystemExit:
            pass
seen["parse"] = sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "jaxlib", "flax"))
seen["args"] = [train.workdir, train.overrides, ev.task, ev.horizons]
seen["help"] = "--horizons" in text.getvalue() and "--accept-store-change" in text.getvalue()
print(json.dumps(seen))
"""


def test_parser_and_parsing_load_no_jax():
    r = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True,
                       timeout=120, check=True)
    seen = json.loads(r.stdout.strip().splitlines()[-1])
    assert seen["build"] == [] and seen["parse"] == [], seen
    assert seen["args"] == ["w", ["a.b=1"], ["denoise"], [5]]
    assert seen["help"]


def test_evaluate_arguments_have_one_definition():
    assert tasks.add_evaluate_arguments is arguments.add_evaluate_arguments
    assert tasks.TASKS is arguments.TASKS and tasks.FUTURE_HORIZONS is arguments.FUTURE_HORIZONS
    args = cli.build_parser().parse_args(["evaluate", "--workdir", "w"])
    assert args.func is cli.cmd_evaluate
    assert args.task == ["all"] and args.horizons == list(tasks.FUTURE_HORIZONS)


@pytest.mark.parametrize("command, option", [
    ("evaluate", "--compare"), ("refine", "--no-outliers"), ("view", None), ("export", "--out"),
    ("import-official", "--out"), ("sweep", None), ("bench", "--json"), ("train", "--workdir")])
def test_every_command_gets_its_options_when_used(command, option, capsys):
    """The options a module adds appear in the command's help (argparse exits 0 after it)."""
    with pytest.raises(SystemExit) as e:
        cli.build_parser().parse_args([command, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: posebert-jax {command}")
    assert (option or "--") in text


def test_an_unknown_option_of_a_deferred_command_is_still_an_error(capsys):
    with pytest.raises(SystemExit) as e:
        cli.build_parser().parse_args(["refine", "--model", "m", "--input", "i", "--out", "o",
                                       "--bogus"])
    assert e.value.code == 2
    assert "--bogus" in capsys.readouterr().err


def test_flax_is_imported_without_ipython_and_ipython_still_imports():
    """A fresh interpreter: the CLI's flax import leaves IPython unloaded (no 0.4-0.6 s import
    for a notebook check) and a later `import IPython` works as ever (where it is installed)."""
    import subprocess
    import sys
    code = ("import sys\n"
            "from posebert_jax.cli import _import_flax_without_ipython\n"
            "_import_flax_without_ipython()\n"
            "assert 'flax.nnx' in sys.modules, 'flax not imported'\n"
            "assert 'IPython' not in sys.modules, 'IPython imported or left blocked'\n"
            "try:\n    import IPython\nexcept ImportError as e:\n"
            "    assert 'None in sys.modules' not in str(e), e\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
