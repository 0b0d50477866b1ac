"""SMPL / MANO body models: the JAX BodyModel and linear blend skinning (LBS).

Loading (`load_body_model`, through `formats.body_model_io`, which has no JAX) reads the official
SMPL / MANO `.pkl` files (latin1 pickles written by Python 2, whose arrays may be chumpy `Ch`
objects or scipy sparse matrices) without chumpy installed, and `.npz` files holding the same
keys:

    v_template (V, 3)          rest (template) vertices
    shapedirs  (V, 3, B)       shape blend shapes (B betas; 10 for SMPL/MANO, 300 for SMPL 1.1)
    posedirs   (V, 3, 9(J-1))  pose blend shapes (207 for SMPL, 135 for MANO)
    J_regressor (J, V)         joint regressor (often scipy sparse in the .pkl)
    weights    (V, J)          skinning weights
    kintree_table (2, J)       row 0 = parents (parents[0] is 4294967295 or -1: root)
    f          (F, 3)          triangle faces
    MANO only: hands_components (45, 45) (rows = PCA components of the 15x3 finger pose),
               hands_mean (45,)

The maths (`shape_blend`, `regress_joints`, `lbs`) are pure jnp functions with any leading batch
dimensions, jit/vmap/grad-safe; `BodyModel` is a pytree (its `parents` and `kind` are static).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from posebert_jax.formats.body_model_io import MANO_KEYS, BodyModelFormatError, read_body_model
from posebert_jax.maths.kinematics import forward_kinematics
from posebert_jax.maths.rotations import rotvec_to_rotmat
from posebert_jax.maths.skeleton import (MANO_JOINT_NAMES, MANO_PARENTS, SMPL_JOINT_NAMES,
                                         SMPL_PARENTS, Skeleton, offsets_from_joints)

__all__ = [
    "BodyModel", "BodyModelFormatError", "load_body_model", "shape_blend", "regress_joints",
    "rest_joints", "pose_blend", "lbs", "smpl_pose_to_rotmats", "mano_pose_to_rotmats",
    "mano_keypoints", "mano", "body_model_skeleton", "MANO_FINGERTIP_VERTEX_IDS",
]

# Fingertip vertices of the MANO mesh (same ids for the right and the left hand: MANO_LEFT is a
# mirror with the same topology), in the order of MANO_KEYPOINT_NAMES[16:]:
# thumb, index, middle, ring, pinky.
MANO_FINGERTIP_VERTEX_IDS: tuple[int, ...] = (744, 320, 443, 554, 671)


@struct.dataclass
class BodyModel:
    """An SMPL-family body model as a pytree of jnp arrays.

    V vertices, J joints, B shape components, P = 9 (J - 1) pose-blend components, F faces.
    `parents` (J,) and `kind` ("smpl", "mano" or None) are static (part of the tree structure),
    so a jitted function taking a BodyModel recompiles only for a different tree.
    """
    v_template: jax.Array     # (V, 3)
    shapedirs: jax.Array      # (V, 3, B)
    posedirs: jax.Array       # (V, 3, P)
    J_regressor: jax.Array    # (J, V) dense
    weights: jax.Array        # (V, J)
    faces: jax.Array          # (F, 3) int32
    parents: tuple[int, ...] = struct.field(pytree_node=False, default=())
    kind: str | None = struct.field(pytree_node=False, default=None)
    hands_components: jax.Array | None = None  # (45, 45) MANO only: rows are PCA components
    hands_mean: jax.Array | None = None        # (45,) MANO only: mean finger pose (axis-angle)

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[-1]

    @property
    def joint_names(self) -> tuple[str, ...]:
        if self.kind == "smpl" and self.parents == SMPL_PARENTS:
            return SMPL_JOINT_NAMES
        if self.kind == "mano" and self.parents == MANO_PARENTS:
            return MANO_JOINT_NAMES
        return tuple(f"joint{j}" for j in range(self.num_joints))


# --------------------------------------------------------------------------------------------
# Loading (the file formats are read by body_model_io, in NumPy)

def load_body_model(path, *, dtype=jnp.float32, kind: str | None = None) -> BodyModel:
    """Load an SMPL-family model (.pkl as distributed, or .npz with the same keys) as a BodyModel
    of `dtype` jnp arrays; see `body_model_io.read_body_model` for the formats, the inference of
    `kind` and the errors (BodyModelFormatError naming the file and the key / shape)."""
    a = read_body_model(path, kind=kind)
    hands = ({k: jnp.asarray(a[k], dtype) for k in MANO_KEYS} if a["kind"] == "mano" else {})
    return BodyModel(
        v_template=jnp.asarray(a["v_template"], dtype),
        shapedirs=jnp.asarray(a["shapedirs"], dtype),
        posedirs=jnp.asarray(a["posedirs"], dtype),
        J_regressor=jnp.asarray(a["J_regressor"], dtype),
        weights=jnp.asarray(a["weights"], dtype),
        faces=jnp.asarray(a["faces"]),
        parents=a["parents"],
        kind=a["kind"],
        **hands,
    )


# --------------------------------------------------------------------------------------------
# Maths

def shape_blend(model: BodyModel, betas) -> jax.Array:
    """Rest vertices of a body shape: v_template + shapedirs[..., :n] @ betas.

    betas (..., n) with n <= B (missing components are zero) -> vertices (..., V, 3).
    """
    betas = jnp.asarray(betas, model.v_template.dtype)
    n = betas.shape[-1]
    if n > model.num_betas:
        raise ValueError(f"shape_blend: {n} betas given but the model has {model.num_betas} "
                         "shape components")
    return model.v_template + jnp.einsum("vcb,...b->...vc", model.shapedirs[..., :n], betas)


def regress_joints(model: BodyModel, vertices) -> jax.Array:
    """Joint regression: vertices (..., V, 3) -> joints (..., J, 3) = J_regressor @ vertices."""
    return jnp.einsum("jv,...vc->...jc", model.J_regressor, vertices)


def rest_joints(model: BodyModel, betas) -> jax.Array:
    """betas (..., n) -> rest joint positions (..., J, 3) of that shape."""
    return regress_joints(model, shape_blend(model, betas))


def pose_blend(model: BodyModel, rotmats) -> jax.Array:
    """Pose-corrective offsets: (R[1:] - I) flattened (row-major, joint by joint) @ posedirs.

    rotmats (..., J, 3, 3) local -> offsets (..., V, 3).
    """
    eye = jnp.eye(3, dtype=rotmats.dtype)
    feat = (rotmats[..., 1:, :, :] - eye).reshape(*rotmats.shape[:-3], -1)  # (..., 9 (J-1))
    return jnp.einsum("vcp,...p->...vc", model.posedirs, feat)


def _offsets(joints, parents):
    """Rest joints (..., J, 3) -> offsets from each parent (..., J, 3); offsets[0] = joints[0]."""
    parent_pos = jnp.take(joints, jnp.asarray(parents[1:]), axis=-2)
    return jnp.concatenate([joints[..., :1, :], joints[..., 1:, :] - parent_pos], axis=-2)


def lbs(model: BodyModel, betas, rotmats):
    """Linear blend skinning (no global translation).

    Args:
      model: BodyModel.
      betas: (..., n) shape coefficients, n <= model.num_betas (broadcast against rotmats' batch).
      rotmats: (..., J, 3, 3) local joint rotations (joint 0 = global orientation).
    Returns:
      vertices (..., V, 3), joints (..., J, 3): posed, with the root joint at its rest position.
    """
    rotmats = jnp.asarray(rotmats, model.v_template.dtype)
    if rotmats.shape[-3:] != (model.num_joints, 3, 3):
        raise ValueError(f"lbs: rotmats must be (..., {model.num_joints}, 3, 3), "
                         f"got {rotmats.shape}")
    v_shaped = shape_blend(model, betas)                      # (..., V, 3)
    j_rest = regress_joints(model, v_shaped)                  # (..., J, 3)
    v_posed = v_shaped + pose_blend(model, rotmats)           # (..., V, 3)
    # Betas make the rest skeleton per-sample: forward_kinematics takes (..., J, 3) offsets.
    g_rot, g_pos = forward_kinematics(rotmats, _offsets(j_rest, model.parents), model.parents)
    # Each joint's skinning transform maps rest space to posed space: x -> G_j x + t_j with
    # t_j = p_j - G_j J_j (the rest joint goes to its posed position).
    t = g_pos - jnp.einsum("...jab,...jb->...ja", g_rot, jnp.broadcast_to(j_rest, g_pos.shape))
    w_rot = jnp.einsum("vj,...jab->...vab", model.weights, g_rot)   # (..., V, 3, 3)
    w_t = jnp.einsum("vj,...ja->...va", model.weights, t)           # (..., V, 3)
    vertices = jnp.einsum("...vab,...vb->...va", w_rot, v_posed) + w_t
    return vertices, g_pos


def smpl_pose_to_rotmats(pose) -> jax.Array:
    """SMPL axis-angle pose (..., 3 J) (e.g. 72 values: root then 23 joints) -> (..., J, 3, 3)."""
    pose = jnp.asarray(pose)
    if pose.shape[-1] % 3:
        raise ValueError(f"smpl_pose_to_rotmats: last dim must be 3 J, got {pose.shape}")
    return rotvec_to_rotmat(pose.reshape(*pose.shape[:-1], -1, 3))


def mano_pose_to_rotmats(model: BodyModel, global_orient, hand_pose, *, use_pca: bool = True,
                         flat_hand_mean: bool = False) -> jax.Array:
    """MANO pose parameters -> local rotations (..., 16, 3, 3).

    Args:
      global_orient: (..., 3) axis-angle of the wrist (joint 0).
      hand_pose: (..., k) PCA coefficients (k <= 45, the first k rows of hands_components)
        when use_pca, else (..., 45) axis-angle of joints 1-15 (MANO joint order).
      flat_hand_mean: False (MANO's default) adds hands_mean to the finger pose, so zeros give the
        mean (relaxed) hand; True leaves it out, so zeros give the flat template hand.
    """
    if model.hands_components is None or model.hands_mean is None:
        raise ValueError("mano_pose_to_rotmats: the model has no hands_components/hands_mean "
                         "(not MANO)")
    dt = model.v_template.dtype
    hand_pose = jnp.asarray(hand_pose, dt)
    global_orient = jnp.asarray(global_orient, dt)
    n_full = model.hands_mean.shape[-1]
    k = hand_pose.shape[-1]
    if use_pca:
        if k > model.hands_components.shape[0]:
            raise ValueError(f"mano_pose_to_rotmats: {k} PCA coefficients given, the model has "
                             f"{model.hands_components.shape[0]} components")
        full = hand_pose @ model.hands_components[:k]
    else:
        if k != n_full:
            raise ValueError(f"mano_pose_to_rotmats: use_pca=False needs (..., {n_full}) "
                             f"axis-angle, got {hand_pose.shape}")
        full = hand_pose
    if not flat_hand_mean:
        full = full + model.hands_mean
    batch = jnp.broadcast_shapes(global_orient.shape[:-1], full.shape[:-1])
    rotvecs = jnp.concatenate([jnp.broadcast_to(global_orient, batch + (3,)),
                               jnp.broadcast_to(full, batch + (n_full,))], axis=-1)
    return rotvec_to_rotmat(rotvecs.reshape(*batch, -1, 3))


def mano_keypoints(vertices, joints, tip_vertex_ids=MANO_FINGERTIP_VERTEX_IDS) -> jax.Array:
    """The 21 hand keypoints: 16 MANO joints then 5 fingertip vertices.

    vertices (..., 778, 3), joints (..., 16, 3) -> (..., 21, 3) in the order of
    skeleton.MANO_KEYPOINT_NAMES (tips: thumb, index, middle, ring, pinky; vertex ids 744, 320,
    443, 554, 671 by default). Use skeleton.MANO_KEYPOINTS_TO_OPENPOSE to reorder.
    """
    tips = jnp.take(vertices, jnp.asarray(tip_vertex_ids), axis=-2)
    return jnp.concatenate([joints, tips], axis=-2)


def mano(model: BodyModel, betas, global_orient, hand_pose, *, use_pca: bool = True,
         flat_hand_mean: bool = False):
    """MANO forward pass: -> vertices (..., V, 3), keypoints (..., 21, 3) (no translation)."""
    rotmats = mano_pose_to_rotmats(model, global_orient, hand_pose, use_pca=use_pca,
                                   flat_hand_mean=flat_hand_mean)
    vertices, joints = lbs(model, betas, rotmats)
    return vertices, mano_keypoints(vertices, joints)


def body_model_skeleton(model: BodyModel, betas=None, units: str = "m") -> Skeleton:
    """The model's kinematic tree as a `Skeleton` whose offsets are the rest joints of `betas`
    (zeros when None), so forward_kinematics on it gives lbs' joints."""
    betas = np.zeros((0,), np.float32) if betas is None else np.asarray(betas, np.float32)
    if betas.ndim != 1:
        raise ValueError(f"body_model_skeleton: betas must be (n,), got {betas.shape}")
    joints = np.asarray(rest_joints(model, betas), np.float64)
    return Skeleton(model.joint_names, model.parents,
                    offsets_from_joints(joints, model.parents), units)
