"""The paper's fixed pinhole camera in jnp: the translation branch's (x2d, y2d, nearness)
parameters <-> the camera-frame root position.

Focal length `focal` (pixels), principal point at the image centre, camera at the origin looking
down +z; both image axes are normalised by half the longer image side, so
x2d = focal * x / z / (max(W, H) / 2), likewise y2d, and nearness = log(1 / z). These are the jnp
twins of `data.representations.translation_target` / `translation_from_target`, which build the
training targets.
"""
from __future__ import annotations

import jax.numpy as jnp

from posebert_jax.config.sections import DEFAULT_FOCAL, DEFAULT_IMAGE_SIZE

__all__ = ["camera_inverse", "camera_project"]


def _image_half_side(image_size):
    """max(W, H) / 2 of image_size: W = H scalar or (W, H), in pixels."""
    return jnp.max(jnp.broadcast_to(jnp.asarray(image_size, jnp.float32), (2,))) / 2.0


def camera_inverse(transl_params, *, focal: float = DEFAULT_FOCAL, image_size=DEFAULT_IMAGE_SIZE):
    """(x2d, y2d, nearness) (..., 3) -> camera-frame root position (x, y, z) (..., 3).

    image_size: W = H scalar or (W, H) in pixels.
    """
    p = jnp.asarray(transl_params)
    z = jnp.exp(-p[..., 2:3])
    xy = p[..., :2] * (_image_half_side(image_size) / focal) * z
    return jnp.concatenate([xy, z], axis=-1)


def camera_project(xyz, *, focal: float = DEFAULT_FOCAL, image_size=DEFAULT_IMAGE_SIZE):
    """Inverse of `camera_inverse`: camera-frame (x, y, z > 0) (..., 3) -> (x2d, y2d, nearness)
    (..., 3)."""
    p = jnp.asarray(xyz)
    z = p[..., 2:3]
    uv = p[..., :2] / z * (focal / _image_half_side(image_size))
    return jnp.concatenate([uv, -jnp.log(z)], axis=-1)
