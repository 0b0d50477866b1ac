"""Held out means held out: no study, benchmark or threshold search in experiments/ or
benchmarks/ reads the test split unless told to (a `--split test` on its command line).

Static: every "test" string literal outside docstrings in those files is a read of the test
split (a split name passed to a loader, a `--split` default, a split constant); each must be
listed below with why it is legitimate, and every study declares the split its points are
scored on (SPLIT, validation).
"""
import ast
import importlib.util
import inspect
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("experiments", "benchmarks")

# Reads of the test split that choose nothing: (file, source line stripped) -> why.
LEGITIMATE = {
    ("benchmarks/check_export_run.py", 'for i in store.split_sequences("test")]'):
        "inputs of a numerical equivalence check of the exported formats against the model "
        "(relative differences of outputs, no score against ground truth, no choice)",
    ("benchmarks/time_to_first_step.py",
     'for i, (n, split) in enumerate([(1500, "train"), (400, "val"), (400, "test")])]'):
        "names the splits of the small store it generates (writes a test split, scores nothing)",
}
# Reads in files other helpers own, to change there (a `--split` argument defaulting to "val"):
# listed so this test catches every new one; an entry no longer found fails (remove it).
PENDING: dict = {}


def _docstring_nodes(tree):
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
                    and isinstance(body[0].value.value, str):
                out.add(id(body[0].value))
    return out


def test_split_literals(path: Path) -> list[tuple[str, str]]:
    """(file, stripped source line) of every "test" literal outside docstrings."""
    text = path.read_text()
    tree = ast.parse(text)
    docs = _docstring_nodes(tree)
    lines = text.splitlines()
    rel = path.relative_to(ROOT).as_posix()
    nodes = sorted((n for n in ast.walk(tree) if isinstance(n, ast.Constant) and n.value == "test"
                    and id(n) not in docs), key=lambda n: (n.lineno, n.col_offset))
    return [(rel, lines[n.lineno - 1].strip()) for n in nodes]


test_split_literals.__test__ = False  # a helper, not a test


def _scripts():
    return sorted(p for f in FOLDERS for p in (ROOT / f).glob("*.py"))


def test_no_study_or_benchmark_reads_the_test_split_unless_told():
    found = {hit for p in _scripts() for hit in test_split_literals(p)}
    unexplained = sorted(found - set(LEGITIMATE) - set(PENDING))
    assert not unexplained, ("reads of the test split in experiments/ or benchmarks/ (take a "
                             f"--split argument defaulting to 'val' instead): {unexplained}")
    stale = sorted((set(LEGITIMATE) | set(PENDING)) - found)
    assert not stale, f"listed here but no longer in the code (remove them from this test): {stale}"


def test_the_detector_sees_split_reads(tmp_path):
    """The static check against hand-written cases: loader calls, --split defaults, constants
    count; docstrings and other strings do not."""
    p = tmp_path / "x.py"
    p.write_text('"""Docs: scored on the "test" split."""\n'
                 'import argparse\n'
                 'def f(store):\n'
                 '    """test"""\n'
                 '    a = store.split_sequences("test")\n'
                 '    b = split_rotmats(store, split="test")\n'
                 '    p = argparse.ArgumentParser(); p.add_argument("--split", default="test")\n'
                 '    SPLIT = "test"\n'
                 '    ok = split_rotmats(store, "val"), "testing", "test_fill"\n')
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        hits = [line for _, line in test_split_literals(p)]
    finally:
        ROOT = saved
    assert hits == ['a = store.split_sequences("test")', 'b = split_rotmats(store, split="test")',
                    'p = argparse.ArgumentParser(); p.add_argument("--split", default="test")',
                    'SPLIT = "test"']


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(f"_study_{path.stem}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("path", sorted((ROOT / "experiments").glob("*.py")), ids=lambda p: p.name)
def test_every_study_is_scored_on_validation(path):
    mod = _load(path)
    assert hasattr(mod, "get_sweep") or hasattr(mod, "AXES") or hasattr(mod, "SEARCH"), path
    assert getattr(mod, "SPLIT", None) == "val", f"{path.name}: SPLIT must be 'val'"


def test_steps_to_win_scores_the_split_it_is_given():
    mod = _load(ROOT / "benchmarks" / "steps_to_win.py")
    assert mod.build_parser().parse_args(["--out", "x"]).split == "val"
    assert mod.build_parser().parse_args(["--out", "x", "--split", "test"]).split == "test"
    # every scoring call reads the parsed split: the split_rotmats call takes a.split
    tree = ast.parse((ROOT / "benchmarks" / "steps_to_win.py").read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call)
             and getattr(n.func, "id", getattr(n.func, "attr", None)) == "split_rotmats"]
    assert calls and all(ast.unparse(c.args[1]) == "a.split" for c in calls)


def test_the_sweep_scores_a_study_on_its_split():
    from posebert_jax.sweeps.results import score_workdir
    default = inspect.signature(score_workdir).parameters["splits"].default
    assert "test" not in default


def test_a_sweep_point_is_scored_on_its_studys_split(tmp_path):
    from posebert_jax.sweeps.runner import group_command, point_command
    from posebert_jax.sweeps.studies import StudyError, load_study
    path = tmp_path / "s.py"
    path.write_text('BASE = "tiny"\ndef get_sweep():\n    return [{"model.depth": 1}]\nSPLIT = "val"\n')
    study = load_study(path)
    assert study.split == "val"
    cmd = point_command(study.base, tmp_path / "p", {}, [], split=study.split)
    assert cmd[cmd.index("--split") + 1] == "val"
    assert group_command(study.base, [], split="val")[-3:-2] == ["val"]
    path.write_text('BASE = "tiny"\ndef get_sweep():\n    return [{"model.depth": 1}]\n')
    assert load_study(path).split == "val"  # a study that says nothing is scored on validation
    path.write_text('BASE = "tiny"\ndef get_sweep():\n    return [{"model.depth": 1}]\nSPLIT = 3\n')
    with pytest.raises(StudyError, match="SPLIT"):
        load_study(path)


def test_the_sweeps_baseline_columns_are_tuned_on_validation(tmp_path):
    """score_workdir's Savitzky-Golay column is the filter with the window and order tuned on
    the store's validation split (scored independently here with those values), and the tuned
    filter is no worse on validation than the untuned default."""
    from train_fixtures import tiny_cfg
    from posebert_jax.data.store import MotionStore
    from motion_fixtures import write_tiny_store
    from posebert_jax.evaluation.evaluate import DENOISE, evaluate_sequences, split_rotmats
    from posebert_jax.evaluation.tasks import tune_baselines
    from posebert_jax.sweeps.results import score_workdir
    from posebert_jax.training.train import train_and_evaluate
    store_path = write_tiny_store(tmp_path / "store")
    wd = tmp_path / "run"
    train_and_evaluate(tiny_cfg(store_path, "train.steps=2", "train.eval_every=1"), wd, progress=False)
    scores = score_workdir(wd)
    store = MotionStore.open(store_path)
    tuned = tune_baselines(store, tasks=("denoise", "fill"))["error_models"]["denoise"]["savgol"]
    sg = tuned["params"]
    ref = evaluate_sequences(split_rotmats(store, "val"), store.skeleton, DENOISE,
                             methods=("savgol",), savgol_window=sg["window"],
                             savgol_order=sg["order"])["savgol"]
    assert scores["val_denoise"]["savgol"]["mpjpe"] == pytest.approx(ref["mpjpe"], rel=1e-6)
    assert tuned["mpjpe"] <= tuned["default"]["mpjpe"] + 1e-9


def test_refines_knob_search_tunes_on_validation_and_refuses_the_test_split():
    mod = _load(ROOT / "benchmarks" / "tune_refine.py")
    assert mod.build_parser().parse_args(["--model", "x"]).split == "val"
    with pytest.raises(SystemExit, match="not the test split"):
        mod.main(["--model", "nowhere", "--split", "test"])   # refused before any model loads
