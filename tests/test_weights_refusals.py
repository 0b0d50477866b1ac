"""Crafted weights files are refused as an ExportError naming the file and the field: config
fields a loader reads (input, window, skeleton), damaged .safetensors headers, an official
state dict whose sizes cannot be read."""
import json
import struct

import numpy as np
import pytest
from export_fixtures import perturbed_model

from posebert_jax.config.presets import model_preset
from posebert_jax.inference import weights as wt


@pytest.fixture(scope="module")
def export():
    model = perturbed_model(model_preset("tiny"))
    return wt.make_export(model, window=16, representation="rotations")


def _crafted(path, arrays, config):
    np.savez(path, config_json=np.array(json.dumps(config)), **arrays)
    return path


@pytest.mark.parametrize("change,field", [
    (lambda c: c.pop("input"), "'input'"),
    (lambda c: c.__setitem__("input", ["rotations"]), "'input'"),
    (lambda c: c["input"].__setitem__("representation", "quaternions"), "input.representation"),
    (lambda c: c.__setitem__("skeleton", ["Hips"]), "'skeleton'"),
    (lambda c: c.__setitem__("skeleton", {"names": ["a"]}), "'skeleton'"),
    (lambda c: c.__setitem__("window", 10_000), "'window'"),
    (lambda c: c.__setitem__("window", "16"), "'window'"),
])
def test_config_fields_a_loader_reads_are_checked(export, tmp_path, change, field):
    arrays, config = export
    config = json.loads(json.dumps(config))
    change(config)
    path = _crafted(tmp_path / "w.npz", arrays, config)
    with pytest.raises(wt.ExportError) as e:
        wt.load_export(path)
    assert str(path) in str(e.value) and field in str(e.value), e.value


def test_a_window_beyond_max_len_names_the_file_and_both_sizes(export, tmp_path):
    arrays, config = export
    config = dict(config, window=65)
    path = _crafted(tmp_path / "w.npz", arrays, config)
    with pytest.raises(wt.ExportError, match=r"'window' is 65.*max_len = 64") as e:
        wt.read_export(path)
    assert str(path) in str(e.value)


def _safetensors(header) -> bytes:
    text = json.dumps(header).encode()
    return struct.pack("<Q", len(text)) + text


@pytest.mark.parametrize("content,needle", [
    (b"abc", "shorter than the 8-byte"),
    (_safetensors(["not", "a", "dict"]), "header is a JSON list"),
    (struct.pack("<Q", 10 ** 9) + b"{}", "runs past the end"),
    (_safetensors({"embed/kernel": {"dtype": "F32", "shape": [2]}}), "'embed/kernel'"),
    (_safetensors({"__metadata__": ["x"]}), "__metadata__"),
])
def test_damaged_safetensors_are_an_export_error_naming_the_file(tmp_path, content, needle):
    path = tmp_path / "w.safetensors"
    path.write_bytes(content)
    with pytest.raises(wt.ExportError) as e:
        wt.read_export(path)
    assert str(path) in str(e.value) and needle in str(e.value), e.value


def test_an_official_state_dict_with_a_1d_embedding_names_the_file_and_the_key(tmp_path):
    torch = pytest.importorskip("torch", reason="torch is the optional `official` extra")
    from posebert_jax.inference import official
    path = tmp_path / "bad.pt"
    torch.save({"model_state_dict": {"emb.weight": torch.zeros(5), "emb.bias": torch.zeros(5)}},
               path)
    with pytest.raises(wt.ExportError) as e:
        official.import_official(path, tmp_path / "w.npz")
    assert str(path) in str(e.value) and "'emb.weight'" in str(e.value), e.value
    assert not (tmp_path / "w.npz").exists()
