"""data/derived.py: the model fields derived from the store (sizes, mean pose) are filled in, and
a value set by hand that disagrees with the store is refused, naming the store and the field."""
import dataclasses
import re

import numpy as np
import pytest
from motion_fixtures import smooth_motion

from posebert_jax.config.loading import ConfigError, apply_overrides, load_config, save_config
from posebert_jax.config.presets import names as preset_names
from posebert_jax.config.sections import DERIVED_FIELDS
from posebert_jax.data.derived import resolve_model_config
from posebert_jax.data.pipeline import input_dim
from posebert_jax.data.store import MotionStore, write_store
from posebert_jax.maths.skeleton import Skeleton

# The joints of each preset's own store.
PRESET_JOINTS = {"tiny": 4, "mano": 16, "lafan": 22, "lafan_long": 22, "smpl": 24}


def _chain_store(path, num_joints: int) -> MotionStore:
    rng = np.random.default_rng(num_joints)
    skeleton = Skeleton(names=tuple(f"j{i}" for i in range(num_joints)),
                        parents=tuple(range(-1, num_joints - 1)),
                        offsets=np.tile([0.0, 0.1, 0.0], (num_joints, 1)))
    seqs = []
    for i, split in enumerate(("train", "val")):
        rot, root = smooth_motion(rng, 30, num_joints)
        seqs.append(dict(name=f"s{i}", split=split, rotmats=rot, root_translation=root))
    write_store(path, name=f"chain{num_joints}", skeleton=skeleton, fps=30.0, sequences=seqs,
                source="tests/test_derived.py", extra_manifest={"up_axis": "y"})
    return MotionStore.open(path)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("stores")
    return {j: _chain_store(root / f"j{j}", j) for j in sorted(set(PRESET_JOINTS.values()))}


def _on(name_or_cfg, store, *overrides):
    cfg = load_config(name_or_cfg) if isinstance(name_or_cfg, str) else name_or_cfg
    return apply_overrides(cfg, [f"data.store={str(store.path)!r}", *overrides])


def _store_named(store) -> str:
    return re.escape(str(store.path))


def test_every_preset_has_its_own_store_here():
    assert set(PRESET_JOINTS) == set(preset_names())


@pytest.mark.parametrize("name", sorted(PRESET_JOINTS))
def test_every_preset_resolves_on_its_own_store(name, stores):
    J = PRESET_JOINTS[name]
    cfg = _on(name, stores[J])
    m = resolve_model_config(cfg, stores[J])
    assert m.num_joints == J and m.input_dim == input_dim(cfg.data, num_joints=J)
    assert len(m.mean_pose) == 6 * J
    # the fields not derived from the store are untouched
    keep = {f.name for f in dataclasses.fields(m)} - set(DERIVED_FIELDS)
    assert all(getattr(m, f) == getattr(cfg.model, f) for f in keep)


@pytest.mark.parametrize("representation", ["rotations", "keypoints3d", "keypoints3d+2d"])
def test_the_tiny_preset_runs_on_any_store(representation, stores):
    cfg = _on("tiny", stores[22], f"data.representation={representation!r}")
    m = resolve_model_config(cfg, stores[22])
    assert m.num_joints == 22 and m.input_dim == input_dim(cfg.data, num_joints=22)


def test_the_dataclass_defaults_count_as_unset(stores):
    cfg = _on("smpl", stores[22], "config.name='custom'")  # PoseBERTConfig() sizes: 144 / 24
    m = resolve_model_config(cfg, stores[22])
    assert (m.input_dim, m.num_joints) == (132, 22)


@pytest.mark.parametrize("name", ["lafan", "tiny"])
def test_a_saved_config_reloads_on_the_same_store(name, stores, tmp_path):
    store = stores[PRESET_JOINTS[name]]
    cfg = _on(name, store)
    resolved = dataclasses.replace(cfg, model=resolve_model_config(cfg, store))
    save_config(resolved, tmp_path / "config.json")
    again = load_config(str(tmp_path / "config.json"))
    assert resolve_model_config(again, store) == resolved.model  # mean pose kept as saved
    # ... also when the config no longer carries a preset's name (a config file of one's own)
    renamed = dataclasses.replace(again, name="my_experiment")
    assert resolve_model_config(renamed, store) == resolved.model


@pytest.mark.parametrize("override, field, want", [
    ("model.num_joints=10", "num_joints", 22),
    ("model.input_dim=200", "input_dim", 132),
])
def test_a_wrong_explicit_size_is_refused(override, field, want, stores):
    cfg = _on("lafan", stores[22], override)
    got = override.split("=")[1]
    with pytest.raises(ConfigError, match=rf"^model\.{field} is derived from the store "
                                          rf"{_store_named(stores[22])}: {want} \(.*\); leave it "
                                          rf"unset, got {got}$"):
        resolve_model_config(cfg, stores[22])


def test_an_explicit_size_equal_to_the_store_is_fine(stores):
    cfg = _on("smpl", stores[22], "model.num_joints=22", "model.input_dim=132")
    m = resolve_model_config(cfg, stores[22])
    assert (m.input_dim, m.num_joints) == (132, 22)


def test_a_saved_config_of_another_store_is_refused(stores, tmp_path):
    cfg = _on("tiny", stores[4], "data.representation='keypoints3d'")  # input_dim 18, not tiny's 24
    resolved = dataclasses.replace(cfg, model=resolve_model_config(cfg, stores[4]))
    moved = _on(resolved, stores[22])
    with pytest.raises(ConfigError, match=rf"model\.input_dim is derived from the store "
                                          rf"{_store_named(stores[22])}: 72 .*got 18$"):
        resolve_model_config(moved, stores[22])


def test_a_given_mean_pose_of_the_right_size_is_kept(stores):
    mean = tuple(float(v) for v in np.tile([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], 22))
    cfg = _on("lafan", stores[22])
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, mean_pose=mean))
    assert resolve_model_config(cfg, stores[22]).mean_pose == mean
    fresh = resolve_model_config(_on("lafan", stores[22]), stores[22]).mean_pose
    assert fresh != mean and len(fresh) == 132  # None: the store's own mean pose


def test_a_mean_pose_of_the_wrong_size_names_the_store(stores):
    cfg = _on("lafan", stores[22])
    with_mean = dataclasses.replace(cfg, model=resolve_model_config(cfg, stores[22]))
    elsewhere = _on(with_mean, stores[24])  # sizes 132 / 22 are the lafan preset's: unset
    with pytest.raises(ConfigError, match=rf"^model\.mean_pose must have 6\*24 = 144 entries for "
                                          rf"the 24 joints of the store {_store_named(stores[24])}"
                                          rf" .*got 132$"):
        resolve_model_config(elsewhere, stores[24])
