"""sweeps/: what a sweep does when things go wrong around it: a get_sweep() that raises, a damaged
sweep_result.json, a sweep killed with -9 (its points end with it), a work dir another live
process holds (waited for, then adopted), two sweeps on one study, a killed Optuna search (its
RUNNING trial settled on the next run) and a torn Optuna journal.

The point processes here are small stand-ins for the worker (`point_command` patched): they
exercise the sweep's process handling without training a model."""
import importlib
import json
import os
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from posebert_jax import sweeps
from posebert_jax.sweeps import processes, runner
from posebert_jax.sweeps.results import RESULT_FILE
from posebert_jax.training.workdir import WorkdirLock

# A stand-in worker: writes a sweep result for its work dir (argv[1]) and exits 0.
FAKE_WORKER = textwrap.dedent("""
    import json, sys, pathlib
    wd = pathlib.Path(sys.argv[1])
    (wd / "sweep_result.json").write_text(json.dumps({"name": wd.name, "best_val_loss": 0.5,
                                                       "scores": {}}))
""")


def _study(tmp_path, body="def get_sweep():\n    return [{'model.depth': 1}, {'model.depth': 2}]\n"):
    f = tmp_path / "s.py"
    f.write_text("BASE = 'tiny'\nFIXED = {'data.store': 'nosuch'}\n" + body)
    return sweeps.load_study(f)


@pytest.fixture
def fake_worker(monkeypatch):
    monkeypatch.setattr(runner, "point_command",
                        lambda config, workdir, point, overrides, **kw:
                        [sys.executable, "-c", FAKE_WORKER, str(workdir)])


def _wait_for(cond, what: str, limit_s: float = 120.0):
    """Polls `cond` until true; fails (naming `what`) only if it never becomes true."""
    end = time.monotonic() + limit_s
    while not cond():
        if time.monotonic() > end:
            pytest.fail(f"never happened: {what}")
        time.sleep(0.05)


# ------------------------------------------------------------------------------- studies
def test_a_get_sweep_that_raises_is_a_study_error_naming_file_and_line(tmp_path):
    f = tmp_path / "s.py"
    f.write_text("BASE = 'tiny'\n\ndef get_sweep():\n    return [1 / 0]\n")
    with pytest.raises(sweeps.StudyError, match=rf"{f}:4: get_sweep\(\) failed "
                                                r"\(ZeroDivisionError"):
        sweeps.load_study(f)


# ---------------------------------------------------------------------- damaged results
@pytest.mark.parametrize("text", ['{"name": "x", "best_val', "[1, 2]", "\xff\xfe"])
def test_a_damaged_result_is_named_set_aside_and_its_point_runs_again(tmp_path, fake_worker,
                                                                      capsys, text):
    study = _study(tmp_path)
    out = tmp_path / "out"
    a, b = (out / sweeps.point_name(p) for p in study.points)
    a.mkdir(parents=True)
    b.mkdir(parents=True)
    (a / RESULT_FILE).write_text(text, errors="surrogateescape")
    (b / RESULT_FILE).write_text(json.dumps({"best_val_loss": 1.0, "scores": {}}))
    row = sweeps.collect_results(study, out)[0]
    assert row["status"].startswith(f"damaged result ({a / RESULT_FILE}")
    st = {s.name: s.status for s in sweeps.run_study(study, out, progress=False)}
    assert st == {a.name: "done", b.name: "skipped"}
    assert f"{a / RESULT_FILE}: " in capsys.readouterr().err
    assert (a / (RESULT_FILE + ".damaged")).read_text(errors="surrogateescape") == text  # kept
    assert json.loads((a / RESULT_FILE).read_text())["name"] == a.name


# ------------------------------------------------------------------- the sweep's children
SWEEP_THAT_STARTS_A_CHILD = textwrap.dedent("""
    import sys, time
    from posebert_jax.sweeps.processes import start_child
    child = ("import os, sys, time; from posebert_jax.sweeps.processes import die_with_parent; "
             "die_with_parent(); open(sys.argv[1], 'w').write(str(os.getpid())); time.sleep(600)")
    start_child([sys.executable, "-c", child, sys.argv[1]], None)
    time.sleep(600)
""")


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] == "Z"  # a zombie has ended
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_point_ends_when_its_sweep_is_killed_with_minus_9(tmp_path):
    pid_file = tmp_path / "child.pid"
    sweep = subprocess.Popen([sys.executable, "-c", SWEEP_THAT_STARTS_A_CHILD, str(pid_file)])
    try:
        _wait_for(lambda: pid_file.exists() and pid_file.read_text(), "the child started")
        child = int(pid_file.read_text())
        assert os.getpgid(child) == child  # its own process group
        assert not _gone(child)
        sweep.kill()
        sweep.wait()
        _wait_for(lambda: _gone(child), "the child ended with its sweep")
    finally:
        if sweep.poll() is None:
            sweep.kill()


def test_a_busy_work_dir_is_waited_for_then_adopted_when_its_holder_finished_it(
        tmp_path, fake_worker, monkeypatch):
    """A second sweep (or an orphan of a killed one) holds a point: this sweep waits, then counts
    the point finished by it, and exits with the other points done: no FAILED WorkdirBusy."""
    study = _study(tmp_path)
    out = tmp_path / "out"
    held = out / sweeps.point_name(study.points[0])
    held.mkdir(parents=True)
    lock = WorkdirLock(held).acquire()
    waiting = threading.Event()
    said = []
    monkeypatch.setattr(runner, "_say", lambda text: (said.append(text), waiting.set()))
    monkeypatch.setattr(processes, "POLL_S", 0.05)
    result = {}
    t = threading.Thread(target=lambda: result.update(
        st=sweeps.run_study(study, out, jobs=2, progress=False)))
    t.start()
    assert waiting.wait(120)
    assert str(os.getpid()) in said[0] and held.name in said[0]
    (held / RESULT_FILE).write_text(json.dumps({"best_val_loss": 2.0, "scores": {}}))
    lock.release()
    t.join(120)
    st = {s.name: s for s in result["st"]}
    assert st[held.name].status == "skipped" and "finished by pid" in st[held.name].error
    assert st[sweeps.point_name(study.points[1])].status == "done"
    assert json.loads((held / RESULT_FILE).read_text())["best_val_loss"] == 2.0  # not rerun


def test_a_busy_work_dir_left_unfinished_is_run_once_free(tmp_path, fake_worker, monkeypatch):
    study = _study(tmp_path)
    out = tmp_path / "out"
    held = out / sweeps.point_name(study.points[0])
    held.mkdir(parents=True)
    lock = WorkdirLock(held).acquire()
    waiting = threading.Event()
    monkeypatch.setattr(runner, "_say", lambda text: waiting.set())
    monkeypatch.setattr(processes, "POLL_S", 0.05)
    result = {}
    t = threading.Thread(target=lambda: result.update(st=sweeps.run_study(study, out,
                                                                          progress=False)))
    t.start()
    assert waiting.wait(120)
    lock.release()  # its holder died before finishing
    t.join(120)
    assert [s.status for s in result["st"]] == ["done", "done"]


def test_two_sweeps_of_one_study_both_exit_0_when_every_point_finished(tmp_path, monkeypatch):
    """The second sweep sees the points the first finished (cli exit status)."""
    from posebert_jax.cli import main
    study = _study(tmp_path)
    out = tmp_path / "out"
    for p in study.points:
        (out / sweeps.point_name(p)).mkdir(parents=True)
        (out / sweeps.point_name(p) / RESULT_FILE).write_text(
            json.dumps({"best_val_loss": 1.0, "steps": 6, "scores": {}}))
    assert main(["sweep", str(study.path), "--out", str(out), "--no-progress"]) == 0


def test_the_worker_says_busy_with_its_own_exit_status(tmp_path):
    """A worker whose work dir is held exits BUSY_EXIT (the sweep waits and retries), not 1."""
    from motion_fixtures import write_tiny_store

    from posebert_jax.sweeps import worker
    store = write_tiny_store(tmp_path / "store")
    wd = tmp_path / "wd"
    wd.mkdir()
    lock = WorkdirLock(wd).acquire()
    try:
        rc = worker.main(["point", "--config", "tiny", "--workdir", str(wd), "--set",
                          f"data.store={store!r}", "train.steps=2"])
    finally:
        lock.release()
    assert rc == processes.BUSY_EXIT


def test_workdir_holder_names_the_live_holder_only(tmp_path):
    assert processes.workdir_holder(tmp_path) is None  # no lock file: free, nothing created
    assert not (tmp_path / "train.lock").exists()
    lock = WorkdirLock(tmp_path).acquire()
    assert f"pid {os.getpid()}" in processes.workdir_holder(tmp_path)
    lock.release()
    assert processes.workdir_holder(tmp_path) is None


# ------------------------------------------------------------------------------ Optuna
def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_killed_searchs_running_trials_are_settled_on_the_next_run(tmp_path):
    optuna = pytest.importorskip("optuna")
    import socket
    search = importlib.import_module("posebert_jax.sweeps.search")
    study = _study(tmp_path, "SEARCH = {'optim.lr': ('log', 1e-4, 1e-2)}\n")
    journal = tmp_path / "j.journal"
    ost = optuna.create_study(study_name=study.name, storage=search.make_storage(str(journal)))
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        searches = {"dead": _dead_pid(), "alive": alive.pid}
        for name, pid in (("finished", "dead"), ("unfinished", "dead"), ("live", "alive")):
            t = ost.ask()
            t.suggest_float("optim.lr", 1e-4, 1e-2, log=True)
            wd = tmp_path / "out" / name
            wd.mkdir(parents=True)
            t.set_user_attr("workdir", str(wd))
            t.set_user_attr("worker", {"host": socket.gethostname(), "pid": searches[pid]})
        (tmp_path / "out" / "finished" / RESULT_FILE).write_text(
            json.dumps({"best_val_loss": 0.25}))
        # the next search run on this host opens the same study
        said = search.adopt_orphans(optuna.load_study(
            study_name=study.name, storage=search.make_storage(str(journal))), study)
    finally:
        alive.kill()
        alive.wait()
    trials = optuna.load_study(study_name=study.name,
                               storage=search.make_storage(str(journal))).trials
    S = optuna.trial.TrialState
    assert trials[0].state == S.COMPLETE and trials[0].value == 0.25
    assert trials[1].state == S.FAIL
    assert trials[2].state == S.RUNNING  # its search is alive: left alone
    (retry,) = [t for t in trials if t.state == S.WAITING]
    assert retry.user_attrs["retry_of"] == 1 and retry.system_attrs["fixed_params"] == trials[1].params
    assert len(said) == 2


def test_a_torn_journal_is_cut_to_its_last_whole_record_and_kept(tmp_path, capsys):
    optuna = pytest.importorskip("optuna")
    search = importlib.import_module("posebert_jax.sweeps.search")
    journal = tmp_path / "j.journal"
    ost = optuna.create_study(study_name="s", storage=search.make_storage(str(journal)))
    ost.add_trial(optuna.trial.create_trial(value=1.0))
    whole = journal.read_bytes()
    torn = whole + b'{"op_code": 4, "worker_id": "x", "study_id": 0, "da'
    journal.write_bytes(torn)
    storage = search.make_storage(str(journal))
    assert (tmp_path / "j.journal.torn").read_bytes() == torn
    assert journal.read_bytes() == whole
    assert "j.journal: its last line was torn" in capsys.readouterr().err
    again = optuna.load_study(study_name="s", storage=storage)
    again.add_trial(optuna.trial.create_trial(value=2.0))
    reread = optuna.load_study(study_name="s", storage=search.make_storage(str(journal)))
    assert [t.value for t in reread.trials] == [1.0, 2.0]
    assert search.repair_journal(journal) is None  # a whole journal is left alone
