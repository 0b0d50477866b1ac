"""Tests for posebert_jax.data.store: round trip, memory mapping, atomic rewrite, corruption errors."""
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posebert_jax.data import store as store_mod
from posebert_jax.maths.skeleton import Skeleton
from posebert_jax.data.store import MotionStore, StoreError, write_store

# a 4-joint chain with a branch: 0 root, 1 <- 0, 2 <- 1, 3 <- 0
SKEL = Skeleton(("root", "a", "b", "c"), (-1, 0, 1, 0),
                np.array([[0.0, 1.0, 0.0], [0.0, 0.5, 0.0], [0.3, 0.0, 0.0], [0.0, -0.2, 0.1]]))


def _seq(name, split, n, seed, **extra):
    rng = np.random.default_rng(seed)
    R = Rotation.random(n * 4, random_state=seed).as_matrix().reshape(n, 4, 3, 3).astype(np.float32)
    t = rng.normal(size=(n, 3)).astype(np.float32)
    return dict(name=name, split=split, rotmats=R, root_translation=t, **extra)


def _ref_positions(R, t):
    """Independent FK by hand for SKEL, one joint at a time (float64)."""
    R = R.astype(np.float64)
    o = SKEL.offsets
    g0 = R[:, 0]
    p0 = o[0] + t
    g1 = g0 @ R[:, 1]
    p1 = p0 + np.einsum("nij,j->ni", g0, o[1])
    p2 = p1 + np.einsum("nij,j->ni", g1, o[2])
    p3 = p0 + np.einsum("nij,j->ni", g0, o[3])
    return np.stack([p0, p1, p2, p3], axis=1)


def _write(path, seqs=None, **kw):
    seqs = seqs if seqs is not None else [_seq("s0", "train", 7, 0, clip="x.bvh"),
                                          _seq("s1", "test", 5, 1, clip="y.bvh"),
                                          _seq("s2", "train", 3, 2, clip="y.bvh")]
    return write_store(path, name="toy", skeleton=SKEL, fps=30, sequences=seqs, source="test",
                       extra_manifest=kw.get("extra", {"note": "hi"})), seqs


def test_round_trip_memmap(tmp_path):
    path, seqs = _write(tmp_path / "st")
    st = MotionStore.open(path)
    assert st.name == "toy" and st.fps == 30.0 and st.num_frames == 15 and len(st) == 3
    assert st.skeleton == SKEL
    assert isinstance(st.rotations, np.memmap) and isinstance(st.positions, np.memmap)
    assert st.rotations.dtype == np.float32 and st.rotations.shape == (15, 4, 6)
    m = st.manifest
    assert m["format_version"] == 1 and m["num_sequences"] == 3 and m["num_joints"] == 4
    assert m["splits"] == {"train": {"num_sequences": 2, "num_frames": 10},
                           "test": {"num_sequences": 1, "num_frames": 5}}
    assert m["note"] == "hi" and m["rotation_format"] == "sixd" and m["units"] == "m"
    for i, s in enumerate(seqs):
        info = st.sequences[i]
        assert (info.name, info.split, info.length) == (s["name"], s["split"], len(s["rotmats"]))
        assert info.clip == s["clip"]
        R = s["rotmats"]
        # 6D layout: first two columns, row-major, as in the contract
        np.testing.assert_array_equal(st.sequence_rotations(i),
                                      np.stack([R[..., :, 0], R[..., :, 1]], -1).reshape(-1, 4, 6))
        np.testing.assert_allclose(st.sequence_rotmats(i), R, atol=1e-5)
        np.testing.assert_array_equal(st.sequence_root_translation(i), s["root_translation"])
        np.testing.assert_allclose(st.sequence_positions(i),
                                   _ref_positions(R, s["root_translation"]), atol=1e-5)
    assert st.split_sequences("train") == [0, 2]
    assert st.split_sequences("train", exclude_clips=["y.bvh"]) == [0]
    assert st.split_sequences("train", clips=["y.bvh"]) == [2]
    with pytest.raises(StoreError, match="no split 'val'"):
        st.split_sequences("val")


def test_pickles_by_path(tmp_path):
    import pickle
    path, _ = _write(tmp_path / "st")
    st = MotionStore.open(path)
    blob = pickle.dumps(st)
    assert len(blob) < 500  # the path, not the arrays
    st2 = pickle.loads(blob)
    np.testing.assert_array_equal(st2.positions, st.positions)
    assert st2.sequences == st.sequences


def test_streams_a_generator_and_long_sequences(tmp_path, monkeypatch):
    monkeypatch.setattr(store_mod, "_FK_CHUNK", 4)  # several FK chunks, the last one short
    seqs = [_seq("long", "train", 11, 3)]
    path = write_store(tmp_path / "g", name="g", skeleton=SKEL, fps=10,
                       sequences=(s for s in seqs), source="gen")
    st = MotionStore.open(path)
    np.testing.assert_allclose(st.positions, _ref_positions(seqs[0]["rotmats"],
                                                            seqs[0]["root_translation"]), atol=1e-5)


def test_failed_rewrite_keeps_old_store(tmp_path):
    path, seqs = _write(tmp_path / "st")

    def broken():
        yield _seq("n0", "train", 4, 9)
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        write_store(path, name="new", skeleton=SKEL, fps=30, sequences=broken(), source="x")
    st = MotionStore.open(path)
    assert st.name == "toy" and st.num_frames == 15
    assert sorted(p.name for p in tmp_path.iterdir()) == ["st"]  # no temp folder left behind


def test_failed_swap_restores_old_store(tmp_path, monkeypatch):
    path, _ = _write(tmp_path / "st")
    real = store_mod.os.replace
    calls = []

    def flaky(src, dst):
        if not Path(src).is_dir():  # a file's atomic write inside the new store
            return real(src, dst)
        calls.append((src, dst))
        if len(calls) == 2:  # old moved aside, then renaming the new one in fails
            raise OSError("rename failed")
        return real(src, dst)

    monkeypatch.setattr(store_mod.os, "replace", flaky)
    with pytest.raises(OSError, match="rename failed"):
        write_store(path, name="new", skeleton=SKEL, fps=30,
                    sequences=[_seq("n0", "train", 4, 9)], source="x")
    monkeypatch.setattr(store_mod.os, "replace", real)
    assert MotionStore.open(path).name == "toy"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["st"]


def test_successful_rewrite_replaces(tmp_path):
    path, _ = _write(tmp_path / "st")
    write_store(path, name="new", skeleton=SKEL, fps=15, sequences=[_seq("n0", "val", 4, 9)],
                source="x")
    st = MotionStore.open(path)
    assert (st.name, st.fps, st.num_frames, st.splits) == ("new", 15.0, 4, ("val",))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["st"]


def test_refuses_to_replace_unrelated_folder(tmp_path):
    d = tmp_path / "home"
    d.mkdir()
    (d / "precious.txt").write_text("x")
    with pytest.raises(StoreError, match="not a store"):
        _write(d)
    assert (d / "precious.txt").exists()


@pytest.mark.parametrize("bad,match", [
    (dict(rotmats=np.zeros((3, 5, 3, 3))), "expected"),
    (dict(root_translation=np.zeros((2, 3))), "root_translation shape"),
    (dict(root_translation=np.full((3, 3), np.nan)), "NaN"),
    (dict(split=""), "split"),
])
def test_bad_sequences(tmp_path, bad, match):
    s = {**_seq("bad", "train", 3, 0), **bad}
    with pytest.raises(ValueError, match=match) as e:
        write_store(tmp_path / "st", name="t", skeleton=SKEL, fps=30, sequences=[s], source="x")
    assert "'bad'" in str(e.value)
    assert not (tmp_path / "st").exists()


def test_duplicate_names_and_units(tmp_path):
    with pytest.raises(ValueError, match="duplicate"):
        _write(tmp_path / "a", [_seq("s", "train", 2, 0), _seq("s", "train", 2, 1)])
    with pytest.raises(ValueError, match="metres"):
        write_store(tmp_path / "b", name="t", skeleton=SKEL.scaled(100, "cm"), fps=30,
                    sequences=[_seq("s", "train", 2, 0)], source="x")
    with pytest.raises(ValueError, match="fps"):
        write_store(tmp_path / "c", name="t", skeleton=SKEL, fps=0,
                    sequences=[_seq("s", "train", 2, 0)], source="x")


def _corrupt_cases():
    def manifest_garbage(p):
        (p / "manifest.json").write_text("{not json")

    def manifest_version(p):
        m = json.loads((p / "manifest.json").read_text())
        m["format_version"] = 99
        (p / "manifest.json").write_text(json.dumps(m))

    def frames_mismatch(p):
        m = json.loads((p / "manifest.json").read_text())
        m["num_frames"] = 16
        (p / "manifest.json").write_text(json.dumps(m))

    def missing_array(p):
        (p / "positions.npy").unlink()

    def truncated_array(p):
        b = (p / "rotations.npy").read_bytes()
        (p / "rotations.npy").write_bytes(b[: len(b) // 2])

    def missing_skeleton(p):
        (p / "skeleton.json").unlink()

    def bad_sequences(p):
        (p / "sequences.json").write_text(json.dumps([{"name": "x"}]))

    def seq_out_of_range(p):
        s = json.loads((p / "sequences.json").read_text())
        s[0]["length"] = 100
        (p / "sequences.json").write_text(json.dumps(s))

    return [(manifest_garbage, "manifest.json.*corrupted"), (manifest_version, "format_version 99"),
            (frames_mismatch, "inconsistent"), (missing_array, "positions.npy.*missing"),
            (truncated_array, "rotations.npy"), (missing_skeleton, "skeleton.json.*missing"),
            (bad_sequences, "sequences.json"), (seq_out_of_range, "outside")]


@pytest.mark.parametrize("corrupt,match", _corrupt_cases(), ids=lambda x: getattr(x, "__name__", ""))
def test_store_errors(tmp_path, corrupt, match):
    path, _ = _write(tmp_path / "st")
    corrupt(path)
    with pytest.raises(StoreError, match=match) as e:
        MotionStore.open(path)
    assert str(path) in str(e.value)


def test_open_missing_folder(tmp_path):
    with pytest.raises(StoreError, match="no such store"):
        MotionStore.open(tmp_path / "nope")
