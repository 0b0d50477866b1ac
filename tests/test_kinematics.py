"""posebert_jax.maths.kinematics.forward_kinematics against an independent NumPy implementation."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from posebert_jax.maths import kinematics
from posebert_jax.maths.kinematics import FK_METHODS, tree_levels
from posebert_jax.maths.np_rotations import rest_positions

# Jitted (one compile per tree/shape is much cheaper on this CPU than eager op-by-op calls);
# test_bad_inputs_raise and test_jit_vmap_grad use the plain function.
forward_kinematics = jax.jit(kinematics.forward_kinematics, static_argnames=("parents", "method"))

LAFAN_PARENTS = (-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 12, 11, 14, 15, 16, 11, 18, 19, 20)


def numpy_fk(rotmats, offsets, parents, root_translation=None):
    """Reference: per-pose, per-joint loop with 4x4 homogeneous transforms (float64)."""
    rotmats = np.asarray(rotmats, np.float64)
    batch, J = rotmats.shape[:-3], rotmats.shape[-3]
    flat = rotmats.reshape(-1, J, 3, 3)
    offsets = np.asarray(offsets, np.float64)
    tr = (np.zeros((flat.shape[0], 3)) if root_translation is None
          else np.broadcast_to(np.asarray(root_translation, np.float64), batch + (3,)).reshape(-1, 3))
    G = np.zeros((flat.shape[0], J, 3, 3))
    P = np.zeros((flat.shape[0], J, 3))
    for b in range(flat.shape[0]):
        T = [None] * J
        for j in range(J):
            local = np.eye(4)
            local[:3, :3] = flat[b, j]
            local[:3, 3] = offsets[j] + (tr[b] if j == 0 else 0.0)
            T[j] = local if parents[j] < 0 else T[parents[j]] @ local
            G[b, j], P[b, j] = T[j][:3, :3], T[j][:3, 3]
    return G.reshape(batch + (J, 3, 3)), P.reshape(batch + (J, 3))


def random_tree(rng, J):
    return (-1,) + tuple(int(rng.integers(0, j)) for j in range(1, J))


def random_rotmats(shape, seed):
    n = int(np.prod(shape))
    return Rotation.random(n, random_state=seed).as_matrix().reshape(shape + (3, 3)).astype(np.float32)


@pytest.mark.parametrize("method", FK_METHODS)
@pytest.mark.parametrize("seed,J,batch", [(0, 1, (3,)), (1, 7, (4,)), (2, 15, (2, 3)), (3, 22, ())])
def test_fk_matches_numpy_on_random_trees(method, seed, J, batch):
    rng = np.random.default_rng(seed)
    parents = random_tree(rng, J)
    R = random_rotmats(batch + (J,), seed)
    offsets = rng.normal(size=(J, 3)).astype(np.float32)
    transl = rng.normal(size=batch + (3,)).astype(np.float32)
    G, P = forward_kinematics(R, offsets, parents, transl, method=method)
    G_ref, P_ref = numpy_fk(R, offsets, parents, transl)
    assert G.shape == batch + (J, 3, 3) and P.shape == batch + (J, 3)
    np.testing.assert_allclose(np.asarray(G), G_ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(P), P_ref, atol=1e-4)


@pytest.mark.parametrize("method", FK_METHODS)
def test_lafan_tree_and_no_translation(method):
    rng = np.random.default_rng(4)
    R = random_rotmats((5, 22), 4)
    offsets = rng.normal(size=(22, 3)).astype(np.float32) * 10
    G, P = forward_kinematics(R, offsets, LAFAN_PARENTS, method=method)
    G_ref, P_ref = numpy_fk(R, offsets, LAFAN_PARENTS)
    np.testing.assert_allclose(np.asarray(G), G_ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(P), P_ref, atol=1e-3)
    np.testing.assert_allclose(np.asarray(P[:, 0]), np.broadcast_to(offsets[0], (5, 3)), atol=1e-6)


def test_methods_agree_and_default():
    rng = np.random.default_rng(5)
    parents = random_tree(rng, 12)
    R = random_rotmats((6, 12), 5)
    off = rng.normal(size=(12, 3))
    a = forward_kinematics(R, off, parents, method="unrolled")
    b = forward_kinematics(R, off, parents, method="levels")
    c = forward_kinematics(R, off, parents)
    for x, y, z in zip(a, b, c):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5)
        np.testing.assert_allclose(np.asarray(x), np.asarray(z), atol=1e-5)
    assert kinematics.DEFAULT_FK_METHOD in FK_METHODS


def test_identity_pose_gives_cumulative_offsets():
    rng = np.random.default_rng(6)
    parents = random_tree(rng, 10)
    off = rng.normal(size=(10, 3)).astype(np.float32)
    want = np.zeros((10, 3))
    for j, p in enumerate(parents):  # cumulative offsets along the chain to the root
        want[j] = off[j] + (want[p] if p >= 0 else 0.0)
    eye = np.broadcast_to(np.eye(3, dtype=np.float32), (3, 10, 3, 3))
    for method in FK_METHODS:
        G, P = forward_kinematics(eye, off, parents, method=method)
        np.testing.assert_allclose(np.asarray(P), np.broadcast_to(want, (3, 10, 3)), atol=1e-5)
        np.testing.assert_allclose(np.asarray(G), eye, atol=1e-7)
    # the data side's NumPy rest pose agrees with the JAX FK of the identity pose
    np.testing.assert_allclose(rest_positions(off, parents), np.asarray(P[0]), atol=1e-5)


def test_root_translation_shifts_everything_and_root_rotation_rotates():
    rng = np.random.default_rng(7)
    parents = random_tree(rng, 8)
    off = rng.normal(size=(8, 3)).astype(np.float32)
    R = random_rotmats((8,), 7)
    t = np.array([1.0, -2.0, 3.0], np.float32)
    _, P0 = forward_kinematics(R, off, parents)
    _, P1 = forward_kinematics(R, off, parents, t)
    np.testing.assert_allclose(np.asarray(P1), np.asarray(P0) + t, atol=1e-5)
    # A global rotation Q of the root rotates the whole skeleton about the root position.
    Q = Rotation.random(random_state=8).as_matrix().astype(np.float32)
    R2 = R.copy()
    R2[0] = Q @ R[0]
    G2, P2 = forward_kinematics(R2, off, parents)
    np.testing.assert_allclose(np.asarray(P2) - off[0], (np.asarray(P0) - off[0]) @ Q.T, atol=1e-5)


def test_batched_offsets_broadcast():
    rng = np.random.default_rng(9)
    parents = random_tree(rng, 6)
    R = random_rotmats((4, 6), 9)
    off = rng.normal(size=(4, 6, 3)).astype(np.float32)  # per-sample rest offsets
    for method in FK_METHODS:
        G, P = forward_kinematics(R, off, parents, method=method)
        for b in range(4):
            Gr, Pr = numpy_fk(R[b], off[b], parents)
            np.testing.assert_allclose(np.asarray(P[b]), Pr, atol=1e-5)
            np.testing.assert_allclose(np.asarray(G[b]), Gr, atol=1e-5)
    # A single pose broadcast against per-sample offsets.
    _, P = forward_kinematics(R[0], off, parents)
    assert P.shape == (4, 6, 3)


@pytest.mark.parametrize("method", FK_METHODS)
def test_jit_vmap_grad(method):
    rng = np.random.default_rng(10)
    parents = random_tree(rng, 9)
    R = random_rotmats((2, 3, 9), 10)
    off = rng.normal(size=(9, 3)).astype(np.float32)
    t = rng.normal(size=(2, 3, 3)).astype(np.float32)
    want = numpy_fk(R, off, parents, t)[1]
    fk = jax.jit(kinematics.forward_kinematics, static_argnames=("parents", "method"))
    np.testing.assert_allclose(np.asarray(fk(R, off, parents, t, method=method)[1]), want, atol=1e-4)
    vm = jax.jit(jax.vmap(lambda r, tt: kinematics.forward_kinematics(r, off, parents, tt, method=method)[1]))
    np.testing.assert_allclose(np.asarray(vm(R, t)), want, atol=1e-4)

    def loss(r, o, tt):
        return jnp.sum(kinematics.forward_kinematics(r, o, parents, tt, method=method)[1] ** 2)

    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(jnp.asarray(R), jnp.asarray(off), jnp.asarray(t))
    for g in grads:
        assert np.isfinite(np.asarray(g)).all()
    # Gradient w.r.t. the root translation: d/dt sum |P|^2 = 2 sum_j P_j (all joints move with t).
    np.testing.assert_allclose(np.asarray(grads[2]), 2 * want.sum(-2), rtol=1e-4, atol=1e-3)


def test_float64_preserved():
    with jax.enable_x64(True):
        rng = np.random.default_rng(11)
        parents = random_tree(rng, 5)
        R = Rotation.random(5, random_state=11).as_matrix()
        off = rng.normal(size=(5, 3))
        for method in FK_METHODS:
            G, P = kinematics.forward_kinematics(R, off, parents, method=method)
            assert G.dtype == jnp.float64 and P.dtype == jnp.float64
            np.testing.assert_allclose(np.asarray(P), numpy_fk(R, off, parents)[1], atol=1e-12)


def test_tree_levels():
    levels, parent_pos, inverse = tree_levels(LAFAN_PARENTS)
    assert levels[0] == (0,) and levels[1] == (1, 5, 9)
    assert sorted(j for lvl in levels for j in lvl) == list(range(22))
    for d in range(1, len(levels)):
        for j, pp in zip(levels[d], parent_pos[d]):
            assert levels[d - 1][pp] == LAFAN_PARENTS[j]
    order = [j for lvl in levels for j in lvl]
    assert [order[k] for k in inverse] == list(range(22))


def test_bad_inputs_raise():
    R = np.broadcast_to(np.eye(3), (3, 3, 3))
    with pytest.raises(ValueError, match="parents"):
        kinematics.forward_kinematics(R, np.zeros((3, 3)), (0, 0, 1))
    with pytest.raises(ValueError, match="precede"):
        kinematics.forward_kinematics(R, np.zeros((3, 3)), (-1, 2, 0))
    with pytest.raises(ValueError, match="rotmats"):
        kinematics.forward_kinematics(R, np.zeros((3, 3)), (-1, 0))
    with pytest.raises(ValueError, match="offsets"):
        kinematics.forward_kinematics(R, np.zeros((3, 2)), (-1, 0, 1))
    with pytest.raises(ValueError, match="root_translation"):
        kinematics.forward_kinematics(R, np.zeros((3, 3)), (-1, 0, 1), np.zeros(2))
    with pytest.raises(ValueError, match="method"):
        kinematics.forward_kinematics(R, np.zeros((3, 3)), (-1, 0, 1), method="scan")
