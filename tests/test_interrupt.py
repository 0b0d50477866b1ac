"""SIGINT / SIGTERM (issue 19): the first one finishes the step, saves a checkpoint at it and
stops with one line (no traceback); the resumed run equals the uninterrupted one; a second
signal stops at once."""
import os
import signal
import subprocess
import sys
import time

import pytest
from train_fixtures import rows, same_arrays, store_path, tiny_cfg, trainer_cache  # noqa: F401

import posebert_jax.training.loop as loop_mod
import posebert_jax.training.train as train_mod
from posebert_jax.training.checkpoint import verify
from posebert_jax.training.loop import TrainingInterrupted
from posebert_jax.training.train import train_and_evaluate
from posebert_jax.training.workdir import read_metrics

RUN = ["train.steps=10", "train.eval_every=3", "ckpt.every=4", "train.log_every=2"]


def _signal_at(monkeypatch, step, *signums):
    real = loop_mod.RunBook.after_step

    def after_step(self, s, *a, **k):
        if s == step:
            for signum in signums:
                os.kill(os.getpid(), signum)
        return real(self, s, *a, **k)
    monkeypatch.setattr(loop_mod.RunBook, "after_step", after_step)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_saves_the_step_and_the_resume_is_exact(signum, store_path, tmp_path,  # noqa: F811
                                                         trainer_cache, monkeypatch):  # noqa: F811
    monkeypatch.setattr(train_mod, "Trainer", trainer_cache)
    ref = train_and_evaluate(tiny_cfg(store_path, *RUN), tmp_path / "ref", progress=False)
    wd = tmp_path / "run"
    with monkeypatch.context() as mp:
        _signal_at(mp, 5, signum)
        with pytest.raises(TrainingInterrupted, match=rf"{signum.name}: stopped after step 5, "
                                                      rf"saved {wd / 'checkpoints' / '5'}"):
            train_and_evaluate(tiny_cfg(store_path, *RUN), wd, progress=False)
    verify(wd / "checkpoints" / "5")  # the step the signal came in, not the last cadence save (4)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handlers given back
    res = train_and_evaluate(tiny_cfg(store_path, *RUN), wd, progress=False)
    assert rows(res["history"]) == rows(ref["history"])
    assert same_arrays(res["last_params"], ref["last_params"])
    assert same_arrays(res["params"], ref["params"]) and res["best_step"] == ref["best_step"]


def test_a_second_signal_stops_at_once(store_path, tmp_path, trainer_cache, monkeypatch):  # noqa: F811
    monkeypatch.setattr(train_mod, "Trainer", trainer_cache)
    wd = tmp_path / "run"
    _signal_at(monkeypatch, 5, signal.SIGTERM, signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt) as e:
        train_and_evaluate(tiny_cfg(store_path, *RUN), wd, progress=False)
    assert not isinstance(e.value, TrainingInterrupted)
    assert sorted(p.name for p in (wd / "checkpoints").iterdir()) == ["4"]  # no save at 5


def test_a_real_train_process_saves_on_sigterm_then_sigint(store_path, tmp_path):  # noqa: F811
    wd = tmp_path / "run"
    cmd = [sys.executable, "-m", "posebert_jax.cli", "train", "--config", "tiny", "--workdir",
           str(wd), "--no-progress", "--set", f"data.store={store_path!r}", "train.steps=100000",
           "train.eval_every=0", "ckpt.every=100000", "train.log_every=1"]
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_DISABLE_MOST_OPTIMIZATIONS": "1"}
    saved = 0
    for signum in (signal.SIGTERM, signal.SIGINT):
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        t0 = time.time()
        while time.time() - t0 < 240 and proc.poll() is None:
            logged = [r["step"] for r in read_metrics(wd) if r["kind"] == "train"]
            if logged and logged[-1] >= saved + 3:
                break
            time.sleep(0.05)
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=240)
        assert proc.returncode == 130, err[-2000:]
        assert "Traceback" not in err and "Traceback" not in out, err[-3000:]
        assert err.strip().splitlines()[-1].startswith("posebert-jax train: interrupted")
        steps = sorted(int(p.name) for p in (wd / "checkpoints").iterdir())
        assert steps[-1] >= saved + 3, steps  # saved at the signal's step (no cadence save)
        verify(wd / "checkpoints" / str(steps[-1]))
        saved = steps[-1]
