"""Export: stable names, the NumPy forward against the JAX model on every preset and option, the
file alone with JAX unimportable, exact round trips, refusal of bad files, the CLI."""
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from export_fixtures import jit_forward, perturbed_model, random_inputs
from motion_fixtures import write_tiny_store

from posebert_jax.inference import export as ex
from posebert_jax.inference import numpy_forward as npf
from posebert_jax.config.presets import model_preset, names as preset_names
from posebert_jax.maths.np_rotations import rotmat_to_sixd, rotvec_to_rotmat

TOL = 1e-5


def _weights(model) -> dict:
    arrays, config = ex.make_export(model, window=16, representation="rotations")
    return dict(arrays, config_json=json.dumps(config))


def _check_forward(model, B=4, T=16, seed=0):
    x, mask = random_inputs(model.cfg, B, T, seed)
    ref = jit_forward(model)(x, mask)
    out = npf.numpy_forward(_weights(model), x, mask)
    assert out["rotmats"].shape == (B, T, model.cfg.num_joints, 3, 3)
    err = ex.max_relative_error(out["rotmats"], ref["rotmats"])
    assert err <= TOL, err
    assert ex.max_relative_error(out["sixd"], ref["sixd"]) <= TOL
    if model.cfg.predict_translation:
        assert ex.max_relative_error(out["transl_params"], ref["transl_params"]) <= TOL
    else:
        assert "transl_params" not in out


# ------------------------------------------------------------------------------ names
def test_names_are_the_documented_paths():
    cfg = model_preset("tiny", init_from="input", start_filter=3, start_filter_gate=True,
                       noise_conditioning=True, predict_translation=True, share_regressor=False)
    arrays, config = ex.make_export(perturbed_model(cfg))
    for name in ("embed/kernel", "embed/bias", "mask_token", "pos_embedding", "mean_pose",
                 "mean_transl", "blocks/0/attn_norm/scale", "blocks/0/attn/to_qkv/kernel",
                 "blocks/1/attn/to_out/bias", "blocks/1/ff/fc1/kernel", "blocks/1/ff_norm/bias",
                 "regressors/1/fc2/kernel", "regressors/0/norm/scale", "start_filter_logits",
                 "start_gate", "noise_embed/kernel", "transl_regressors/1/fc1/bias"):
        assert name in arrays, name
    assert "blocks/0/attn/to_qkv/bias" not in arrays          # no bias, as in the official code
    assert arrays["embed/kernel"].shape == (cfg.input_dim, cfg.dim)     # (in, out)
    assert all(a.dtype == np.float32 for a in arrays.values())
    assert config["model"] == cfg.to_dict() and config["format"] == ex.FORMAT


# ------------------------------------------------------------------------------ forward
@pytest.mark.parametrize("name", preset_names())
def test_numpy_forward_matches_every_preset(name):
    cfg = model_preset(name)
    if cfg.arch != "posebert":
        pytest.skip(f"preset {name} is a {cfg.arch} model")
    _check_forward(perturbed_model(cfg, seed=1), B=3)


OPTIONS = {
    "input_nearest": dict(init_from="input", init_fill="nearest"),
    "input_linear": dict(init_from="input", init_fill="linear"),
    "start_filter": dict(init_from="input", init_fill="linear", start_filter=5),
    "start_filter_gate": dict(init_from="input", start_filter=3, start_filter_gate=True),
    "noise_conditioning": dict(noise_conditioning=True),
    "gate_and_noise": dict(init_from="input", start_filter=5, start_filter_gate=True,
                           noise_conditioning=True),
    "visible_gate": dict(init_from="input", init_fill="linear", visible_gate=True),
    "visible_gate_all": dict(init_from="input", init_fill="linear", start_filter=3,
                             start_filter_gate=True, noise_conditioning=True, visible_gate=True,
                             predict_translation=True),
    "sine_pe": dict(pos_encoding="sine"),
    "no_pe": dict(pos_encoding="none"),
    "unshared_regressors": dict(share_regressor=False),
    "regressor_iters": dict(regressor_iters=3),
    "regressor_at_end": dict(regressor_at_end=True, regressor_iters=2),
    "translation": dict(predict_translation=True, share_regressor=False,
                        mean_transl=(0.1, -0.2, 0.3)),
    "translation_at_end": dict(predict_translation=True, regressor_at_end=True,
                               regressor_iters=2),
    "mean_pose": dict(mean_pose=tuple(rotmat_to_sixd(rotvec_to_rotmat(
        np.random.default_rng(9).normal(size=(4, 3)))).reshape(-1))),
    "dropout_zero_depth_one": dict(dropout=0.0, depth=1),
}


@pytest.mark.parametrize("option", sorted(OPTIONS))
def test_numpy_forward_matches_every_option(option):
    cfg = model_preset("tiny", **OPTIONS[option])
    model = perturbed_model(cfg, seed=2)
    _check_forward(model, B=4, T=16, seed=3)
    _check_forward(model, B=3, T=5, seed=4)      # short window (fills across most frames)


def test_numpy_forward_windows_shorter_than_three_frames():
    cfg = model_preset("tiny", init_from="input", start_filter=3, start_filter_gate=True,
                       noise_conditioning=True)
    _check_forward(perturbed_model(cfg), B=3, T=2)


def test_numpy_forward_refuses_bad_shapes():
    w = _weights(perturbed_model(model_preset("tiny")))
    with pytest.raises(ValueError, match=r"inputs must be \(B, T, 24\)"):
        npf.numpy_forward(w, np.zeros((1, 4, 23)), np.ones((1, 4)))
    with pytest.raises(ValueError, match="mask must be"):
        npf.numpy_forward(w, np.zeros((1, 4, 24)), np.ones((1, 5)))
    with pytest.raises(ValueError, match="max_len"):
        npf.numpy_forward(w, np.zeros((1, 65, 24)), np.ones((1, 65)))


def test_numpy_forward_runs_alone_with_jax_unimportable(tmp_path):
    """numpy_forward.py copied alone into an empty folder, jax/flax/posebert_jax blocked."""
    model = perturbed_model(model_preset("tiny", init_from="input", init_fill="linear",
                                         start_filter=3, start_filter_gate=True,
                                         noise_conditioning=True, predict_translation=True))
    arrays, config = ex.make_export(model, window=16, representation="rotations")
    ex.write_export(tmp_path / "w.npz", arrays, config)
    pytest.importorskip("safetensors", reason="safetensors is the optional export extra")
    ex.write_export(tmp_path / "w.safetensors", arrays, config)
    x, mask = random_inputs(model.cfg, 3, 16, seed=5)
    np.savez(tmp_path / "in.npz", x=x, mask=mask)
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copy(Path(npf.__file__), alone / "numpy_forward.py")
    script = textwrap.dedent(f"""
        import sys
        for name in ("jax", "jaxlib", "flax", "posebert_jax", "safetensors", "torch"):
            sys.modules[name] = None          # any import of them now raises ImportError
        try:
            import jax
        except ImportError:
            pass
        else:
            raise SystemExit("jax is importable")
        sys.path.insert(0, {str(alone)!r})
        import numpy as np
        import numpy_forward as f
        assert f.__file__.startswith({str(alone)!r}), f.__file__
        z = np.load({str(tmp_path / 'in.npz')!r})
        for kind in ("npz", "safetensors"):
            w = f.load_weights({str(tmp_path)!r} + "/w." + kind)
            out = f.numpy_forward(w, z["x"], z["mask"])
            np.savez({str(tmp_path)!r} + "/out_" + kind + ".npz", **out)
        print("ok", sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "flax")))
    """)
    res = subprocess.run([sys.executable, "-I", "-c", script], cwd=alone, capture_output=True,
                         text=True, timeout=120, env={"PATH": os.environ.get("PATH", "")})
    assert res.returncode == 0, res.stderr
    assert "ok" in res.stdout
    ref = model(x, mask)
    for kind in ("npz", "safetensors"):
        out = np.load(tmp_path / f"out_{kind}.npz")
        assert ex.max_relative_error(out["rotmats"], ref["rotmats"]) <= TOL
        assert ex.max_relative_error(out["transl_params"], ref["transl_params"]) <= TOL


# ------------------------------------------------------------------------------ round trips
@pytest.mark.parametrize("suffix", ["npz", "safetensors"])
def test_round_trip_is_exact(tmp_path, suffix):
    if suffix == "safetensors":
        pytest.importorskip("safetensors", reason="safetensors is the optional export extra")
    cfg = model_preset("tiny", init_from="input", start_filter=3, predict_translation=True,
                       mean_pose=tuple(np.linspace(-1, 1, 24)))
    model = perturbed_model(cfg, seed=7)
    arrays, config = ex.make_export(model, window=16, representation="rotations")
    path = ex.write_export(tmp_path / f"w.{suffix}", arrays, config)
    back, back_config = ex.load_export(path)
    assert back.cfg == cfg and back_config == config
    back_arrays = ex.param_arrays(back)
    assert set(back_arrays) | {"mean_pose", "mean_transl"} == set(arrays)
    for k, v in back_arrays.items():
        np.testing.assert_array_equal(v, arrays[k])
    x, mask = random_inputs(cfg, 3, 16)
    a, b = model(x, mask), ex.load_model(path)(x, mask)
    for k in ("rotmats", "transl_params"):
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))


def test_safetensors_file_reads_the_same_with_the_library(tmp_path):
    st = pytest.importorskip("safetensors.numpy", reason="safetensors is the optional export extra")
    from safetensors import safe_open
    arrays, config = ex.make_export(perturbed_model(model_preset("tiny")))
    path = ex.write_export(tmp_path / "w.safetensors", arrays, config)
    lib = st.load_file(str(path))
    ours = npf.load_weights(path)
    assert set(lib) == set(arrays) == set(ours) - {"config_json"}
    for k in lib:
        np.testing.assert_array_equal(lib[k], ours[k])
    with safe_open(str(path), "np") as f:
        assert json.loads(f.metadata()["config_json"]) == config


# ------------------------------------------------------------------------------ bad input
@pytest.fixture()
def good(tmp_path):
    arrays, config = ex.make_export(perturbed_model(model_preset("tiny")))
    return arrays, config


def _write_raw(path, arrays, config):
    np.savez(path, config_json=np.array(json.dumps(config)), **arrays)
    return path


def test_missing_array_is_refused_naming_it(tmp_path, good):
    arrays, config = good
    arrays = dict(arrays)
    del arrays["blocks/1/ff/fc1/kernel"]
    p = _write_raw(tmp_path / "w.npz", arrays, config)
    with pytest.raises(ex.ExportError, match=r"'blocks/1/ff/fc1/kernel' is missing .*\(32, 64\)"):
        ex.load_model(p)


def test_extra_array_is_refused_naming_it(tmp_path, good):
    arrays, config = good
    p = _write_raw(tmp_path / "w.npz", dict(arrays, **{"blocks/2/ff/fc1/kernel": np.ones((3, 4))}),
                   config)
    with pytest.raises(ex.ExportError, match=r"unexpected array 'blocks/2/ff/fc1/kernel' of shape "
                                             r"\(3, 4\)"):
        ex.read_export(p)


def test_misshaped_array_is_refused_with_both_shapes(tmp_path, good):
    arrays, config = good
    p = _write_raw(tmp_path / "w.npz", dict(arrays, **{"embed/kernel": np.ones((24, 31))}), config)
    with pytest.raises(ex.ExportError, match=r"'embed/kernel' has shape \(24, 31\), the config "
                                             r"needs \(24, 32\)"):
        ex.load_model(p)


def test_config_that_does_not_match_is_refused(tmp_path, good):
    arrays, config = good
    wrong = json.loads(json.dumps(config))
    wrong["model"]["mlp_dim"] = 48                          # arrays are of mlp_dim 64
    with pytest.raises(ex.ExportError, match=r"'blocks/0/ff/fc1/bias' has shape \(64,\), the "
                                             r"config needs \(48,\)"):
        ex.read_export(_write_raw(tmp_path / "a.npz", arrays, wrong))
    wrong = json.loads(json.dumps(config))
    wrong["model"]["mean_pose"] = [0.5] * 24                # the array holds the identity's 6D
    with pytest.raises(ex.ExportError, match="'mean_pose' does not match"):
        ex.read_export(_write_raw(tmp_path / "b.npz", arrays, wrong))
    wrong = json.loads(json.dumps(config))
    wrong["model"]["depthh"] = 2
    with pytest.raises(ex.ExportError, match="unknown keys"):
        ex.read_export(_write_raw(tmp_path / "c.npz", arrays, wrong))
    with pytest.raises(ex.ExportError, match="no config_json"):
        ex.read_export(_npz_without_config(tmp_path / "d.npz", arrays))
    bad = dict(arrays, mask_token=np.full(32, np.nan, np.float32))
    with pytest.raises(ex.ExportError, match="'mask_token' holds non-finite"):
        ex.read_export(_write_raw(tmp_path / "e.npz", bad, config))


def _npz_without_config(path, arrays):
    np.savez(path, **arrays)
    return path


def test_nothing_is_written_on_failure_and_existing_files_are_kept(tmp_path, good):
    arrays, config = good
    out = tmp_path / "w.npz"
    bad = dict(arrays, **{"embed/bias": np.ones(7)})
    with pytest.raises(ex.ExportError, match="embed/bias"):
        ex.write_export(out, bad, config)
    assert list(tmp_path.iterdir()) == []
    ex.write_export(out, arrays, config)
    before = out.read_bytes()
    with pytest.raises(ex.ExportError, match="already exists"):
        ex.write_export(out, arrays, config)
    assert out.read_bytes() == before

    def failing(tmp):
        Path(tmp).write_bytes(b"partial")
        raise OSError("disk full")
    with pytest.raises(OSError, match="disk full"):
        ex.write_output(out, failing, force=True)
    assert out.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["w.npz"]
    ex.write_export(out, arrays, dict(config, window=8), force=True)
    assert ex.read_export(out)[1]["window"] == 8


# ------------------------------------------------------------------------------ runs + CLI
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.training.train import train_and_evaluate
    store = write_tiny_store(tmp_path_factory.mktemp("store") / "tiny")
    cfg = apply_overrides(load_config("tiny"), [f"data.store={store!r}", "train.steps=4",
                                                "train.eval_every=2", "ckpt.every=2",
                                                "model.init_from='input'",
                                                "model.start_filter=3"])
    wd = tmp_path_factory.mktemp("run") / "wd"
    train_and_evaluate(cfg, wd, progress=False)
    return wd


def _cli(*args):
    from posebert_jax.cli import main
    return main(list(map(str, args)))


def test_cli_exports_a_run_that_matches_the_trained_params(run_dir, tmp_path, capsys):
    from posebert_jax.training.train import load_trained
    trainer, params, cfg = load_trained(run_dir)
    out = tmp_path / "w.npz"
    assert _cli("export", run_dir, "--out", out) == 0
    arrays, config = ex.read_export(out)
    want = ex.param_arrays(trainer.model(params))
    for k, v in want.items():
        np.testing.assert_array_equal(arrays[k], v)
    assert config["window"] == cfg.data.window and config["input"]["representation"] == "rotations"
    sk = config["skeleton"]
    assert len(sk["names"]) == len(sk["parents"]) == len(sk["offsets"]) == cfg.model.num_joints
    assert config["source"]["checkpoint"] == "best"
    x, mask = random_inputs(cfg.model, 2, cfg.data.window)
    ref = trainer.predict(params, np.nan_to_num(x), mask.astype(np.float32))
    got = npf.numpy_forward(npf.load_weights(out), x, mask)
    assert ex.max_relative_error(got["rotmats"], ref["rotmats"]) <= TOL
    # again: refused without --force, the file is kept
    before = out.read_bytes()
    assert _cli("export", run_dir, "--out", out) == 2
    assert "already exists" in capsys.readouterr().err and out.read_bytes() == before


def test_cli_exports_a_chosen_step_and_a_checkpoint_folder(run_dir, tmp_path):
    from posebert_jax.training.checkpoint import RunCheckpointer
    steps = RunCheckpointer(run_dir, read_only=True).steps()
    assert len(steps) >= 2
    first = steps[0]
    a, b = tmp_path / "a.safetensors", tmp_path / "b.npz"
    pytest.importorskip("safetensors", reason="safetensors is the optional export extra")
    assert _cli("export", run_dir, "--out", a, "--step", first) == 0
    assert _cli("export", run_dir / "checkpoints" / str(first), "--out", b) == 0
    wa, ca = ex.read_export(a)
    wb, cb = ex.read_export(b)
    assert ca["source"]["step"] == cb["source"]["step"] == first
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k])
    last = ex.read_export(ex.export_run(run_dir, tmp_path / "c.npz", step=steps[-1]))[0]
    assert any(not np.array_equal(wa[k], last[k]) for k in wa)      # a different step


def test_cli_errors_are_one_line_exit_2(run_dir, tmp_path, capsys):
    assert _cli("export", tmp_path / "nope", "--out", tmp_path / "w.npz") == 2
    assert "no such work dir" in capsys.readouterr().err
    assert _cli("export", run_dir, "--out", tmp_path / "w.npz", "--step", 999) == 2
    assert "no checkpoint of step 999" in capsys.readouterr().err
    assert not (tmp_path / "w.npz").exists()
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ex.ExportError, match="cannot read as a weights file"):
        ex.read_export(bad)


def test_export_refuses_other_architectures():
    cfg = dataclasses.replace(model_preset("tiny"), arch="bigru")

    class Fake:
        pass
    m = Fake()
    m.cfg = cfg
    with pytest.raises(ex.ExportError, match="only PoseBERT"):
        ex.make_export(m)
