"""Checkpoints carry checksums, verified before every restore (issue 12, item 4): one flipped
bit or a zeroed block is reported by path, training falls back to the newest intact checkpoint
(same result as an uninterrupted run), refuses when none is, and readers verify too."""
import logging

import pytest
from train_fixtures import rows, same_arrays, shared_trainer, store_path, tiny_cfg, trainer_cache  # noqa: F401

from posebert_jax.training.checkpoint import CheckpointError, RunCheckpointer, verify
from posebert_jax.training.train import load_trained, train_and_evaluate

COMMON = ["train.eval_every=0", "ckpt.every=4", "ckpt.keep=2", "train.log_every=2"]


def _biggest_state_file(folder):
    return max((p for p in (folder / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def _flip_bit(path, offset=None):
    data = bytearray(path.read_bytes())
    i = len(data) // 2 if offset is None else offset
    data[i] ^= 0x10
    path.write_bytes(bytes(data))


def _zero_block(path, n=64):
    data = bytearray(path.read_bytes())
    start = max(0, len(data) // 2 - n // 2)
    data[start:start + n] = bytes(min(n, len(data) - start))
    path.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def uninterrupted(store_path, trainer_cache, tmp_path_factory):  # noqa: F811
    mp = pytest.MonkeyPatch()
    import posebert_jax.training.train as train_mod
    mp.setattr(train_mod, "Trainer", trainer_cache)
    res = train_and_evaluate(tiny_cfg(store_path, "train.steps=12", *COMMON),
                             tmp_path_factory.mktemp("ref") / "run", progress=False)
    mp.undo()
    return res


@pytest.mark.parametrize("damage", [_flip_bit, _zero_block, lambda p: p.write_bytes(p.read_bytes()[:-1])],
                         ids=["flipped_bit", "zeroed_block", "truncated"])
def test_damaged_newest_checkpoint_falls_back_to_an_intact_one(damage, store_path, tmp_path,
                                                               uninterrupted, shared_trainer, caplog):  # noqa: F811
    wd = tmp_path / "run"
    train_and_evaluate(tiny_cfg(store_path, "train.steps=8", *COMMON), wd, progress=False)
    damaged_file = _biggest_state_file(wd / "checkpoints" / "8")
    damage(damaged_file)
    with pytest.raises(CheckpointError, match=r"checkpoints/8: damaged: state/"):
        verify(wd / "checkpoints" / "8")
    with caplog.at_level(logging.WARNING):
        res = train_and_evaluate(tiny_cfg(store_path, "train.steps=12", *COMMON), wd, progress=False)
    log = caplog.text
    assert "checkpoints/8: damaged" in log and "falling back" in log and "checkpoints/4" in log
    assert (wd / "checkpoints" / "8.damaged").is_dir()  # kept for inspection, not deleted
    assert res["steps"] == 12 and same_arrays(res["last_params"], uninterrupted["last_params"])
    assert rows(res["history"]) == rows(uninterrupted["history"])


def test_no_intact_checkpoint_is_refused_and_nothing_is_touched(store_path, tmp_path, shared_trainer):  # noqa: F811
    wd = tmp_path / "run"
    train_and_evaluate(tiny_cfg(store_path, "train.steps=4", *COMMON), wd, progress=False)
    _flip_bit(_biggest_state_file(wd / "checkpoints" / "4"))
    before = {p: p.read_bytes() for p in wd.rglob("*") if p.is_file() and p.name != "train.lock"}
    with pytest.raises(CheckpointError, match=r"no intact checkpoint.*checkpoints/4: damaged"):
        train_and_evaluate(tiny_cfg(store_path, "train.steps=8", *COMMON), wd, progress=False)
    after = {p: p.read_bytes() for p in wd.rglob("*") if p.is_file() and p.name != "train.lock"}
    assert after == before


def test_restore_and_readers_verify(store_path, tmp_path, shared_trainer):  # noqa: F811
    wd = tmp_path / "run"
    res = train_and_evaluate(tiny_cfg(store_path, "train.steps=4", "train.eval_every=2", "ckpt.every=4"),
                             wd, progress=False)
    b = res["best_step"]
    _, params, _ = load_trained(wd)  # intact: loads
    assert same_arrays(params, res["params"])
    _zero_block(_biggest_state_file(wd / "best" / str(b)))
    with pytest.raises(CheckpointError, match=rf"best/{b}: damaged"):
        load_trained(wd)
    like = res["trainer"].checkpoint_tree(res["trainer"].init_state())
    reader = RunCheckpointer(wd, read_only=True)
    with pytest.raises(CheckpointError, match=rf"best/{b}: damaged"):
        reader.restore(like, best=True)
    # The training run that names best/<b> refuses to continue with a damaged best ...
    with pytest.raises(CheckpointError, match="keep_best=False"):
        train_and_evaluate(tiny_cfg(store_path, "train.steps=6", "train.eval_every=2", "ckpt.every=4"),
                           wd, progress=False)
    # ... a flipped bit in the manifest itself is caught too.
    man = wd / "checkpoints" / "4" / "MANIFEST.json"
    text = man.read_text()
    i = text.index('"sha256": "') + len('"sha256": "')
    man.write_text(text[:i] + ("0" if text[i] != "0" else "1") + text[i + 1:])
    with pytest.raises(CheckpointError, match="checkpoints/4: damaged"):
        load_trained(wd, best=False)


def test_checkpoint_without_manifest_is_refused(store_path, tmp_path, shared_trainer):  # noqa: F811
    """Checkpoints written before checksums existed cannot be verified: refused, with why."""
    wd = tmp_path / "run"
    train_and_evaluate(tiny_cfg(store_path, "train.steps=4", *COMMON), wd, progress=False)
    (wd / "checkpoints" / "4" / "MANIFEST.json").unlink()
    with pytest.raises(CheckpointError, match="no MANIFEST.json.*cannot be verified"):
        load_trained(wd, best=False)
    with pytest.raises(CheckpointError, match="no MANIFEST.json"):
        train_and_evaluate(tiny_cfg(store_path, "train.steps=8", *COMMON), wd, progress=False)


def test_a_config_field_added_after_the_checkpoint_counts_as_its_default(tmp_path):
    """A checkpoint written before a config field existed lacks that key: it had the default
    behaviour, so it stays resumable; a key it has with another value is still a mismatch."""
    from posebert_jax.training.checkpoint import _check_compatible
    from posebert_jax.config.loading import apply_overrides, to_dict
    from posebert_jax.config.sections import Config
    now = to_dict(Config())
    old = to_dict(Config())
    del old["train"]["precision"]            # written by a version without train.precision
    _check_compatible(tmp_path, old, now)    # no error
    changed = to_dict(apply_overrides(Config(), ["train.precision='bf16'"]))
    with pytest.raises(CheckpointError, match="train.precision: checkpoint 'fp32' vs now 'bf16'"):
        _check_compatible(tmp_path, old, changed)
    old["optim"]["lr"] = 0.5
    with pytest.raises(CheckpointError, match="optim.lr"):
        _check_compatible(tmp_path, old, now)
