"""A run interrupted at any write of a save resumes to the uninterrupted run's parameters,
metrics, best checkpoint and stop step (issue 12, item 3).

The crash is injected by monkeypatching every write point of the loop (Orbax state, JSON files,
manifest, commit rename, prune, metrics rows) to raise before it writes; a real `kill -9` of a
`posebert-jax train` subprocess is checked at the two dangerous moments as well.
"""
import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from train_fixtures import rows, same_arrays, store_path, trainer_cache  # noqa: F401

import posebert_jax.common.files as files_mod
import posebert_jax.training.checkpoint as ckpt_mod
import posebert_jax.training.train as train_mod
import posebert_jax.training.workdir as workdir_mod
from posebert_jax.config.loading import apply_overrides, load_config
from posebert_jax.training.train import load_trained, train_and_evaluate

# A noisy tiny run that early-stops with its best validation between two checkpoints: resuming
# from the checkpoint before the best with the best loss read from best/ (the old bug) stopped
# at a different step. The learning rate is the first of LRS that gives such a run (the exact
# curve depends on the model and data code, so the fixture checks rather than assumes it).
RUN = ["train.steps=30", "train.eval_every=2", "train.log_every=3", "ckpt.every=4", "ckpt.keep=2",
       "train.early_stop_patience=3"]
LRS = ("1e-1", "3e-2", "1e-2", "5e-2", "2e-2", "7e-3")

# files_mod.atomic_write: every JSON file (run.json, config.json, MANIFEST.json) via write_json;
# workdir_mod.atomic_write: the metrics.jsonl rewrite of a resume.
WRITE_POINTS = [(ckpt_mod, "_write_state"), (ckpt_mod, "_write_manifest"), (ckpt_mod, "_commit"),
                (ckpt_mod, "_remove"), (files_mod, "atomic_write"), (workdir_mod, "atomic_write"),
                (workdir_mod.MetricsLog, "write")]


class Crash(BaseException):
    """Stands for the process dying at a write point (no `except Exception` catches it)."""


def _cfg(store_path, *extra):
    return apply_overrides(load_config("tiny"), [f"data.store={store_path!r}", *RUN, *extra])


def _summary(res, workdir: Path) -> dict:
    return {"steps": res["steps"], "stopped": res["stopped"], "best_step": res["best_step"],
            "best_val_loss": res["best_val_loss"],
            "history": rows(res["history"]),
            "on_disk": (sorted(p.name for p in (workdir / "checkpoints").iterdir()),
                        sorted(p.name for p in (workdir / "best").iterdir()))}


class _Injector:
    """Records every write point's calls; raises Crash before the call that was number
    `crash_at` of the `reference` calls.

    Checkpoints are written by a background thread (`ckpt.background`) while the loop writes
    metrics rows, so the order of calls between the two threads varies from run to run; each
    thread's own order does not. A call is therefore named by its label and how many calls of
    that label came before it, which is the same in every run."""

    def __init__(self, monkeypatch, workdir: Path, crash_at=None, reference=None):
        self.workdir = Path(workdir)  # labels name files relative to it: the same in every run
        self.calls, self.lock = [], threading.Lock()
        self.target = None if crash_at is None else _occurrence(reference, crash_at)
        self.seen: dict = {}
        for owner, name in WRITE_POINTS:
            real = getattr(owner, name)
            monkeypatch.setattr(owner, name, self._wrap(name, real))

    def _wrap(self, name, real):
        def hooked(*args, **kwargs):
            paths = [a for a in args if isinstance(a, Path)]
            where = self._where(paths[-1]) if paths else ""
            label = f"{name} {where}".strip()
            with self.lock:
                self.calls.append(label)
                n = self.seen[label] = self.seen.get(label, -1) + 1
            if (label, n) == self.target:
                raise Crash(f"crash before {label} (its call {n})")
            return real(*args, **kwargs)
        return hooked


    def _where(self, path: Path) -> str:
        try:
            return path.relative_to(self.workdir).as_posix()
        except ValueError:  # outside the work dir (none of the run's writes)
            return "/".join(path.parts[-2:])


def _occurrence(calls, k):
    """(label, how many calls of that label came before call k)."""
    return calls[k], calls[:k].count(calls[k])


@pytest.fixture(scope="module")
def reference(store_path, trainer_cache, tmp_path_factory):
    """(result, summary, write calls, overrides) of the uninterrupted run."""
    mp = pytest.MonkeyPatch()
    mp.setattr(train_mod, "Trainer", trainer_cache)
    for lr in LRS:
        wd = tmp_path_factory.mktemp("ref") / "run"
        inj = _Injector(mp, wd)
        extra = [f"optim.lr={lr}"]
        res = train_and_evaluate(_cfg(store_path, *extra), wd, progress=False)
        if (res["stopped"] and res["best_step"] % 4 and res["steps"] >= 12
                and res["best_step"] < res["steps"]):
            break
    mp.undo()
    return res, _summary(res, wd), inj.calls, extra


def test_reference_run_exercises_the_early_stop_case(reference):
    res, summary, calls, _ = reference
    assert res["stopped"] and res["steps"] < 30  # early stopping decided the end
    # The best is neither the last step nor on a checkpoint step: a crash between best/ and
    # checkpoints/ is possible.
    assert res["best_step"] % 4 != 0 and res["best_step"] < res["steps"]
    assert res["steps"] >= 12  # three checkpoints: one is pruned
    assert {"_write_state", "_write_manifest", "_commit", "_remove", "atomic_write", "write"} <= \
        {c.split()[0] for c in calls}


def _index(calls, label, nth=0):
    return [i for i, c in enumerate(calls) if c.startswith(label)][nth]


def _key_crash_points(calls, best_step):
    """The dangerous moments: in the middle of the first checkpoints/ save (best/ exists), right
    after its commit, before the first prune, before the commit of the first checkpoint after the
    final best (the early-stop case), the first metrics row after a commit, the last write."""
    commits = [(i, int(c.rsplit("/", 1)[1])) for i, c in enumerate(calls)
               if c.startswith("_commit checkpoints/")]
    first = commits[0][0]
    return sorted({
        _index(calls, "_write_manifest checkpoints/"),
        first + 1,
        _index(calls, "_remove"),
        next(i for i, step in commits if step > best_step),
        next(i for i in range(first, len(calls)) if calls[i] == "write"),
        len(calls) - 1,
    })


SAMPLED = 4  # write points drawn per source tree, besides the dangerous ones


def _source_seed() -> str:
    """A hash of the package's source: the sample of write points changes with every change of
    the code (and is the same for the same code, so a failure reproduces);
    POSEBERT_CRASH_SEED overrides it."""
    if os.environ.get("POSEBERT_CRASH_SEED"):
        return os.environ["POSEBERT_CRASH_SEED"]
    root = Path(ckpt_mod.__file__).parents[1]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes())
    return h.hexdigest()[:16]


def _crash_points(calls, best_step) -> list[int]:
    """Every write in the slow suite (POSEBERT_SLOW_TESTS=1); otherwise the dangerous ones and
    SAMPLED others drawn from the source's hash."""
    if os.environ.get("POSEBERT_SLOW_TESTS"):
        return list(range(len(calls)))
    key = _key_crash_points(calls, best_step)
    others = [i for i in range(len(calls)) if i not in key]
    drawn = random.Random(_source_seed()).sample(others, min(SAMPLED, len(others)))
    return sorted(set(key) | set(drawn))


def test_the_sampled_write_points_change_with_the_source(reference, monkeypatch):
    calls, best = reference[2], reference[0]["best_step"]
    monkeypatch.delenv("POSEBERT_SLOW_TESTS", raising=False)  # the default suite's sample
    assert set(_key_crash_points(calls, best)) < set(_crash_points(calls, best))
    samples = set()
    for seed in ("a", "b", "c", "d"):
        monkeypatch.setenv("POSEBERT_CRASH_SEED", seed)
        samples.add(tuple(_crash_points(calls, best)))
    assert len(samples) > 1


@pytest.mark.parametrize("background", ["off", "on"])
def test_a_crash_at_any_write_resumes_to_the_uninterrupted_run(background, reference, store_path,
                                                              trainer_cache, tmp_path, monkeypatch):
    """Every write in the slow suite (POSEBERT_SLOW_TESTS=1); the dangerous ones and a sample
    that changes with the source otherwise (`_crash_points`). With checkpoints written in the
    background (`ckpt.background=on`, a writer thread beside the loop's metrics writes), the
    dangerous ones only, against the same uninterrupted run."""
    ref_res, ref_summary, calls, extra = reference
    monkeypatch.setattr(train_mod, "Trainer", trainer_cache)
    points = (_crash_points(calls, ref_res["best_step"]) if background == "off"
              else _key_crash_points(calls, ref_res["best_step"]))
    extra = [*extra, f"ckpt.background={background!r}"]
    for k in points:
        wd = tmp_path / f"crash{k}"
        with monkeypatch.context() as mp:
            _Injector(mp, wd, crash_at=k, reference=calls)
            with pytest.raises(Crash):
                train_and_evaluate(_cfg(store_path, *extra), wd, progress=False)
        res = train_and_evaluate(_cfg(store_path, *extra), wd, progress=False)
        where = f"crash before write {k} ({calls[k]}; POSEBERT_CRASH_SEED={_source_seed()})"
        assert _summary(res, wd) == ref_summary, where
        assert same_arrays(res["last_params"], ref_res["last_params"]), where
        assert same_arrays(res["params"], ref_res["params"]), where
        assert not list(wd.glob("*/.*")), f"{where}: leftovers {list(wd.glob('*/.*'))}"


def test_a_crash_right_after_the_first_best_save_is_resumable(store_path, trainer_cache,
                                                              reference, tmp_path, monkeypatch):
    """The reported case: killed after best/2 was written, before checkpoints/ existed."""
    monkeypatch.setattr(train_mod, "Trainer", trainer_cache)
    real_save = ckpt_mod.RunCheckpointer.save

    def save(self, step, state, *, best=False, **kw):
        if not best:
            raise Crash("killed before the first checkpoints/ save")
        return real_save(self, step, state, best=best, **kw)
    with monkeypatch.context() as mp:
        mp.setattr(ckpt_mod.RunCheckpointer, "save", save)
        with pytest.raises(Crash):
            train_and_evaluate(_cfg(store_path, *reference[3]), tmp_path / "run", progress=False)
    assert (tmp_path / "run" / "best").is_dir() and not (tmp_path / "run" / "checkpoints").exists()
    res = train_and_evaluate(_cfg(store_path, *reference[3]), tmp_path / "run", progress=False)
    assert _summary(res, tmp_path / "run") == reference[1]


# ------------------------------------------------------------------------------ real kill -9
def _wait_for(proc, cond, timeout=240.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.005)
    return False


@pytest.mark.skipif(not os.environ.get("POSEBERT_SLOW_TESTS"),
                    reason="three `posebert-jax train` subprocesses; set POSEBERT_SLOW_TESTS=1")
def test_kill_9_at_the_first_best_save_and_mid_save_resumes_exactly(store_path, reference, tmp_path):
    wd = tmp_path / "run"
    cmd = [sys.executable, "-m", "posebert_jax.cli", "train", "--config", "tiny", "--workdir",
           str(wd), "--no-progress", "--set", f"data.store={store_path!r}", *RUN, *reference[3]]
    # Same XLA settings as this process (conftest): identical compiled maths, identical bits.
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_DISABLE_MOST_OPTIMIZATIONS": "1"}
    moments = [  # best/ written, no checkpoint yet; then in the middle of a later save
        lambda: (wd / "best").is_dir() and any((wd / "best").iterdir())
        and not (wd / "checkpoints").exists(),
        lambda: (wd / "checkpoints").is_dir() and any(p.name.endswith(".partial")
                                                      for p in (wd / "checkpoints").iterdir())
        and len(list((wd / "checkpoints").iterdir())) >= 2,
    ]
    for moment in moments:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        hit = _wait_for(proc, moment)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert hit, proc.stdout.read().decode()[-2000:]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    ref_res, ref_summary, _, _ = reference
    logged = [json.loads(x) for x in (wd / "metrics.jsonl").read_text().splitlines()]
    assert rows(logged) == ref_summary["history"]
    _, last, _ = load_trained(wd, best=False)
    _, best, _ = load_trained(wd)
    assert same_arrays(last, ref_res["last_params"]) and same_arrays(best, ref_res["params"])
