"""SMPL / MANO loading and LBS, checked against an independent NumPy implementation.

The model files are the synthetic ones of posebert_jax.data.synthetic_models (exact real layout);
the NumPy reference reads the .npz with np.load and uses SciPy rotations, its own 4x4 FK loop
and its own skinning, so it shares no code with posebert_jax.models.body_model.
"""
import importlib.util
import pickle
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posebert_jax.models import body_model as bm
from posebert_jax.formats import body_model_io as bmio
from posebert_jax.maths.skeleton import (MANO_KEYPOINT_NAMES, MANO_KEYPOINTS_TO_OPENPOSE, MANO_PARENTS,
                                   SMPL_JOINT_NAMES, SMPL_PARENTS)
from posebert_jax.data.synthetic_models import write_synthetic_mano, write_synthetic_smpl

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("body_models")
    return {
        "smpl_pkl": write_synthetic_smpl(d / "smpl.pkl", seed=0),
        "smpl_npz": write_synthetic_smpl(d / "smpl.npz", seed=0),
        "mano_pkl": write_synthetic_mano(d / "mano.pkl", seed=1),
        "mano_npz": write_synthetic_mano(d / "mano.npz", seed=1),
    }


@pytest.fixture(scope="module")
def smpl(files):
    return bm.load_body_model(files["smpl_pkl"])


@pytest.fixture(scope="module")
def mano(files):
    return bm.load_body_model(files["mano_pkl"])


def _raw(path):
    with np.load(path) as z:
        return {k: z[k].astype(np.float64) if z[k].dtype.kind == "f" else z[k] for k in z.files}


# ---------------------------------------------------------------------------- reference (NumPy)

def ref_lbs(raw, betas, rotvecs):
    """One sample: betas (n,), rotvecs (J, 3) -> vertices (V, 3), joints (J, 3)."""
    parents = [int(p) for p in raw["kintree_table"][0]]
    n = len(betas)
    v_shaped = raw["v_template"] + raw["shapedirs"][:, :, :n] @ betas
    j_rest = raw["J_regressor"] @ v_shaped
    R = Rotation.from_rotvec(rotvecs).as_matrix()
    feat = np.concatenate([(R[j] - np.eye(3)).ravel() for j in range(1, len(parents))])
    v_posed = v_shaped + raw["posedirs"] @ feat
    G = []  # 4x4 world transforms of each joint
    for j, p in enumerate(parents):
        local = np.eye(4)
        local[:3, :3] = R[j]
        local[:3, 3] = j_rest[j] - (j_rest[p] if p >= 0 else 0.0)
        G.append(local if p < 0 else G[p] @ local)
    G = np.stack(G)
    joints = G[:, :3, 3].copy()
    # Skinning matrices: world transform after undoing the rest position of the joint.
    A = G.copy()
    A[:, :3, 3] -= np.einsum("jab,jb->ja", G[:, :3, :3], j_rest)
    T = np.tensordot(raw["weights"], A, axes=(1, 0))  # (V, 4, 4)
    vh = np.concatenate([v_posed, np.ones((len(v_posed), 1))], 1)
    verts = np.einsum("vab,vb->va", T, vh)[:, :3]
    return verts, joints


# ---------------------------------------------------------------------------- loading

def test_pkl_is_chumpy_and_sparse_like_the_real_files(files, monkeypatch):
    data = Path(files["smpl_pkl"]).read_bytes()
    assert data[:2] == b"\x80\x02"                     # protocol 2
    assert b"chumpy.ch\nCh\n" in data                 # GLOBAL chumpy.ch Ch
    assert b"csc_matrix" in data
    # The loader must not need chumpy: make `import chumpy` fail and load anyway.
    monkeypatch.setitem(__import__("sys").modules, "chumpy", None)
    monkeypatch.setitem(__import__("sys").modules, "chumpy.ch", None)
    m = bm.load_body_model(files["mano_pkl"])
    assert m.shapedirs.shape == (778, 3, 10)


def test_load_smpl_pkl_and_npz(files, smpl):
    m_npz = bm.load_body_model(files["smpl_npz"])
    assert smpl.kind == m_npz.kind == "smpl"
    assert smpl.parents == m_npz.parents == SMPL_PARENTS
    assert smpl.joint_names == SMPL_JOINT_NAMES
    assert smpl.v_template.shape == (6890, 3) and smpl.shapedirs.shape == (6890, 3, 10)
    assert smpl.posedirs.shape == (6890, 3, 207) and smpl.J_regressor.shape == (24, 6890)
    assert smpl.weights.shape == (6890, 24) and smpl.faces.shape == (13776, 3)
    assert smpl.hands_components is None
    raw = _raw(files["smpl_npz"])
    for name, key in [("v_template", "v_template"), ("shapedirs", "shapedirs"),
                      ("posedirs", "posedirs"), ("J_regressor", "J_regressor"),
                      ("weights", "weights"), ("faces", "f")]:
        np.testing.assert_array_equal(np.asarray(getattr(smpl, name)), raw[key].astype(np.asarray(getattr(smpl, name)).dtype))
        np.testing.assert_array_equal(np.asarray(getattr(smpl, name)), np.asarray(getattr(m_npz, name)))
    np.testing.assert_allclose(np.asarray(smpl.weights).sum(1), 1.0, atol=1e-5)


def test_load_mano(files, mano):
    m_npz = bm.load_body_model(files["mano_npz"])
    assert mano.kind == m_npz.kind == "mano" and mano.parents == MANO_PARENTS
    assert mano.v_template.shape == (778, 3) and mano.posedirs.shape == (778, 3, 135)
    assert mano.faces.shape == (1538, 3) and mano.hands_components.shape == (45, 45)
    assert mano.hands_mean.shape == (45,)
    np.testing.assert_array_equal(np.asarray(mano.hands_components), np.asarray(m_npz.hands_components))


def test_unpickler_maps_legacy_module_paths():
    import io
    u = bmio._BodyModelUnpickler(io.BytesIO(b""), encoding="latin1")
    import scipy.sparse
    assert u.find_class("scipy.sparse.csc", "csc_matrix") is scipy.sparse.csc_matrix
    assert u.find_class("scipy.sparse.csr", "csr_matrix") is scipy.sparse.csr_matrix
    assert u.find_class("numpy.core.multiarray", "_reconstruct") is np._core.multiarray._reconstruct
    assert u.find_class("chumpy.reordering", "Select") is bmio._ChumpyStub


def test_csr_and_dense_regressor_accepted(tmp_path, files):
    import scipy.sparse
    with open(files["mano_pkl"], "rb") as fh:
        d = bmio._BodyModelUnpickler(fh, encoding="latin1").load()
    d["J_regressor"] = scipy.sparse.csr_matrix(d["J_regressor"])
    d["shapedirs"] = np.asarray(d["shapedirs"].state["x"])
    d["weights"] = d["weights"].state["x"]
    d["kintree_table"] = d["kintree_table"].astype(np.int64)  # root stored as 4294967295 in int64
    p = tmp_path / "csr.pkl"
    with open(p, "wb") as fh:
        pickle.dump(d, fh, protocol=2)
    m = bm.load_body_model(p)
    ref = bm.load_body_model(files["mano_pkl"])
    assert m.parents == MANO_PARENTS
    np.testing.assert_array_equal(np.asarray(m.J_regressor), np.asarray(ref.J_regressor))


# ---------------------------------------------------------------------------- errors

def _npz_without(tmp_path, src, key=None, replace=None):
    raw = dict(np.load(src))
    if key is not None:
        del raw[key]
    if replace is not None:
        raw.update(replace)
    p = tmp_path / "broken.npz"
    np.savez(p, **raw)
    return p


def test_missing_key_is_named(tmp_path, files):
    p = _npz_without(tmp_path, files["mano_npz"], key="posedirs")
    with pytest.raises(ValueError, match=r"broken\.npz.*posedirs"):
        bm.load_body_model(p)
    p = _npz_without(tmp_path, files["mano_npz"], key="hands_mean")
    with pytest.raises(ValueError, match="hands_mean"):
        bm.load_body_model(p, kind="mano")


def test_wrong_shape_is_named(tmp_path, files):
    raw = np.load(files["mano_npz"])
    p = _npz_without(tmp_path, files["mano_npz"], replace={"weights": raw["weights"][:-1]})
    with pytest.raises(ValueError, match=r"broken\.npz.*'weights'.*\(777, 16\).*\(778, 16\)"):
        bm.load_body_model(p)
    p = _npz_without(tmp_path, files["mano_npz"], replace={"posedirs": raw["posedirs"][..., :-9]})
    with pytest.raises(ValueError, match=r"'posedirs'.*expected \(778, 3, 135\)"):
        bm.load_body_model(p)


def test_bad_files(tmp_path):
    p = tmp_path / "list.pkl"
    p.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(ValueError, match="list.pkl"):
        bm.load_body_model(p)
    p = tmp_path / "trunc.pkl"
    p.write_bytes(pickle.dumps({"v_template": np.zeros((3, 3))})[:20])
    with pytest.raises(ValueError, match="trunc.pkl"):
        bm.load_body_model(p)
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        bm.load_body_model(tmp_path / "nope.pkl")


def test_chumpy_expression_without_value_is_rejected(tmp_path, files):
    with open(files["mano_pkl"], "rb") as fh:
        d = bmio._BodyModelUnpickler(fh, encoding="latin1").load()
    stub = bmio._ChumpyStub()
    stub.__setstate__({"a": 1})
    d["shapedirs"] = stub
    # Re-pickle with the stub recorded as a chumpy class.
    from posebert_jax.data import synthetic_models as sm
    bmio._ChumpyStub.__module__, old = "chumpy.ch", bmio._ChumpyStub.__module__
    bmio._ChumpyStub.__qualname__, oldq = "Ch", bmio._ChumpyStub.__qualname__
    try:
        with sm._fake_chumpy_module():
            import sys
            sys.modules["chumpy.ch"].Ch = bmio._ChumpyStub
            data = pickle.dumps(d, protocol=2)
    finally:
        bmio._ChumpyStub.__module__, bmio._ChumpyStub.__qualname__ = old, oldq
    p = tmp_path / "expr.pkl"
    p.write_bytes(data)
    with pytest.raises(ValueError, match="shapedirs.*chumpy"):
        bm.load_body_model(p)


# ---------------------------------------------------------------------------- LBS

def test_identity_pose_gives_rest(smpl, files):
    raw = _raw(files["smpl_npz"])
    eye = np.broadcast_to(np.eye(3), (24, 3, 3))
    v, j = bm.lbs(smpl, np.zeros(10), eye)
    np.testing.assert_allclose(np.asarray(v), raw["v_template"], atol=1e-6)
    np.testing.assert_allclose(np.asarray(j), raw["J_regressor"] @ raw["v_template"], atol=1e-6)
    # With a shape but no pose: the shape-blended rest mesh and its regressed joints.
    betas = np.linspace(-1.5, 1.5, 10)
    v, j = bm.lbs(smpl, betas, eye)
    v_ref = raw["v_template"] + raw["shapedirs"] @ betas
    np.testing.assert_allclose(np.asarray(v), v_ref, atol=2e-6)
    np.testing.assert_allclose(np.asarray(j), raw["J_regressor"] @ v_ref, atol=2e-6)
    np.testing.assert_allclose(np.asarray(bm.rest_joints(smpl, betas)), raw["J_regressor"] @ v_ref, atol=2e-6)


def test_lbs_matches_numpy_reference(smpl, files):
    raw = _raw(files["smpl_npz"])
    rng = np.random.default_rng(0)
    betas = rng.normal(size=(3, 10))
    rotvecs = rng.normal(scale=0.6, size=(3, 24, 3))
    rotmats = Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_matrix().reshape(3, 24, 3, 3)
    v, j = jax.jit(bm.lbs)(smpl, betas, rotmats)
    assert v.shape == (3, 6890, 3) and j.shape == (3, 24, 3)
    for b in range(3):
        v_ref, j_ref = ref_lbs(raw, betas[b], rotvecs[b])
        np.testing.assert_allclose(np.asarray(v[b]), v_ref, atol=2e-5)
        np.testing.assert_allclose(np.asarray(j[b]), j_ref, atol=2e-5)
    # Broadcasting: one shape for a (2, 3) batch of poses, and fewer betas than components.
    v2, j2 = bm.lbs(smpl, betas[0, :4], np.broadcast_to(rotmats, (2, 3, 24, 3, 3)))
    v_ref, j_ref = ref_lbs(raw, betas[0, :4], rotvecs[2])
    assert v2.shape == (2, 3, 6890, 3)
    np.testing.assert_allclose(np.asarray(v2[1, 2]), v_ref, atol=2e-5)
    np.testing.assert_allclose(np.asarray(j2[0, 2]), j_ref, atol=2e-5)


def test_lbs_grad_vmap_and_bad_inputs(smpl):
    rots = jnp.broadcast_to(jnp.eye(3), (24, 3, 3))

    def loss(betas):
        v, _ = bm.lbs(smpl, betas, rots)
        return jnp.sum(v ** 2)

    g = jax.grad(loss)(jnp.zeros(10))
    assert np.all(np.isfinite(np.asarray(g)))
    v = jax.vmap(bm.lbs, in_axes=(None, 0, None))(smpl, jnp.zeros((2, 10)), rots)[0]
    assert v.shape == (2, 6890, 3)
    with pytest.raises(ValueError, match="11 betas"):
        bm.lbs(smpl, jnp.zeros(11), rots)
    with pytest.raises(ValueError, match="rotmats"):
        bm.lbs(smpl, jnp.zeros(10), rots[:23])


def test_body_model_skeleton_fk_matches_lbs_joints(smpl):
    from posebert_jax.maths.kinematics import forward_kinematics
    rng = np.random.default_rng(3)
    betas = rng.normal(size=10).astype(np.float32)
    rotmats = Rotation.from_rotvec(rng.normal(scale=0.5, size=(24, 3))).as_matrix()
    skel = bm.body_model_skeleton(smpl, betas)
    assert skel.names == SMPL_JOINT_NAMES and skel.parents == SMPL_PARENTS
    _, pos = forward_kinematics(rotmats, skel.offsets, skel.parents)
    _, joints = bm.lbs(smpl, betas, rotmats)
    np.testing.assert_allclose(np.asarray(pos), np.asarray(joints), atol=2e-5)


def test_smpl_pose_to_rotmats():
    rv = np.random.default_rng(1).normal(size=(2, 72))
    R = bm.smpl_pose_to_rotmats(rv)
    np.testing.assert_allclose(np.asarray(R), Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(2, 24, 3, 3), atol=1e-5)


# ---------------------------------------------------------------------------- MANO

def test_mano_pca_vs_full(mano):
    rng = np.random.default_rng(2)
    comps = np.asarray(mano.hands_components, np.float64)
    mean = np.asarray(mano.hands_mean, np.float64)
    orient = rng.normal(scale=0.5, size=(4, 3))
    coeffs = rng.normal(scale=0.5, size=(4, 6))
    R_pca = bm.mano_pose_to_rotmats(mano, orient, coeffs)                         # 6 components
    full = coeffs @ comps[:6] + mean
    R_ref = Rotation.from_rotvec(np.concatenate([orient, full], 1).reshape(-1, 3)).as_matrix()
    np.testing.assert_allclose(np.asarray(R_pca), R_ref.reshape(4, 16, 3, 3), atol=1e-5)
    R_full = bm.mano_pose_to_rotmats(mano, orient, coeffs @ comps[:6], use_pca=False)
    np.testing.assert_allclose(np.asarray(R_full), np.asarray(R_pca), atol=1e-5)
    # Identity components: PCA coefficients are the axis-angle pose itself.
    eye_model = mano.replace(hands_components=jnp.eye(45))
    pose = rng.normal(scale=0.3, size=(4, 45))
    np.testing.assert_allclose(
        np.asarray(bm.mano_pose_to_rotmats(eye_model, orient, pose)),
        np.asarray(bm.mano_pose_to_rotmats(eye_model, orient, pose, use_pca=False)), atol=1e-6)
    with pytest.raises(ValueError, match="45"):
        bm.mano_pose_to_rotmats(mano, orient, coeffs, use_pca=False)


def test_mano_flat_hand_mean(mano):
    zeros = np.zeros((2, 45))
    orient = np.zeros((2, 3))
    R_flat = bm.mano_pose_to_rotmats(mano, orient, zeros, flat_hand_mean=True)
    np.testing.assert_allclose(np.asarray(R_flat), np.broadcast_to(np.eye(3), (2, 16, 3, 3)), atol=1e-6)
    R_mean = bm.mano_pose_to_rotmats(mano, orient, zeros)
    ref = Rotation.from_rotvec(np.asarray(mano.hands_mean, np.float64).reshape(15, 3)).as_matrix()
    np.testing.assert_allclose(np.asarray(R_mean[1, 1:]), ref, atol=1e-5)
    # flat_hand_mean=True with the mean added by hand is the default.
    R_same = bm.mano_pose_to_rotmats(mano, orient, zeros + np.asarray(mano.hands_mean), use_pca=False,
                                     flat_hand_mean=True)
    np.testing.assert_allclose(np.asarray(R_same), np.asarray(R_mean), atol=1e-6)


def test_mano_keypoints_and_forward(mano, files):
    raw = _raw(files["mano_npz"])
    rng = np.random.default_rng(4)
    betas, orient, coeffs = rng.normal(size=10), rng.normal(scale=0.3, size=3), rng.normal(scale=0.5, size=12)
    verts, kp = jax.jit(bm.mano, static_argnames=("use_pca", "flat_hand_mean"))(mano, betas, orient, coeffs)
    assert kp.shape == (21, 3) and len(MANO_KEYPOINT_NAMES) == 21
    full = coeffs @ raw["hands_components"][:12] + raw["hands_mean"]
    v_ref, j_ref = ref_lbs(raw, betas, np.concatenate([orient, full]).reshape(16, 3))
    np.testing.assert_allclose(np.asarray(verts), v_ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(kp[:16]), j_ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(kp[16:]), v_ref[[744, 320, 443, 554, 671]], atol=1e-5)
    # On the synthetic hand the tip vertices really are the finger ends: each tip is further
    # from the wrist than its finger's last joint, and at the rest pose roughly along the finger.
    rest_kp = np.asarray(bm.mano_keypoints(mano.v_template, bm.regress_joints(mano, mano.v_template)))
    for tip, last in [(16, 15), (17, 3), (18, 6), (19, 12), (20, 9)]:
        assert np.linalg.norm(rest_kp[tip] - rest_kp[0]) > np.linalg.norm(rest_kp[last] - rest_kp[0])
        assert 0.005 < np.linalg.norm(rest_kp[tip] - rest_kp[last]) < 0.04
    op = [MANO_KEYPOINT_NAMES[i] for i in MANO_KEYPOINTS_TO_OPENPOSE]
    assert op[:5] == ["wrist", "thumb1", "thumb2", "thumb3", "thumb_tip"] and op[-1] == "pinky_tip"


# ---------------------------------------------------------------------------- CLI

def test_data_prep_cli(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("make_synthetic_models",
                                                  REPO / "data_prep" / "make_synthetic_models.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.main(["--out", str(tmp_path), "--only", "mano"])
    assert sorted(Path(p).name for p in out) == ["MANO_RIGHT_SYNTHETIC.npz", "MANO_RIGHT_SYNTHETIC.pkl"]
    assert bm.load_body_model(out[0]).kind == "mano"
    with pytest.raises(SystemExit):
        mod.main(["--help"])
    assert "--out" in capsys.readouterr().out


def test_numpy_reader_and_rest_joints_match_the_jax_model(tmp_path):
    """The data side reads body-model files without JAX (body_model_io); its rest joints equal
    the JAX model's, with and without shape coefficients."""
    path = tmp_path / "smpl.pkl"
    write_synthetic_smpl(path)
    arrays = bmio.read_body_model(path)
    model = bm.load_body_model(path)
    assert arrays["parents"] == model.parents and arrays["kind"] == model.kind == "smpl"
    np.testing.assert_allclose(arrays["v_template"], np.asarray(model.v_template), rtol=1e-6)
    betas = np.linspace(-1.0, 1.0, 10)
    for b in (None, betas):
        ref = np.asarray(bm.rest_joints(model, np.zeros(0) if b is None else b), np.float64)
        np.testing.assert_allclose(bmio.rest_joints_np(arrays, b), ref, atol=1e-5)
