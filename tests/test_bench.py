"""The benchmark's fairness and bookkeeping (posebert_jax/bench): the PyTorch twin computes our
model (same weights, same outputs, same loss and optimizer step), the analytic FLOP count agrees
with XLA's cost analysis, and a tiny `posebert-jax bench` run writes the JSON schema the README
documents."""
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from posebert_jax.bench import suite
from posebert_jax.bench.flops import train_step_flops, xla_flops
from posebert_jax.bench.inputs import chain_skeleton, random_batch
from posebert_jax.config.presets import model_preset
from posebert_jax.models.posebert import PoseBERT
from posebert_jax.training.precision import bf16_hardware

torch = pytest.importorskip("torch", reason="the PyTorch twin needs the optional 'bench' extra")
from posebert_jax.bench.torch_twin import TorchPoseBERT, TorchTrainStep, load_jax_params  # noqa: E402

# Every optional path of the architecture the twin mirrors, at tiny sizes.
VARIANTS = {
    "tiny": {},
    "input_nearest_filter_gate_noise": dict(init_from="input", init_fill="nearest", start_filter=3,
                                            start_filter_gate=True, noise_conditioning=True),
    "input_linear_sine_unshared_iters": dict(init_from="input", init_fill="linear",
                                             pos_encoding="sine", share_regressor=False,
                                             regressor_iters=2),
    "regressor_at_end": dict(regressor_at_end=True, regressor_iters=2),
    "input_linear_filter_gate_noise_visible_gate": dict(
        init_from="input", init_fill="linear", start_filter=3, start_filter_gate=True,
        noise_conditioning=True, visible_gate=True),
}


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_twin_forward_equals_ours_on_the_same_weights(name):
    cfg = model_preset("tiny", **VARIANTS[name])
    model = PoseBERT(cfg, rngs=nnx.Rngs(3))
    # nonzero regressor output weights, so the regression actually moves the pose
    for reg in model.regressors:
        reg.fc2.kernel[...] = 0.05 * jax.random.normal(jax.random.key(1), reg.fc2.kernel.shape)
    _, params = nnx.split(model, nnx.Param)
    twin = TorchPoseBERT(cfg)
    load_jax_params(twin, params)
    twin.eval()
    b = random_batch(cfg, 3, 12, seed=1)
    b["mask"][0, :5] = 0.0  # a gap at the start
    b["mask"][2] = 0.0      # no visible frame at all
    ours = model(jnp.asarray(b["inputs"]), jnp.asarray(b["mask"]))
    with torch.no_grad():
        theirs = twin(torch.from_numpy(b["inputs"]), torch.from_numpy(b["mask"]))
    for k in ("sixd", "rotmats", "layers"):
        np.testing.assert_allclose(np.asarray(ours[k]), theirs[k].numpy(), atol=2e-5, err_msg=k)


def test_twin_rejects_weights_that_do_not_fit():
    cfg = model_preset("tiny")
    _, params = nnx.split(PoseBERT(cfg, rngs=nnx.Rngs(0)), nnx.Param)
    twin = TorchPoseBERT(dataclasses.replace(cfg, dim=48, head_dim=24))
    with pytest.raises(ValueError, match="shape"):
        load_jax_params(twin, params)


def test_twin_train_step_matches_ours_without_dropout():
    """One deterministic step (dropout 0) with the position loss, clipping and Adam:
    the same loss and the same updated parameters."""
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.training.train import Trainer
    cfg = apply_overrides(load_config("tiny"), ["model.dropout=0.0", "train.position_weight=2.0",
                                                "optim.clip_norm=0.5", "optim.lr=0.01"])
    sk = chain_skeleton(cfg.model.num_joints)
    tr = Trainer(cfg, cfg.model, sk)
    st = tr.init_state()
    b = random_batch(cfg.model, 4, 8, seed=2)
    twin = TorchTrainStep(cfg, cfg.model, sk, params=st.params)
    p0 = jax.tree.map(np.asarray, st.params)
    params, _, m = tr.train_step(st.params, st.opt_state, {k: jnp.asarray(v) for k, v in b.items()},
                                 jnp.asarray(0))
    # step 0 of a warm-up-free constant schedule: lr = optim.lr
    loss = twin.step({k: torch.from_numpy(v) for k, v in b.items()})
    np.testing.assert_allclose(float(m["loss"]), float(loss), rtol=1e-5)
    ours = nnx.to_pure_dict(params)
    got = dict(twin.model.named_parameters())
    k = ours["blocks"][0]["ff"]["fc1"]["kernel"]
    w = got["blocks.0.ff.fc1.weight"].detach().numpy().T
    moved = np.abs(np.asarray(k) - p0["blocks"][0]["ff"]["fc1"]["kernel"]).max()
    assert moved > 1e-3  # the step did something
    np.testing.assert_allclose(np.asarray(k), w, atol=1e-5)


@pytest.mark.parametrize("preset,B,T", [("tiny", 4, 16), ("lafan", 8, 16)])
def test_flop_count_agrees_with_xla(preset, B, T):
    """The analytic count is matmul FLOPs; XLA adds the elementwise work, a few percent at
    these sizes (more at the tiny preset's narrow layers). Without dropout: XLA counts the
    ~100 integer ops per element of the dropout's Threefry hash as FLOPs too."""
    from posebert_jax.config.loading import load_config
    from posebert_jax.training.train import Trainer
    cfg = load_config(preset)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dropout=0.0))
    tr = Trainer(cfg, cfg.model, chain_skeleton(cfg.model.num_joints))
    st = tr.init_state()
    b = {k: jnp.asarray(v) for k, v in random_batch(cfg.model, B, T).items()}
    xla = xla_flops(tr.train_step.lower(st.params, st.opt_state, b, jnp.asarray(0)).compile())
    ours = train_step_flops(cfg.model, B, T)
    assert xla is not None
    assert ours <= xla <= (1.6 if preset == "tiny" else 1.25) * ours, (ours, xla)


def test_flop_count_by_hand():
    """smpl at B=32, T=16: the numbers of the model docstring, by hand."""
    m = model_preset("smpl")
    N = 32 * 16
    block = 2 * N * (512 * 1536 + 512 * 512 + 2 * 512 * 512) + 2 * 2 * 32 * 8 * 16 * 16 * 64
    reg = 2 * N * (656 * 512 + 512 * 144)
    fwd = 2 * N * 144 * 512 + 4 * block + 4 * reg
    assert train_step_flops(m, 32, 16) == 3 * fwd - 2 * N * 144 * 512


def test_tiny_bench_run_writes_the_json_schema(tmp_path):
    out = tmp_path / "out.json"
    rc = suite.main(["--presets", "tiny", "--sizes", "B4xT8", "--precisions", "fp32", "bf16",
                     "--steps", "2", "--warmup", "1", "--peak-n", "128", "256", "--json", str(out),
                     "--no-progress", "--nnx-layers", "--threads", "1"])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert {"cpu", "cores", "matmul_peak_gflops", "bf16_hardware"} <= set(doc["machine"])
    recs = doc["records"]
    assert [(r["preset"], r["size"], r["precision"]) for r in recs] == [
        ("tiny", "B4xT8", "fp32"), ("tiny", "B4xT8", "bf16")]
    fp32 = recs[0]
    for key in ("jax_ms_median", "torch_ms_median", "jax_fraction_of_peak", "speedup_vs_torch",
                "jax_seq_per_s", "analytic_gflop", "xla_gflop", "jax_compile_s", "jax_ms_iqr"):
        assert key in fp32, key
    assert fp32["jax_ms_median"] > 0 and fp32["torch_ms_median"] > 0
    # the plain-nnx-layers baseline and the peaks measured right before the case
    assert fp32["jax_nnx_ms_median"] > 0
    assert fp32["speedup_vs_nnx_layers"] == pytest.approx(
        fp32["jax_nnx_ms_median"] / fp32["jax_ms_median"], rel=1e-2)
    assert {"jax_fp32", "torch_fp32"} <= set(fp32["peaks_gflops"])
    assert fp32["jax_fraction_of_peak"] == pytest.approx(  # stored to 3 decimals
        fp32["jax_gflops"] / fp32["peaks_gflops"]["jax_fp32"], rel=1e-2, abs=6e-4)
    assert fp32["jax_seq_per_s"] == pytest.approx(4 / (fp32["jax_ms_median"] / 1000), rel=1e-2)
    if bf16_hardware() is None:
        assert "skipped" in recs[1]
    else:
        assert recs[1]["jax_ms_median"] > 0
    assert doc["extras"]["tiny"]["data_windows_per_s"] > 0
