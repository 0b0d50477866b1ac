"""`posebert-jax` turns bad environments and bad configs into exit 2 and one line naming the
file and the problem, with no work dir created by a config it rejects (issue 12, item 7)."""
import errno

import pytest
from train_fixtures import shared_trainer, store_path, tiny_cfg, trainer_cache  # noqa: F401

import posebert_jax.training.checkpoint as ckpt_mod
import posebert_jax.training.train as train_mod
import posebert_jax.training.workdir as workdir_mod
from posebert_jax.cli import main


def _train(store_path, wd, *sets, config="tiny"):
    return main(["train", "--config", str(config), "--workdir", str(wd), "--no-progress",
                 "--set", f"data.store={store_path!r}", "train.steps=4", "train.eval_every=2",
                 "ckpt.every=2", *sets])


def _error_line(capsys):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("where", ["state", "metrics"])
def test_disk_full_is_exit_2_with_a_line_and_the_run_resumes(where, store_path, tmp_path, capsys,
                                                              shared_trainer, monkeypatch):  # noqa: F811
    wd = tmp_path / "run"
    target = wd / ("checkpoints" if where == "state" else "metrics.jsonl")

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(target))
    with monkeypatch.context() as mp:
        if where == "state":
            mp.setattr(ckpt_mod, "_write_state", full)
        else:
            mp.setattr(workdir_mod.MetricsLog, "write", full)
        assert _train(store_path, wd) == 2
    line = _error_line(capsys)
    assert f"{target}: No space left on device" in line and "run the same command again" in line
    assert _train(store_path, wd) == 0  # space is back: the run completes
    assert (wd / "checkpoints" / "4").is_dir()


def test_config_file_that_raises_or_does_not_parse(tmp_path, capsys):
    raises = tmp_path / "raises.py"
    raises.write_text("import math\n\ndef get_config():\n    return math.sqrt(-1)\n")
    broken = tmp_path / "broken.py"
    broken.write_text("def get_config(:\n    pass\n")
    for path, expect in ((raises, f"{raises}:4: ValueError: math domain error"),
                         (broken, f"{broken}:1: SyntaxError")):
        assert main(["info", "--config", str(path)]) == 2
        assert expect in _error_line(capsys)


@pytest.mark.parametrize("setting", ["optim.lr=1e999", "optim.lr=-1e999", "train.masked_weight=1e999",
                                     "mask.noise_std=1e400", "data.focal=1e999",
                                     "augment.depth_max=1e999"])
def test_non_finite_floats_are_refused(setting, capsys):
    assert main(["info", "--config", "tiny", "--set", setting]) == 2
    line = _error_line(capsys)
    assert "finite" in line or ">= 0" in line or "> 0" in line, line


def test_non_finite_float_in_a_json_config_names_the_file(tmp_path, capsys):
    import json

    from posebert_jax.config.loading import load_config, to_dict
    d = to_dict(load_config("tiny"))
    d["optim"]["lr"] = float("nan")
    path = tmp_path / "c.json"
    path.write_text(json.dumps(d))  # json writes NaN, and json.loads reads it back
    assert main(["info", "--config", str(path)]) == 2
    assert f"{path}: optim.lr must be a finite number, got nan" in _error_line(capsys)


def test_memory_error_is_a_line(store_path, tmp_path, capsys, monkeypatch):  # noqa: F811
    def absurd(*a, **k):
        raise MemoryError("Unable to allocate 7.28 TiB for an array with shape (1000000000000, 2)")
    monkeypatch.setattr(train_mod, "train_and_evaluate", absurd)
    assert _train(store_path, tmp_path / "run") == 2
    line = _error_line(capsys)
    assert "out of memory" in line and "7.28 TiB" in line and "train --config tiny" in line


@pytest.mark.parametrize("bad", ["data.window=100", "data.train_split='nope'"])
def test_a_config_error_found_late_creates_no_work_dir(bad, store_path, tmp_path, capsys):  # noqa: F811
    wd = tmp_path / "run"
    assert _train(store_path, wd, bad) == 2
    _error_line(capsys)
    assert not wd.exists()


def test_a_locked_work_dir_is_a_line(store_path, tmp_path, capsys):  # noqa: F811
    wd = tmp_path / "run"
    wd.mkdir()
    with workdir_mod.WorkdirLock(wd):
        assert _train(store_path, wd) == 2
    assert "is in use by pid" in _error_line(capsys)
