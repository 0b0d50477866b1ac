"""ONNX: the jax2onnx graph of the inference forward in onnxruntime against the JAX model, with
dynamic batch and window length."""
import numpy as np
import pytest
from export_fixtures import jit_forward, perturbed_model, random_inputs

from posebert_jax.inference import export as ex
from posebert_jax.config.presets import model_preset

pytest.importorskip("jax2onnx", reason="jax2onnx is the optional `onnx` extra")
pytest.importorskip("onnxruntime", reason="onnxruntime is the optional `onnx` extra")
from posebert_jax.inference import onnx_export as ox  # noqa: E402

TOL = 1e-4


def _check(model, path, shapes):
    sess = ox.onnx_session(path)
    ref_fn = jit_forward(model)
    for i, (B, T) in enumerate(shapes):
        x, mask = random_inputs(model.cfg, B, T, seed=i)
        x = np.nan_to_num(x)                 # ONNX inputs must be finite (masked ones unread)
        got = ox.run_onnx(sess, x, mask)
        ref = ref_fn(x, mask)
        assert got["rotmats"].shape == (B, T, model.cfg.num_joints, 3, 3)
        assert ex.max_relative_error(got["rotmats"], ref["rotmats"]) <= TOL
        if model.cfg.predict_translation:
            assert ex.max_relative_error(got["transl_params"], ref["transl_params"]) <= TOL


def test_lafan_preset_graph_with_dynamic_batch_and_window(tmp_path):
    model = perturbed_model(model_preset("lafan"), seed=1)   # input start, linear fill, gated
    path = ox.export_onnx(model, tmp_path / "m.onnx")        # filter, noise conditioning
    _check(model, path, [(2, 16), (1, 16), (3, 7), (1, 40)])


def test_nearest_fill_translation_unshared(tmp_path):
    cfg = model_preset("tiny", init_from="input", init_fill="nearest", start_filter=3,
                       predict_translation=True, share_regressor=False)
    model = perturbed_model(cfg, seed=2)
    _check(model, ox.export_onnx(model, tmp_path / "m.onnx"), [(2, 16), (3, 5)])


def test_sine_pe_graph_has_a_fixed_window(tmp_path):
    cfg = model_preset("tiny", pos_encoding="sine", regressor_at_end=True, regressor_iters=2)
    model = perturbed_model(cfg, seed=3)
    path = ox.export_onnx(model, tmp_path / "m.onnx", window=12)
    _check(model, path, [(2, 12), (1, 12)])
    with pytest.raises(Exception, match="(?i)dimension"):
        ox.run_onnx(ox.onnx_session(path), np.zeros((1, 9, 24), np.float32), np.ones((1, 9)))
    with pytest.raises(ex.ExportError, match="already exists"):
        ox.export_onnx(model, path, window=12)
