"""refine's refusals and its output archive: the hierarchy of a BVH is always compared with
the model's (a moved store is no excuse), any key name round-trips, inputs that are not real
numbers are refused in one line naming the file, and the noise-fallback ramp weights."""
import os
import shutil

import numpy as np
import pytest
from motion_fixtures import TINY_SKELETON, qr_orthonormalise, smooth_motion, write_tiny_store
from scipy.spatial.transform import Rotation

from posebert_jax.maths.skeleton import Skeleton

J = TINY_SKELETON.num_joints


@pytest.fixture(scope="module")
def moved_run(tmp_path_factory):
    """A trained tiny run whose store was moved away after training."""
    from posebert_jax.config.loading import apply_overrides, load_config
    from posebert_jax.training.train import train_and_evaluate
    root = tmp_path_factory.mktemp("moved")
    store = write_tiny_store(root / "tiny")
    cfg = apply_overrides(load_config("tiny"), [f"data.store={store!r}", "train.steps=2",
                                                "train.eval_every=0"])
    wd = root / "run"
    train_and_evaluate(cfg, wd, progress=False)
    os.rename(store, root / "elsewhere")
    (wd / "skeleton.json").unlink()  # a run from before runs saved their skeleton
    return wd


def _cli(*args):
    from posebert_jax.cli import main
    return main(["refine", *map(str, args)])


def _bvh(skeleton, n=30):
    """A BVH of `skeleton` (ZXY everywhere) with smooth motion; joints in depth-first order."""
    R, root = smooth_motion(np.random.default_rng(0), n, skeleton.num_joints)
    children = {j: [c for c in range(skeleton.num_joints) if skeleton.parents[c] == j]
                for j in range(skeleton.num_joints)}
    lines, order = ["HIERARCHY"], []

    def emit(j, depth):
        pad = "  " * depth
        order.append(j)
        lines.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {skeleton.names[j]}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {' '.join(f'{v * 100:.6f}' for v in skeleton.offsets[j])}")
        lines.append(f"{pad}  CHANNELS " + ("6 Xposition Yposition Zposition " if j == 0 else "3 ")
                     + "Zrotation Xrotation Yrotation")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET 0 -5 0", pad + "  }"])
        lines.append(pad + "}")
    emit(0, 0)
    lines += ["MOTION", f"Frames: {n}", "Frame Time: 0.033333"]
    for t in range(n):
        row = list(root[t] * 100)
        for j in order:
            row += list(Rotation.from_matrix(R[t, j]).as_euler("ZXY", degrees=True))
        lines.append(" ".join(f"{v:.6f}" for v in row))
    return "\n".join(lines) + "\n"


def test_bvh_is_refused_when_the_models_skeleton_is_unknown(moved_run, tmp_path, capsys):
    src = tmp_path / "in.bvh"
    src.write_text(_bvh(TINY_SKELETON))
    out = tmp_path / "out.bvh"
    assert _cli("--model", moved_run, "--input", src, "--out", out) == 2
    err = capsys.readouterr().err
    assert str(src) in err and "skeleton" in err and err.count("\n") == 1, err
    assert not out.exists()
    # Rotations in an .npz need no skeleton: the moved store does not stop them.
    R, _ = smooth_motion(np.random.default_rng(1), 20, J)
    np.savez(tmp_path / "in.npz", rotmats=R)
    assert _cli("--model", moved_run, "--input", tmp_path / "in.npz",
                "--out", tmp_path / "out.npz") == 0


@pytest.fixture
def run_with_saved_skeleton(moved_run, tmp_path):
    wd = tmp_path / "run"
    shutil.copytree(moved_run, wd)
    from posebert_jax.common.files import write_json
    write_json(wd / "skeleton.json", TINY_SKELETON.to_dict())
    return wd


def test_bvh_hierarchy_is_compared_with_the_skeleton_saved_with_the_model(
        run_with_saved_skeleton, tmp_path, capsys):
    wd = run_with_saved_skeleton
    src = tmp_path / "ok.bvh"
    src.write_text(_bvh(TINY_SKELETON))
    assert _cli("--model", wd, "--input", src, "--out", tmp_path / "ok_out.bvh") == 0
    capsys.readouterr()
    # One renamed joint (the last): the message names it on both sides.
    renamed = Skeleton(TINY_SKELETON.names[:3] + ("RightFoot",), TINY_SKELETON.parents,
                       TINY_SKELETON.offsets)
    src.write_text(_bvh(renamed))
    assert _cli("--model", wd, "--input", src, "--out", tmp_path / "r.bvh") == 2
    err = capsys.readouterr().err
    assert "'RightFoot'" in err and "'RightLeg'" in err and "'Hips'" not in err, err
    assert str(src) in err and err.count("\n") == 1
    # Same names, another hierarchy: RightLeg hangs from Spine.
    other = Skeleton(TINY_SKELETON.names, (-1, 0, 0, 1), TINY_SKELETON.offsets)
    src.write_text(_bvh(other))
    assert _cli("--model", wd, "--input", src, "--out", tmp_path / "p.bvh") == 2
    err = capsys.readouterr().err
    assert "parents differ" in err and "'RightLeg'" in err, err
    assert not (tmp_path / "r.bvh").exists() and not (tmp_path / "p.bvh").exists()


def test_any_key_name_round_trips(moved_run, tmp_path):
    R, _ = smooth_motion(np.random.default_rng(2), 20, J)
    keys = {"allow_pickle": np.arange(3.0), "file": np.array("a string"),
            "compress": np.ones(2, np.int16), "args": np.zeros((2, 2))}
    inp = tmp_path / "in.npz"
    np.savez(inp, rotmats=R, **{f"k{i}": v for i, v in enumerate(keys.values())})
    import zipfile   # np.savez cannot write these names: rename the members of a valid archive
    with zipfile.ZipFile(inp) as zi, zipfile.ZipFile(tmp_path / "named.npz", "w") as zo:
        names = dict(zip([f"k{i}.npy" for i in range(len(keys))], [f"{k}.npy" for k in keys]))
        for info in zi.infolist():
            zo.writestr(names.get(info.filename, info.filename), zi.read(info.filename))
    out = tmp_path / "out.npz"
    assert _cli("--model", moved_run, "--input", tmp_path / "named.npz", "--out", out) == 0
    with np.load(out, allow_pickle=False) as z:
        assert set(z.files) == set(keys) | {"rotmats", "mask"}
        for k, v in keys.items():
            assert z[k].dtype == v.dtype
            np.testing.assert_array_equal(z[k], v)
        assert z["rotmats"].shape == (20, J, 3, 3) and z["rotmats"].dtype == np.float32


@pytest.mark.parametrize("case,needle", [
    ("mask_strings", "mask must be numbers"), ("complex_rotmats", "rotmats must hold real"),
    ("complex_trans", "trans must hold real")])
def test_inputs_that_are_not_real_numbers_are_refused(moved_run, tmp_path, capsys, case, needle):
    R, root = smooth_motion(np.random.default_rng(3), 20, J)
    inp = tmp_path / "in.npz"
    if case == "mask_strings":
        np.savez(inp, rotmats=R, mask=np.array(["1"] * 20))
    elif case == "complex_rotmats":
        np.savez(inp, rotmats=R.astype(np.complex128))
    else:
        np.savez(inp, rotmats=R, trans=root.astype(np.complex64))
    out = tmp_path / "out.npz"
    with __import__("warnings").catch_warnings():
        __import__("warnings").simplefilter("error", np.exceptions.ComplexWarning)
        assert _cli("--model", moved_run, "--input", inp, "--out", out) == 2
    err = capsys.readouterr().err
    assert needle in err and str(inp) in err and err.count("\n") == 1, err
    assert not out.exists()


# ------------------------------------------------------------------- the noise-fallback ramp
def _lerp_ref(A, B, w):
    """(1 - w) A + w B on the two first columns, Gram-Schmidt back (QR), per matrix."""
    six = (1 - w) * A[..., :2] + w * B[..., :2]
    return qr_orthonormalise(six.reshape(*six.shape[:-2], 6)).reshape(A.shape)


@pytest.mark.parametrize("noise,a_keep,a_smooth", [
    (0.0, 0.0, 0.0), (0.006, 0.0, 0.0), (0.009, 0.5, 0.0), (0.012, 1.0, 0.0),
    (0.026, 1.0, 0.5), (0.04, 1.0, 1.0), (0.1, 1.0, 1.0)])
def test_noise_fallback_weights_at_below_and_above_each_threshold(noise, a_keep, a_smooth):
    """By hand: a_keep = clip((s - 0.006) / 0.006), a_smooth = clip((s - 0.012) / 0.028);
    observed frames (1 - a_keep) input + a_keep SG(input), missing frames the model; then
    (1 - a_smooth) that + a_smooth SG(model), each lerp in the two columns."""
    from posebert_jax.evaluation.baselines import savgol_baseline
    from posebert_jax.inference.refine import RefineOptions, _noise_fallback
    rng = np.random.default_rng(4)
    rot, _ = smooth_motion(rng, 40, J, speed=0.3)
    out, _ = smooth_motion(rng, 40, J, speed=0.3)
    visible = np.ones(40, bool)
    visible[[5, 17, 18, 30]] = False
    # the thresholds written out (the defaults are tuned on validation and may move); the two
    # SG filters at other (window, order) than the baseline's (9, 2), each where it acts
    opts = RefineOptions(keep_below=0.006, blend_below=0.012, smooth_above=0.04,
                         low_noise_sg_weight=1.0, low_sg_window=13, low_sg_order=3,
                         high_sg_window=7, high_sg_order=1)
    got = _noise_fallback(out, rot, visible, noise, opts)
    v = visible[:, None, None, None]
    sg_in = savgol_baseline(rot, visible, window=13, order=3).astype(np.float64)
    low = np.where(v, sg_in, out)
    first = np.where(v, _lerp_ref(rot.astype(np.float64), low, a_keep), out)
    ref = _lerp_ref(first, savgol_baseline(out, window=7, order=1).astype(np.float64), a_smooth)
    np.testing.assert_allclose(got, ref, atol=2e-5)
    if a_keep == 0.0 and a_smooth == 0.0:      # clean: the observed frames exactly as given
        np.testing.assert_array_equal(got[visible], rot[visible])
