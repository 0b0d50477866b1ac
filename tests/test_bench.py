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


def test_tiny_bench_run_writes_the_json_schema(tmp_path, capsys):
    out = tmp_path / "out.json"
    rc = suite.main(["--presets", "tiny", "--sizes", "B4xT8", "--precisions", "fp32", "bf16",
                     "--steps", "2", "--warmup", "1", "--peak-n", "128", "256", "--json", str(out),
                     "--no-progress", "--nnx-layers", "--threads", "1", "--loop",
                     "--loop-size", "B4xT8", "--loop-steps", "2", "--loop-round", "1",
                     "--torch-workers", "0", "--no-torch-compile"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| preset | size | prec | jax ms (IQR)" in printed and "| tiny | B4xT8 | fp32 |" in printed
    assert "loop (our pipeline + step" in printed and "jax loop/s" in printed
    doc = json.loads(out.read_text())
    assert doc["machine"]["torch_threads"] == 1  # torch's real count, not the flag's 0 default
    assert [r["preset"] for r in doc["loop"]] == ["tiny"]
    assert doc["loop"][0]["torch_loop"]["steps_per_s"] > 0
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
        fp32["jax_nnx_ms_median"] / fp32["jax_ms_median"], rel=1e-2)  # 3 significant digits
    assert {"jax_fp32", "torch_fp32"} <= set(fp32["peaks_gflops"])
    # both fractions of one peak: the higher of the two libraries' fp32 matmul rates
    peak = max(fp32["peaks_gflops"]["jax_fp32"], fp32["peaks_gflops"]["torch_fp32"])
    assert fp32["peak_gflops_used"] == peak
    for side in ("jax", "torch"):
        assert fp32[f"{side}_fraction_of_peak"] == pytest.approx(  # stored to 3 decimals
            fp32[f"{side}_gflops"] / peak, rel=1e-2, abs=6e-4)
    assert fp32["jax_seq_per_s"] == pytest.approx(4 / (fp32["jax_ms_median"] / 1000), rel=1e-2)
    if bf16_hardware() is None:
        assert "skipped" in recs[1]
    else:
        assert recs[1]["jax_ms_median"] > 0
    assert doc["extras"]["tiny"]["data_windows_per_s"] > 0


def test_twin_fk_by_levels_equals_ours_on_a_branching_tree():
    """The twin's level-by-level FK (one batched matmul per depth) against our JAX FK, on the
    LAFAN1 tree (branches at the hips and at Spine2, so levels hold several joints)."""
    from posebert_jax.bench.inputs import lafan_skeleton
    from posebert_jax.bench.torch_twin import _fk_root_at_origin
    from posebert_jax.maths.kinematics import positions_root_at_origin, tree_levels
    from posebert_jax.maths.np_rotations import rotvec_to_rotmat
    sk = lafan_skeleton()
    R = rotvec_to_rotmat(np.random.default_rng(0).normal(0, 0.7, (3, 5, 22, 3))).astype(np.float32)
    off = np.asarray(sk.offsets, np.float32).copy()
    off[0] = 0.0
    levels = tree_levels(tuple(sk.parents))
    assert len(levels[0]) < 22 and max(len(lv) for lv in levels[0]) > 1  # a tree
    got = _fk_root_at_origin(torch, torch.from_numpy(R), torch.from_numpy(off), levels).numpy()
    want = np.asarray(positions_root_at_origin(jnp.asarray(R), sk))
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_twin_start_filter_is_the_edge_padded_tap_sum():
    """The conv1d start filter against the tap-by-tap sum over edge-repeated frames (NumPy)."""
    from posebert_jax.bench.torch_twin import _edge_filter
    rng = np.random.default_rng(0)
    y = rng.normal(size=(2, 7, 4)).astype(np.float32)
    w = rng.random(5).astype(np.float32)
    pad = np.concatenate([np.repeat(y[:, :1], 2, 1), y, np.repeat(y[:, -1:], 2, 1)], 1)
    want = sum(w[k] * pad[:, k:k + 7] for k in range(5))
    got = _edge_filter(torch, torch.from_numpy(y), torch.from_numpy(w)).numpy()
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_twin_uses_fused_attention():
    """The twin's attention goes through F.scaled_dot_product_attention (what a performance-
    minded torch user writes), not a hand-written softmax(QK^T)V."""
    from unittest import mock
    cfg = model_preset("tiny")
    twin = TorchPoseBERT(cfg).eval()
    b = random_batch(cfg, 2, 8)
    real = torch.nn.functional.scaled_dot_product_attention
    with mock.patch("torch.nn.functional.scaled_dot_product_attention", side_effect=real) as sdpa:
        with torch.no_grad():
            twin(torch.from_numpy(b["inputs"]), torch.from_numpy(b["mask"]))
    assert sdpa.call_count == cfg.depth


def test_tiny_loop_case_times_both_loops():
    """`bench --loop`'s record: our loop and step, the twin's loops fed by a DataLoader with a
    worker process (per window and batched), torch's real thread count, consistent ratios."""
    from posebert_jax.bench.loop import format_loop_table, loop_case
    r = loop_case("tiny", 4, 8, steps=2, warmup=1, round_steps=1, torch_workers=1,
                  torch_compile=False, threads=1)
    for k in ("jax_step", "jax_loop", "jax_host_loop", "torch_step", "torch_loop",
              "torch_batched_loop"):
        assert r[k]["steps_per_s"] > 0 and len(r[k]["ms_iqr"]) == 2, k
    assert r["jax_feed"] == "device"  # what `train` runs for a rotations config
    assert r["torch_threads"] == torch.get_num_threads() == 1
    assert r["speedup_vs_torch_loop"] == pytest.approx(
        r["jax_loop"]["steps_per_s"] / r["torch_loop"]["steps_per_s"], rel=2e-2)
    assert "torch_compiled_loop" not in r
    assert "| tiny | B4xT8 |" in format_loop_table([r])


def test_twin_collate_batches_what_our_batch_function_gives():
    """Per-window items collated by the torch side equal our batch function on those windows
    with the same generators (the draws are the pipeline's own)."""
    from posebert_jax.bench.inputs import synthetic_store
    from posebert_jax.bench.loop import TwinCollate, TwinWindows
    from posebert_jax.data.pipeline import train_batch_fn
    from posebert_jax.bench.step import bench_config
    from posebert_jax.data.store import MotionStore
    import tempfile
    from pathlib import Path
    cfg = bench_config("tiny", 8, "fp32")
    with tempfile.TemporaryDirectory() as d:
        store = MotionStore.open(synthetic_store(Path(d) / "s", cfg.model.num_joints,
                                                 cfg.data.train_split, lengths=(200, 50)))
        fn, n = train_batch_fn(cfg, store)
        ds = TwinWindows(fn, n, seed=3)
        items = [ds[i] for i in (5, 9)]
        b = TwinCollate()(items)
        for j, i in enumerate((5, 9)):
            want = fn(np.array([i]), np.random.default_rng([3, i, torch.initial_seed() % 2 ** 32]))
            np.testing.assert_array_equal(b["inputs"][j].numpy(), want["inputs"][0])
        assert b["target_rotmats"].shape == (2, 8, cfg.model.num_joints, 3, 3)


def test_gpu_check_script_runs_in_cpu_smoke_mode(tmp_path):
    """benchmarks/gpu_check.sh --cpu-smoke end to end (no install, tiny sizes): every line the
    GPU run prints, and the JSON."""
    import os
    import subprocess
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "gpu.json"
    env = dict(os.environ, GPU_CHECK_SKIP_INSTALL="1", JAX_DISABLE_MOST_OPTIMIZATIONS="1",
               JAX_PLATFORMS="cpu")
    p = subprocess.run(["bash", str(root / "benchmarks" / "gpu_check.sh"), "--cpu-smoke", "--json",
                        str(out)], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    for line in ("step tiny B4xT8 fp32:", "step tiny B4xT8 bf16:",
                 "loop tiny B4xT8 fp32 (device feed):", "on the host pipeline",
                 "data path tiny B4xT8, device feed, host side", "data path tiny B4xT8, host "
                 "pipeline:", "of the", "steps/s against the step's"):
        assert line in p.stdout, (line, p.stdout)
    doc = json.loads(out.read_text())
    assert doc["smoke"] is True and set(doc["steps"]) == {"fp32", "bf16"}
    for prec in ("fp32", "bf16"):
        r = doc["steps"][prec]
        assert r["jax_fraction_of_peak"] == pytest.approx(
            r["jax_gflops"] / r["peak_gflops_used"], rel=1e-2, abs=6e-4)
    assert doc["data_windows_per_s"] > 0 and doc["step_consumes_windows_per_s"] > 0
    assert doc["host_pipeline_windows_per_s"] > 0 and doc["loop"]["jax_feed"] == "device"


def test_ratios_keep_three_significant_digits():
    """A small ratio keeps its digits (3 decimals once turned 0.0364 into 0.036)."""
    from posebert_jax.bench.step import ratio
    assert ratio(36.4046, 1000.0) == 0.0364 and ratio(2.0, 3.0) == 0.667 and ratio(5.0, 1.0) == 5.0
