"""`refine`: gap maths against SciPy, the pipeline's guarantees, files in/out, errors, BVH."""
import os

import numpy as np
import pytest
from motion_fixtures import TINY_SKELETON, smooth_motion, write_tiny_store
from scipy.spatial.transform import Rotation

from posebert_jax.evaluation.baselines import fill_slerp
from posebert_jax.inference.refine import (RefineModel, RefineOptions, detect_outliers,
                                 estimate_noise_level, gap_structure, refine_rotmats)

J = TINY_SKELETON.num_joints


def _motion(n=300, seed=0, speed=0.05):
    return smooth_motion(np.random.default_rng(seed), n, J, speed=speed)


def test_gap_structure_hand_case():
    vis = np.array([0, 1, 1, 0, 0, 0, 1, 0], bool)
    prev, nxt, gap_len, dist = gap_structure(vis)
    np.testing.assert_array_equal(prev, [-1, 1, 2, 2, 2, 2, 6, 6])
    np.testing.assert_array_equal(nxt, [1, 1, 2, 6, 6, 6, 6, 8])
    np.testing.assert_array_equal(gap_len, [1, 0, 0, 3, 3, 3, 0, 1])
    np.testing.assert_array_equal(dist, [1, 0, 0, 1, 2, 1, 0, 1])


def _noisy(R, std, rng):
    rv = rng.normal(0, std, R.shape[:2] + (3,))
    return (R @ Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(R.shape)).astype(
        np.float32)


@pytest.mark.parametrize("std", [0.02, 0.05, 0.1, 0.15])
def test_noise_level_estimate(std):
    R, _ = _motion(400, speed=0.02)
    rng = np.random.default_rng(1)
    est = estimate_noise_level(_noisy(R, std, rng), np.ones(len(R), bool))
    assert abs(est - std) < 0.2 * std + 0.005, (est, std)


def test_outlier_frames_are_found_and_gaussian_noise_is_not_flagged():
    R, _ = _motion(300, speed=0.03)
    rng = np.random.default_rng(2)
    noisy = _noisy(R, 0.05, rng)
    vis = np.ones(len(R), bool)
    assert detect_outliers(noisy, vis).sum() <= 3          # plain noise: (almost) nothing
    bad = np.array([20, 90, 91, 200, 250])
    noisy[bad] = Rotation.random(len(bad) * J, random_state=3).as_matrix().reshape(-1, J, 3, 3)
    found = detect_outliers(noisy, vis)
    assert set(bad) <= set(np.flatnonzero(found))
    assert found.sum() <= len(bad) + 3


class _Identity:
    """A stand-in model: returns its input (masked frames: the nearest visible one), so refine's
    own steps are what is tested."""
    def __call__(self, inputs, mask):
        import jax.numpy as jnp
        from posebert_jax.models.heads import identity_sixd
        from posebert_jax.models.signal import fill_nearest_visible
        from posebert_jax.maths.rotations import sixd_to_rotmat
        B, T, D = inputs.shape
        x = fill_nearest_visible(jnp.asarray(inputs), jnp.asarray(mask) > 0.5, identity_sixd(D // 6))
        return {"sixd": x, "rotmats": sixd_to_rotmat(x.reshape(B, T, D // 6, 6))}


def _identity_model(window=8, skeleton=TINY_SKELETON):
    return RefineModel(_Identity(), window, "rotations", J, 6 * J, skeleton, "identity")


def test_long_gaps_come_out_as_the_interpolation_deep_inside():
    R, _ = _motion(120)
    vis = np.ones(120, bool)
    vis[30:70] = False                                      # 40 frames, window 8
    model = _identity_model()
    out, info = refine_rotmats(model, R, vis, RefineOptions(noise_fallback=False))
    interp = fill_slerp(R, vis)
    _, _, _, dist = gap_structure(vis)
    deep = dist >= 4                                        # >= T/2: the interpolation itself
    np.testing.assert_allclose(out[deep], interp[deep], atol=1e-5)
    assert info["long_gap_frames"] == 40 and np.all(np.isfinite(out))
    # Shorter than the window, one observed frame: still every frame filled.
    out, _ = refine_rotmats(model, R[:3], np.array([False, True, False]))
    np.testing.assert_allclose(out, np.broadcast_to(R[1], (3, J, 3, 3)), atol=1e-5)


# ------------------------------------------------------------------------------------- files
@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.training.train import train_and_evaluate
    store = write_tiny_store(tmp_path_factory.mktemp("store") / "tiny")
    cfg = apply_overrides(load_config("tiny"), [f"data.store={store!r}", "train.steps=2",
                                                "train.eval_every=0"])
    wd = tmp_path_factory.mktemp("run")
    train_and_evaluate(cfg, wd, progress=False)
    return str(wd)


def _cli(*args):
    from posebert_jax.cli import main
    return main(["refine", *map(str, args)])


def test_refine_npz_rotmats_and_poses(run_dir, tmp_path, capsys):
    R, root = _motion(50)
    R = R.copy()
    R[10:14] = np.nan                                     # NaN frames are missing
    mask = np.ones(50, np.float32)
    mask[30] = 0
    trans = root.copy()
    trans[10:14] = np.nan
    inp = tmp_path / "in.npz"
    np.savez(inp, rotmats=R, mask=mask, trans=trans, betas=np.arange(3.0))
    out = tmp_path / "out.npz"
    assert _cli("--model", run_dir, "--input", inp, "--out", out) == 0
    assert "ms/frame" in capsys.readouterr().out
    with np.load(out) as z:
        assert set(z.files) == {"rotmats", "mask", "trans", "betas"}
        assert z["rotmats"].shape == (50, J, 3, 3) and np.all(np.isfinite(z["rotmats"]))
        Rt = z["rotmats"].astype(np.float64)
        np.testing.assert_allclose(np.swapaxes(Rt, -1, -2) @ Rt, np.broadcast_to(np.eye(3), Rt.shape),
                                   atol=1e-5)
        np.testing.assert_array_equal(z["mask"], mask)
        np.testing.assert_array_equal(z["betas"], np.arange(3.0))
        np.testing.assert_allclose(z["trans"][12], (root[9] * 2 + root[14] * 3) / 5, atol=1e-6)
    # axis-angle in -> axis-angle out; short sequence (< window).
    poses = Rotation.from_matrix(_motion(5)[0].reshape(-1, 3, 3)).as_rotvec().reshape(5, 3 * J)
    np.savez(tmp_path / "p.npz", poses=poses)
    assert _cli("--model", run_dir, "--input", tmp_path / "p.npz", "--out", tmp_path / "po.npz") == 0
    with np.load(tmp_path / "po.npz") as z:
        assert z["poses"].shape == (5, 3 * J) and np.all(np.isfinite(z["poses"]))
        np.testing.assert_array_equal(z["mask"], np.ones(5))


def test_refine_refuses_to_overwrite(run_dir, tmp_path, capsys):
    R, _ = _motion(20)
    inp = tmp_path / "in.npz"
    np.savez(inp, rotmats=R)
    before = inp.read_bytes()
    assert _cli("--model", run_dir, "--input", inp, "--out", inp, "--force") == 2
    assert "overwrite the input" in capsys.readouterr().err
    out = tmp_path / "out.npz"
    out.write_bytes(b"keep me")
    assert _cli("--model", run_dir, "--input", inp, "--out", out) == 2
    assert "--force" in capsys.readouterr().err and out.read_bytes() == b"keep me"
    assert _cli("--model", run_dir, "--input", inp, "--out", out, "--force") == 0
    assert inp.read_bytes() == before and out.read_bytes() != b"keep me"


@pytest.mark.parametrize("case,needle", [
    ("joints", "(F, 4, 3, 3)"), ("all_missing", "all 20 frames are missing"),
    ("mask_shape", "mask must be (F,)"), ("no_motion", "no motion"),
    ("not_npz", "not a readable .npz"), ("not_rotations", "not rotation matrices"),
    ("poses_shape", "poses must be (F, 12)"), ("suffix", "expected .npz or .bvh")])
def test_bad_files_exit_2_and_write_nothing(run_dir, tmp_path, capsys, case, needle):
    R, _ = _motion(20)
    inp = tmp_path / ("in.txt" if case == "suffix" else "in.npz")
    if case == "joints":
        np.savez(inp, rotmats=R[:, :3])
    elif case == "all_missing":
        np.savez(inp, rotmats=R, mask=np.zeros(20))
    elif case == "mask_shape":
        np.savez(inp, rotmats=R, mask=np.ones(19))
    elif case == "no_motion":
        np.savez(inp, betas=np.zeros(10))
    elif case == "not_npz":
        inp.write_text("hello")
    elif case == "not_rotations":
        np.savez(inp, rotmats=R * 2.0)
    elif case == "poses_shape":
        np.savez(inp, poses=np.zeros((20, 11)))
    else:
        inp.write_text("x")
    out = tmp_path / ("out.txt" if case == "suffix" else "out.npz")
    assert _cli("--model", run_dir, "--input", inp, "--out", out) == 2
    err = capsys.readouterr().err
    assert needle in err and str(inp) in err and err.count("\n") == 1, err
    assert not out.exists() and sorted(os.listdir(tmp_path)) == [inp.name]


# --------------------------------------------------------------------------------------- BVH
def _bvh_text(R, root, orders=("ZXY", "ZYX", "XYZ", "YZX")):
    names, parents, offsets = TINY_SKELETON.names, TINY_SKELETON.parents, TINY_SKELETON.offsets
    lines = ["HIERARCHY"]
    children = {j: [c for c in range(J) if parents[c] == j] for j in range(J)}

    def emit(j, depth):
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {names[j]}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {' '.join(f'{v:.6f}' for v in offsets[j] * 100)}")
        rot = " ".join(f"{a}rotation" for a in orders[j])
        lines.append(f"{pad}  CHANNELS {6 if j == 0 else 3} "
                     + ("Xposition Yposition Zposition " if j == 0 else "") + rot)
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET 0 -5 0", pad + "  }"])
        lines.append(pad + "}")
    emit(0, 0)
    lines += ["MOTION", f"Frames: {len(R)}", "Frame Time: 0.033333"]
    order = [0] + [c for j in range(J) for c in children[j]]   # depth-first = file order here
    for t in range(len(R)):
        row = list(root[t] * 100)
        for j in order:
            row += list(Rotation.from_matrix(R[t, j]).as_euler(orders[j], degrees=True))
        lines.append(" ".join(f"{v:.6f}" for v in row))
    return "\n".join(lines) + "\n"


def test_bvh_writer_round_trip(tmp_path):
    from posebert_jax.formats.bvh_writer import write_bvh_like
    from posebert_jax.formats.bvh import load_bvh
    R, root = _motion(30, speed=0.2)
    src = tmp_path / "a.bvh"
    src.write_text(_bvh_text(R, root))
    skel, motion = load_bvh(src)
    np.testing.assert_allclose(motion.rotmats, R, atol=1e-5)         # the fixture is right
    R2 = _noisy(motion.rotmats, 0.3, np.random.default_rng(0))
    dst = tmp_path / "b.bvh"
    write_bvh_like(src, dst, R2, motion.root_translation + 1.0)
    skel2, motion2 = load_bvh(dst)
    assert skel2 == skel and motion2.fps == motion.fps
    np.testing.assert_allclose(motion2.rotmats, R2, atol=1e-5)
    np.testing.assert_allclose(motion2.root_translation, motion.root_translation + 1.0, atol=1e-5)
    src_text, dst_text = src.read_text(), dst.read_text()
    assert dst_text.split("MOTION")[0] == src_text.split("MOTION")[0]  # the same hierarchy


def test_refine_bvh_in_bvh_out(run_dir, tmp_path):
    """BVH has no missing-frame notation (the reader rejects NaN rows): every frame is observed;
    the hierarchy and the root path come out unchanged, the rotations refined."""
    from posebert_jax.formats.bvh import load_bvh
    R, root = _motion(40)
    src = tmp_path / "in.bvh"
    src.write_text(_bvh_text(_noisy(R, 0.05, np.random.default_rng(0)), root))
    out = tmp_path / "out.bvh"
    assert _cli("--model", run_dir, "--input", src, "--out", out) == 0
    skel, motion = load_bvh(out)
    _, motion_in = load_bvh(src)
    assert skel.names == TINY_SKELETON.names and motion.num_frames == 40
    assert np.all(np.isfinite(motion.rotmats))
    assert not np.allclose(motion.rotmats, motion_in.rotmats, atol=1e-4)
    np.testing.assert_allclose(motion.root_translation, motion_in.root_translation, atol=1e-4)
    assert out.read_text().split("MOTION")[0] == src.read_text().split("MOTION")[0]


def test_noise_fallback_keeps_clean_input_and_smooths_noisy_output():
    from posebert_jax.evaluation import baselines
    R, _ = _motion(100, speed=0.02)
    vis = np.ones(100, bool)
    vis[40:43] = False
    model = _identity_model()
    out, info = refine_rotmats(model, R, vis)
    assert info["noise_estimate_rad"] < RefineOptions().keep_below
    np.testing.assert_allclose(out[vis], R[vis], atol=1e-5)          # clean: left as given
    noisy = _noisy(R, 0.1, np.random.default_rng(0))
    out, info = refine_rotmats(model, noisy, np.ones(100, bool),
                               RefineOptions(reject_outliers=False))
    assert info["noise_estimate_rad"] > RefineOptions().smooth_above
    # the stand-in model returns its input, so the output is SG of the input
    o = RefineOptions()
    np.testing.assert_allclose(out, baselines.savgol_baseline(noisy, window=o.high_sg_window,
                                                              order=o.high_sg_order), atol=1e-5)


def test_exported_weights_refine_like_the_run(run_dir, tmp_path):
    export = pytest.importorskip("posebert_jax.inference.export", reason="needs the export module")
    weights = tmp_path / "w.npz"
    export.export_run(run_dir, weights)
    R, _ = _motion(30)
    R = _noisy(R, 0.05, np.random.default_rng(0))
    np.savez(tmp_path / "in.npz", rotmats=R)
    assert _cli("--model", run_dir, "--input", tmp_path / "in.npz", "--out", tmp_path / "a.npz") == 0
    assert _cli("--model", weights, "--input", tmp_path / "in.npz", "--out", tmp_path / "b.npz") == 0
    with np.load(tmp_path / "a.npz") as a, np.load(tmp_path / "b.npz") as b:
        np.testing.assert_allclose(a["rotmats"], b["rotmats"], atol=1e-5)
    (tmp_path / "junk.npz").write_bytes(b"junk")
    assert _cli("--model", tmp_path / "junk.npz", "--input", tmp_path / "in.npz",
                "--out", tmp_path / "c.npz") == 2
    assert not (tmp_path / "c.npz").exists()


@pytest.mark.parametrize("representation", ["keypoints3d", "keypoints3d+2d"])
def test_keypoint_models_refine_joints3d(tmp_path, representation):
    """joints3d in -> rotmats (the regressed rotations) + joints3d (their FK at the input's root
    and bone scale) out; missing frames filled. Untrained model: the contract, not accuracy."""
    import functools

    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.maths.np_rotations import forward_kinematics
    from posebert_jax.maths.skeleton import Skeleton
    from posebert_jax.data.store import MotionStore, write_store
    from posebert_jax.training.train import Trainer
    from posebert_jax.data.derived import resolve_model_config
    arms = Skeleton(("Hips", "Spine", "LeftArm", "RightArm"), (-1, 0, 1, 1),
                    np.array([[0, 1.0, 0], [0, 0.4, 0], [0.2, 0.1, 0], [-0.2, 0.1, 0]]))
    R, root = _motion(60)
    path = write_store(tmp_path / "s", name="arms", skeleton=arms, fps=30.0, source="test",
                       sequences=[dict(name="s0", split="train", rotmats=R, root_translation=root)],
                       extra_manifest={"up_axis": "y"})
    store = MotionStore.open(path)
    cfg = apply_overrides(load_config("tiny"), [f"data.store={str(path)!r}",
                                                f"data.representation={representation!r}"])
    trainer = Trainer(cfg, resolve_model_config(cfg, store), store.skeleton)
    model = RefineModel(functools.partial(trainer.predict, trainer.init_params), cfg.data.window,
                        representation, 4, trainer.model_cfg.input_dim, store.skeleton, "test",
                        cfg.data)
    scale = 1.7
    P = forward_kinematics(R, arms.offsets.astype(np.float32) * scale, arms.parents,
                           root + np.array([0, 0, 4.0], np.float32))[1].astype(np.float64)
    P[20:25] = np.nan
    inp = tmp_path / "kp.npz"
    np.savez(inp, joints3d=P)
    from posebert_jax.inference.refine_files import refine_file
    info = refine_file(None, inp, tmp_path / "out.npz", model=model)
    assert info["observed"] == 55
    with np.load(tmp_path / "out.npz") as z:
        J3, Rt = z["joints3d"], z["rotmats"]
        assert J3.shape == (60, 4, 3) and Rt.shape == (60, 4, 3, 3)
        assert np.all(np.isfinite(J3)) and np.all(np.isfinite(Rt))
        obs = np.isfinite(P[:, 0, 0])
        np.testing.assert_allclose(J3[obs, 0], P[obs, 0], atol=1e-4)      # at the input's root
        bones = np.linalg.norm(J3[:, 1:] - J3[:, [0, 1, 1]], axis=-1)
        np.testing.assert_allclose(bones, np.broadcast_to(
            scale * np.linalg.norm(arms.offsets[1:], axis=-1), bones.shape), rtol=1e-4)
        assert ("transl" in z.files) == trainer.model_cfg.predict_translation
