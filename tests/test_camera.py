"""Tests for posebert_jax/models/camera.py: a hand case, the round trip, and agreement with the
NumPy training targets of data.representations."""
import math

import numpy as np

from posebert_jax.models.camera import camera_inverse, camera_project


def test_camera_inverse_hand_case_and_round_trip():
    # focal 1500 px, 1000x1000 image (half size 500); z = 3 -> nearness = log(1/3).
    p = np.array([0.5, -0.2, math.log(1 / 3)])
    np.testing.assert_allclose(np.asarray(camera_inverse(p, image_size=1000)),
                               [0.5 * 500 * 3 / 1500, -0.2 * 500 * 3 / 1500, 3.0], rtol=1e-6)
    xyz = np.array([[0.3, -0.1, 4.0], [-1.0, 0.5, 2.5]])
    back = camera_inverse(camera_project(xyz, focal=1000.0, image_size=(640, 480)),
                          focal=1000.0, image_size=(640, 480))
    np.testing.assert_allclose(np.asarray(back), xyz, rtol=1e-5)
    # The same convention as the training targets (non-square image: max(W, H) / 2).
    from posebert_jax.data.representations import translation_from_target, translation_target
    np.testing.assert_allclose(np.asarray(camera_project(xyz, image_size=(1024, 768))),
                               translation_target(xyz, image_size=(1024, 768)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(camera_inverse(p, image_size=(1024, 768))),
                               translation_from_target(p, image_size=(1024, 768)), rtol=1e-5)
