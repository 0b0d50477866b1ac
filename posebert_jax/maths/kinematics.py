"""Forward kinematics over any kinematic tree (SMPL, MANO, BVH/ASF skeletons).

A tree is static data: `parents` is a tuple (parents[0] = -1, parents[j] < j), so under
`jax.jit` the traversal is unrolled once at trace time and the compiled program contains
no Python loop. Two traversals are offered (see `benchmarks/bench_fk.py` for the numbers):

* ``method="unrolled"``: one 3x3 matmul per joint, in joint order.
* ``method="levels"``: joints grouped by depth, one batched matmul per depth level.

Training side (JAX). Its NumPy twin for the data side is `np_rotations.forward_kinematics`
(also the home of the rest pose, `np_rotations.rest_positions`).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["forward_kinematics", "positions_root_at_origin", "validate_parents", "joint_depths",
           "tree_levels", "DEFAULT_FK_METHOD", "FK_METHODS"]

FK_METHODS = ("unrolled", "levels")
# Unrolled: the faster forward pass on CPU for the SMPL and LAFAN1 trees in every batch shape
# benchmarks/bench_fk.py times (value_and_grad is a tie); re-run it on GPU before changing this.
DEFAULT_FK_METHOD = "unrolled"


def validate_parents(parents) -> tuple[int, ...]:
    """Return `parents` as a tuple of ints; ValueError unless parents[0] == -1 and 0 <= parents[j] < j."""
    try:
        parents = tuple(int(p) for p in parents)
    except TypeError as e:  # e.g. a traced array: the tree must be static
        raise ValueError("kinematics: parents must be a static sequence of ints (a tuple), not a "
                         f"traced array ({e})") from None
    if not parents:
        raise ValueError("kinematics: parents is empty (need at least the root joint)")
    if parents[0] != -1:
        raise ValueError(f"kinematics: parents[0] must be -1 (the root), got {parents[0]}")
    for j, p in enumerate(parents[1:], start=1):
        if not 0 <= p < j:
            raise ValueError(f"kinematics: joint {j} has parent {p}; every parent must precede "
                             "its child (0 <= parents[j] < j) and only joint 0 may be a root")
    return parents


@functools.lru_cache(maxsize=256)
def joint_depths(parents: tuple[int, ...]) -> tuple[int, ...]:
    """Depth of each joint (root = 0)."""
    parents = validate_parents(parents)
    depth = [0] * len(parents)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    return tuple(depth)


@functools.lru_cache(maxsize=256)
def tree_levels(parents: tuple[int, ...]):
    """Group joints by depth for the level-by-level traversal.

    Returns (levels, parent_pos, inverse): levels[d] = tuple of joints at depth d;
    parent_pos[d] = for each joint of level d (d >= 1), the position of its parent inside
    levels[d - 1]; inverse = for each joint j, its index in the concatenation of all levels.
    """
    depth = joint_depths(parents)
    levels = tuple(tuple(j for j in range(len(parents)) if depth[j] == d)
                   for d in range(max(depth) + 1))
    pos = {}
    for lvl in levels:
        for i, j in enumerate(lvl):
            pos[j] = i
    parent_pos = ((),) + tuple(tuple(pos[parents[j]] for j in lvl) for lvl in levels[1:])
    order = [j for lvl in levels for j in lvl]
    inverse = [0] * len(parents)
    for k, j in enumerate(order):
        inverse[j] = k
    return levels, parent_pos, tuple(inverse)


def _prepare(rotmats, offsets, parents, root_translation):
    parents = validate_parents(parents)
    rotmats = jnp.asarray(rotmats)
    offsets = jnp.asarray(offsets)
    J = len(parents)
    if rotmats.ndim < 3 or rotmats.shape[-3:] != (J, 3, 3):
        raise ValueError(f"kinematics.forward_kinematics: rotmats must have shape (..., {J}, 3, 3) "
                         f"for a {J}-joint tree, got {rotmats.shape}")
    if offsets.ndim < 2 or offsets.shape[-2:] != (J, 3):
        raise ValueError(f"kinematics.forward_kinematics: offsets must have shape ({J}, 3) (or "
                         f"(..., {J}, 3) broadcastable to the batch), got {offsets.shape}")
    dtype = jnp.result_type(rotmats.dtype, offsets.dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.float32
    rotmats, offsets = rotmats.astype(dtype), offsets.astype(dtype)
    root = offsets[..., 0, :]
    if root_translation is not None:
        root_translation = jnp.asarray(root_translation, dtype)
        if root_translation.ndim < 1 or root_translation.shape[-1] != 3:
            raise ValueError("kinematics.forward_kinematics: root_translation must have shape "
                             f"(..., 3), got {root_translation.shape}")
        root = root + root_translation
    batch = jnp.broadcast_shapes(rotmats.shape[:-3], offsets.shape[:-2], root.shape[:-1])
    return parents, rotmats, offsets, root, batch


def _fk_unrolled(rotmats, offsets, parents, root, batch):
    J = len(parents)
    rot_g = [None] * J
    pos = [None] * J
    rot_g[0] = jnp.broadcast_to(rotmats[..., 0, :, :], batch + (3, 3))
    pos[0] = jnp.broadcast_to(root, batch + (3,))
    for j in range(1, J):
        p = parents[j]
        rot_g[j] = rot_g[p] @ rotmats[..., j, :, :]
        pos[j] = pos[p] + jnp.einsum("...ab,...b->...a", rot_g[p], offsets[..., j, :])
    return jnp.stack(rot_g, axis=-3), jnp.stack(pos, axis=-2)


def _static_take(x, idx: tuple[int, ...], axis: int):
    """x[..., idx, ...] along `axis` for a static index tuple, built from slices.

    Runs of consecutive indices become one slice and repeats become a broadcast, so XLA sees
    slices + concatenate instead of a gather. (A gather feeding the batched dot also trips an
    XLA:CPU bug in jax 0.10.2 under jit(vmap(...)): "hlo verifier: Expected instruction to
    have shape equal to ...".)
    """
    axis = axis % x.ndim
    if idx == tuple(range(x.shape[axis])):
        return x
    pieces, k = [], 0
    while k < len(idx):
        start, n = idx[k], 1
        if k + 1 < len(idx) and idx[k + 1] == start:  # repeated index -> broadcast
            while k + n < len(idx) and idx[k + n] == start:
                n += 1
            one = jax.lax.slice_in_dim(x, start, start + 1, axis=axis)
            shape = list(one.shape)
            shape[axis] = n
            pieces.append(jnp.broadcast_to(one, tuple(shape)))
        else:  # consecutive run -> slice
            while k + n < len(idx) and idx[k + n] == start + n and idx[k + n] != idx[k + n - 1]:
                n += 1
            pieces.append(jax.lax.slice_in_dim(x, start, start + n, axis=axis))
        k += n
    return pieces[0] if len(pieces) == 1 else jnp.concatenate(pieces, axis=axis)


def _fk_levels(rotmats, offsets, parents, root, batch):
    levels, parent_pos, inverse = tree_levels(parents)
    g_prev = jnp.broadcast_to(rotmats[..., :1, :, :], batch + (1, 3, 3))
    p_prev = jnp.broadcast_to(root[..., None, :], batch + (1, 3))
    rot_out, pos_out = [g_prev], [p_prev]
    for lvl, ppos in zip(levels[1:], parent_pos[1:]):
        r_loc = _static_take(rotmats, lvl, -3)
        off = _static_take(offsets, lvl, -2)
        g_par = _static_take(g_prev, ppos, -3)
        p_par = _static_take(p_prev, ppos, -2)
        g_prev = g_par @ r_loc  # one batched matmul for the whole level
        p_prev = p_par + jnp.einsum("...ab,...b->...a", g_par, off)
        rot_out.append(g_prev)
        pos_out.append(p_prev)
    rot_all = jnp.concatenate(rot_out, axis=-3)
    pos_all = jnp.concatenate(pos_out, axis=-2)
    # Back to joint order.
    return _static_take(rot_all, inverse, -3), _static_take(pos_all, inverse, -2)


def forward_kinematics(rotmats, offsets, parents, root_translation=None, *, method: str | None = None):
    """Local joint rotations -> global rotations and joint positions.

    Args:
      rotmats: (..., J, 3, 3) local rotation of each joint relative to its parent.
      offsets: (J, 3) rest offset of each joint from its parent (offsets[0] is the root's rest
        position); (..., J, 3) broadcastable to the batch is accepted too (e.g. per-subject
        rest joints from a body model's shape blend).
      parents: static sequence of J ints (tuple), parents[0] = -1, parents[j] < j.
      root_translation: optional (..., 3), added to offsets[0].
      method: "unrolled" (one matmul per joint) or "levels" (one batched matmul per depth);
        None = DEFAULT_FK_METHOD (the faster one measured by benchmarks/bench_fk.py).

    Returns:
      global_rotmats (..., J, 3, 3): G[0] = R[0], G[j] = G[parents[j]] @ R[j];
      positions (..., J, 3): P[0] = offsets[0] + root_translation,
        P[j] = P[parents[j]] + G[parents[j]] @ offsets[j].
    Works under jit (parents must be static), vmap and grad.
    """
    method = DEFAULT_FK_METHOD if method is None else method
    if method not in FK_METHODS:
        raise ValueError(f"kinematics.forward_kinematics: method must be one of {FK_METHODS}, "
                         f"got {method!r}")
    parents, rotmats, offsets, root, batch = _prepare(rotmats, offsets, parents, root_translation)
    fn = _fk_unrolled if method == "unrolled" else _fk_levels
    if len(batch) <= 1:
        return fn(rotmats, offsets, parents, root, batch)
    # Several batch dims: flatten them to one, so XLA sees one layout for every batch shape
    # (also a little faster for the level variant, and a second guard against the XLA:CPU
    # dot/gather bug described in _static_take).
    J, n = len(parents), int(np.prod(batch))
    rotmats = jnp.broadcast_to(rotmats, batch + (J, 3, 3)).reshape(n, J, 3, 3)
    if offsets.ndim > 2:
        offsets = jnp.broadcast_to(offsets, batch + (J, 3)).reshape(n, J, 3)
    root = jnp.broadcast_to(root, batch + (3,)).reshape(n, 3)
    rot_g, pos = fn(rotmats, offsets, parents, root, (n,))
    return rot_g.reshape(batch + (J, 3, 3)), pos.reshape(batch + (J, 3))


def positions_root_at_origin(rotmats, skeleton):
    """(..., J, 3, 3) local rotations -> (..., J, 3) joint positions of `skeleton` with the root
    at the origin (its orientation kept, its translation dropped): what MPJPE compares and
    the position loss fits."""
    offsets = jnp.asarray(skeleton.offsets, jnp.float32).at[0].set(0.0)
    return forward_kinematics(rotmats, offsets, skeleton.parents)[1]
