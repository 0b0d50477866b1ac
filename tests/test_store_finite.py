"""data/store_reader.py MotionStore.check_finite, called by data/derived.py when a store is
opened for training: a NaN or inf in a split names the store, the split, the sequence and the
first bad frame (not "SVD did not converge" or a non-finite mean pose)."""
import numpy as np
import pytest
from test_derived import _chain_store

from posebert_jax.config.loading import apply_overrides, load_config
from posebert_jax.data.derived import resolve_model_config
from posebert_jax.data.store import MotionStore
from posebert_jax.data.store_reader import StoreError


def _poison(store, array: str, seq: int, frame: int, value=np.nan):
    """Writes `value` into one entry of `frame` of sequence `seq`, as a damaged file would hold."""
    a = np.load(store.path / f"{array}.npy", mmap_mode="r+")
    a[store.sequences[seq].start + frame].flat[1] = value
    a.flush()
    del a
    return MotionStore.open(store.path)


def _cfg(store):
    return apply_overrides(load_config("tiny"), [f"data.store={str(store.path)!r}"])


@pytest.mark.parametrize("array,seq,frame,value", [("rotations", 0, 7, np.nan),
                                                   ("rotations", 1, 0, np.inf),
                                                   ("root_translation", 1, 29, np.nan),
                                                   ("positions", 0, 12, -np.inf)])
def test_training_on_a_store_with_a_bad_frame_names_where(tmp_path, array, seq, frame, value):
    store = _poison(_chain_store(tmp_path / "s", 4), array, seq, frame, value)
    s = store.sequences[seq]
    with pytest.raises(StoreError) as e:
        resolve_model_config(_cfg(store), store)
    msg = str(e.value)
    assert str(store.path) in msg and f"split {s.split!r}" in msg
    assert f"sequence {s.name!r}" in msg and f"{array}.npy" in msg
    assert f"at frame {frame} of the sequence" in msg


def test_first_bad_frame_is_named_when_several(tmp_path):
    store = _chain_store(tmp_path / "s", 4)
    _poison(store, "rotations", 0, 20)
    store = _poison(store, "rotations", 0, 5)
    with pytest.raises(StoreError, match="at frame 5 of"):
        store.check_finite(chunk=4)


def test_a_split_not_read_for_training_is_not_checked(tmp_path):
    store = _poison(_chain_store(tmp_path / "s", 4), "rotations", 1, 3)  # sequence 1 is "val"
    store.check_finite(["train"])
    with pytest.raises(StoreError, match="split 'val'"):
        store.check_finite(["val"])


def test_a_clean_store_passes_and_resolves(tmp_path):
    store = _chain_store(tmp_path / "s", 4)
    store.check_finite()
    assert np.isfinite(resolve_model_config(_cfg(store), store).mean_pose).all()
