"""Work-dir files (issue 12, item 5): one `train` per work dir (a lock naming its holder, taken
over when the holder died), metrics.jsonl without duplicate rows, atomic rewrites, and JSON
errors that name their file; no write through a link (issue 19); the timing of train rows."""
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
from posebert_jax.training.workdir import (LinkedRunFile, MetricsLog, WorkdirBusy, WorkdirLock,
                                           read_metrics, truncate_metrics)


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


# ------------------------------------------------------------------- links (issue 19, 1 and 2)
def test_a_linked_lock_is_refused_and_the_file_it_points_to_is_untouched(store_path, tmp_path,
                                                                           shared_trainer):  # noqa: F811
    victim = tmp_path / "victim.txt"
    victim.write_text("precious\n")
    wd = tmp_path / "wd"
    wd.mkdir()
    (wd / "train.lock").symlink_to(victim)
    with pytest.raises(LinkedRunFile, match=rf"{wd / 'train.lock'}: a symbolic link"):
        WorkdirLock(wd).acquire()
    with pytest.raises(LinkedRunFile, match=rf"{wd / 'train.lock'}"):
        train_and_evaluate(tiny_cfg(store_path, "train.steps=2"), wd, progress=False)
    assert victim.read_text() == "precious\n"
    assert sorted(p.name for p in wd.iterdir()) == ["train.lock"]  # nothing written
    (wd / "train.lock").unlink()
    (wd / "train.lock").symlink_to(tmp_path / "absent")  # a dangling link creates nothing
    with pytest.raises(LinkedRunFile):
        WorkdirLock(wd).acquire()
    assert not (tmp_path / "absent").exists()
    (wd / "train.lock").unlink()
    os.link(victim, wd / "train.lock")  # a hard link is another file's name too
    with pytest.raises(LinkedRunFile, match="hard link"):
        WorkdirLock(wd).acquire()
    assert victim.read_text() == "precious\n"
    (wd / "train.lock").unlink()
    os.mkfifo(wd / "train.lock")
    with pytest.raises(LinkedRunFile, match="not a regular file"):
        WorkdirLock(wd).acquire()


def test_a_linked_metrics_file_is_never_appended_to(tmp_path):
    victim = tmp_path / "victim.jsonl"
    victim.write_text("")
    (tmp_path / "metrics.jsonl").symlink_to(victim)
    with pytest.raises(LinkedRunFile, match="metrics.jsonl"):
        MetricsLog(tmp_path)
    assert victim.read_text() == ""


def _tree_bytes(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not p.is_symlink()}


def test_training_in_a_cp_rs_copy_never_writes_the_original(store_path, tmp_path, shared_trainer):  # noqa: F811
    cfg = ["train.eval_every=2", "ckpt.every=2", "train.log_every=1", "ckpt.keep=1"]
    a, b = tmp_path / "a", tmp_path / "b"
    train_and_evaluate(tiny_cfg(store_path, "train.steps=4", *cfg), a, progress=False)
    before = _tree_bytes(a)
    subprocess.run(["cp", "-rs", str(a.absolute()), str(b.absolute())], check=True)
    assert (b / "metrics.jsonl").is_symlink() and (b / "checkpoints" / "4" / "run.json").is_symlink()
    with pytest.raises(LinkedRunFile) as e:
        train_and_evaluate(tiny_cfg(store_path, "train.steps=8", *cfg), b, progress=False)
    assert f"{b / 'train.lock'}, {b / 'metrics.jsonl'}: are a symbolic link" in str(e.value)
    assert _tree_bytes(a) == before
    # Copies of the two appended files: the run trains on, the original stays as it was
    # (its linked checkpoint files are read, pruned as links, never written).
    for name in ("train.lock", "metrics.jsonl"):
        data = (b / name).read_bytes()
        (b / name).unlink()
        (b / name).write_bytes(data)
    res = train_and_evaluate(tiny_cfg(store_path, "train.steps=8", *cfg), b, progress=False)
    assert res["steps"] == 8 and _tree_bytes(a) == before
    assert not (b / "config.json").is_symlink() and [r["step"] for r in read_metrics(b)
                                                     if r["kind"] == "train"] == list(range(1, 9))
    assert not any(p.is_symlink() for p in (b / "checkpoints").rglob("*"))  # its own, newer ones
    # A linked checkpoints/ folder (new saves would land in the original's) is refused.
    c = tmp_path / "c"
    c.mkdir()
    (c / "checkpoints").symlink_to(a / "checkpoints")
    with pytest.raises(LinkedRunFile, match=rf"{c / 'checkpoints'}: is a symbolic link"):
        train_and_evaluate(tiny_cfg(store_path, "train.steps=8", *cfg), c, progress=False)
    assert _tree_bytes(a) == before


def test_train_rows_report_where_the_time_goes(store_path, tmp_path, shared_trainer,  # noqa: F811
                                               monkeypatch):
    """loop_ms covers the whole loop (here a data source that sleeps 50 ms a batch), step_ms the
    step alone on a ready batch; loop_over_step is their ratio."""
    import time as time_mod

    import posebert_jax.training.train as train_mod
    real = train_mod.data_lib.make_train_dataset

    class Slow:
        def __init__(self, ds):
            self.it = iter(ds)

        def __iter__(self):
            return self

        def __next__(self):
            time_mod.sleep(0.05)
            return next(self.it)

        def get_state(self):
            return self.it.get_state()

        def set_state(self, s):
            self.it.set_state(s)

    def slow_train_stream(cfg, store, *a, **k):
        ds = real(cfg, store, *a, **k)
        if a:  # the validation batches (a split named): not the training stream
            return ds
        return type("SlowStream", (), {"__iter__": lambda self: Slow(ds)})()
    monkeypatch.setattr(train_mod.data_lib, "make_train_dataset", slow_train_stream)
    train_and_evaluate(tiny_cfg(store_path, "train.steps=6", "train.eval_every=0",
                                "train.log_every=3", "data.feed='host'"),  # the stream slowed
                       tmp_path / "run", progress=False)
    train_rows = [r for r in read_metrics(tmp_path / "run") if r["kind"] == "train"]
    assert [r["step"] for r in train_rows] == [3, 6]
    for r in train_rows:
        assert r["loop_ms"] == pytest.approx(1000 / r["steps_per_s"], rel=1e-9)
        assert r["loop_over_step"] == pytest.approx(r["loop_ms"] / r["step_ms"], rel=1e-9)
        assert r["loop_ms"] >= 50.0 and 0 < r["step_ms"]
    assert train_rows[1]["step_ms"] < train_rows[1]["loop_ms"] - 40  # the data is not the step
