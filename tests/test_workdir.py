"""Work-dir files (issue 12, item 5): one `train` per work dir (a lock naming its holder, taken
over when the holder died), metrics.jsonl without duplicate rows, atomic rewrites, and JSON
errors that name their file."""
import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
from train_fixtures import rows, shared_trainer, store_path, tiny_cfg, trainer_cache  # noqa: F401

import posebert_jax.training.checkpoint as ckpt_mod
import posebert_jax.training.workdir as workdir_mod
from posebert_jax.training.train import train_and_evaluate
from posebert_jax.common.files import read_json
from posebert_jax.training.workdir import (MetricsLog, WorkdirBusy, WorkdirLock, read_metrics,
                                           truncate_metrics)


def test_a_second_run_on_a_locked_work_dir_is_refused_naming_the_holder(store_path, tmp_path,
                                                                         shared_trainer):  # noqa: F811
    wd = tmp_path / "run"
    wd.mkdir()
    with WorkdirLock(wd):
        with pytest.raises(WorkdirBusy, match=rf"in use by pid {os.getpid()} on "
                                              rf"{socket.gethostname()} since 20\d\d-"):
            train_and_evaluate(tiny_cfg(store_path, "train.steps=2"), wd, progress=False)
    assert sorted(p.name for p in wd.iterdir()) == ["train.lock"]  # nothing written meanwhile
    res = train_and_evaluate(tiny_cfg(store_path, "train.steps=2"), wd, progress=False)  # released
    assert res["steps"] == 2


def test_lock_held_by_another_process_then_taken_over_after_its_kill(tmp_path):
    code = ("import sys, time; from posebert_jax.training.workdir import WorkdirLock; "
            "WorkdirLock(sys.argv[1]).acquire(); print('locked', flush=True); time.sleep(600)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        with pytest.raises(WorkdirBusy, match=rf"pid {proc.pid} on {socket.gethostname()}"):
            WorkdirLock(tmp_path).acquire()
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert json.loads((tmp_path / "train.lock").read_text())["pid"] == proc.pid  # stale holder
    lock = WorkdirLock(tmp_path).acquire()  # the dead holder's lock is taken over
    assert json.loads((tmp_path / "train.lock").read_text())["pid"] == os.getpid()
    lock.release()


class Crash(BaseException):
    pass


def test_rerun_after_a_crash_before_any_checkpoint_has_no_duplicate_rows(store_path, tmp_path,
                                                                         shared_trainer,  # noqa: F811
                                                                         monkeypatch):
    cfg = tiny_cfg(store_path, "train.steps=8", "train.eval_every=0", "ckpt.every=8",
                   "train.log_every=2")
    ref = train_and_evaluate(cfg, tmp_path / "ref", progress=False)

    def no_save(*a, **k):
        raise Crash()
    with monkeypatch.context() as mp:
        mp.setattr(ckpt_mod, "_write_state", no_save)
        with pytest.raises(Crash):
            train_and_evaluate(cfg, tmp_path / "run", progress=False)
    assert len(rows(read_metrics(tmp_path / "run"))) == 4  # rows of steps 2..8, no checkpoint
    res = train_and_evaluate(cfg, tmp_path / "run", progress=False)
    assert rows(res["history"]) == rows(ref["history"])


def test_metrics_rewrite_is_atomic(tmp_path, monkeypatch):
    log = MetricsLog(tmp_path)
    for s in (1, 2, 3):
        log.write(s, "train", {"loss": float(s)})
    log.close()
    before = (tmp_path / "metrics.jsonl").read_bytes()

    def killed(*a):
        raise Crash()
    with monkeypatch.context() as mp:
        mp.setattr(workdir_mod.os, "replace", killed)  # killed between the temp file and the swap
        with pytest.raises(Crash):
            truncate_metrics(tmp_path, 1)
    assert (tmp_path / "metrics.jsonl").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.jsonl"]  # no temp file left
    truncate_metrics(tmp_path, 1)
    assert [r["step"] for r in read_metrics(tmp_path)] == [1]


def test_a_torn_last_row_is_dropped_and_a_bad_row_names_file_and_line(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"step": 1, "kind": "train", "loss": 1.0}\n{"step": 2, "ki')  # killed mid-append
    assert [r["step"] for r in read_metrics(tmp_path)] == [1]
    truncate_metrics(tmp_path, 5)
    assert path.read_text() == '{"step": 1, "kind": "train", "loss": 1.0}\n'
    path.write_text('{"step": 1, "kind": "train"}\nnot json\n{"step": 3, "kind": "train"}\n')
    with pytest.raises(ValueError, match=rf"{path}:2: not a JSON line"):
        read_metrics(tmp_path)
    (tmp_path / "x.json").write_text('{"a": ')
    with pytest.raises(ValueError, match=rf"{tmp_path / 'x.json'}: not valid JSON"):
        read_json(tmp_path / "x.json")


def test_a_damaged_metrics_file_fails_the_resume_naming_it(store_path, tmp_path, shared_trainer):  # noqa: F811
    cfg = tiny_cfg(store_path, "train.steps=4", "train.eval_every=0", "ckpt.every=2",
                   "train.log_every=1")
    train_and_evaluate(cfg, tmp_path / "run", progress=False)
    path = tmp_path / "run" / "metrics.jsonl"
    lines = path.read_text().splitlines()
    lines[1] = lines[1][:10]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=rf"{path}:2"):
        train_and_evaluate(tiny_cfg(store_path, "train.steps=6", "train.eval_every=0",
                                    "ckpt.every=2", "train.log_every=1"), tmp_path / "run",
                           progress=False)
    time.sleep(0)
