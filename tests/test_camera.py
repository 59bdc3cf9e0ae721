"""The one camera model shared by render and cache: conventions, projection, keyframes."""

import numpy as np
import pytest

from leafpipe.config.schema import Camera, CameraKey
from leafpipe.scene.camera import CameraState, camera_pose, fov_x_deg


def test_camera_to_world_usd_convention():
    cam = CameraState.look_at((0, 0, 5), (0, 0, 0), (0, 1, 0), 60.0, 64, 36)
    m = cam.camera_to_world()
    np.testing.assert_allclose(m[:3, 2], [0, 0, 1])      # camera looks down -Z
    np.testing.assert_allclose(m[:3, 0], [1, 0, 0])      # +X right
    np.testing.assert_allclose(m[:3, 3], [0, 0, 5])
    # inverse of the EXR worldToCamera (row-vector convention): p_cam = [p, 1] @ W2C
    np.testing.assert_allclose(cam.world_to_camera().T @ m, np.eye(4), atol=1e-12)


def test_projection_centre_and_edge():
    fov = fov_x_deg(50, 36)
    assert fov == pytest.approx(np.degrees(2 * np.arctan(18 / 50)))
    cam = CameraState.look_at((0, 0, 10), (0, 0, 0), (0, 1, 0), fov, 200, 100)
    np.testing.assert_allclose(cam.project(np.array([0.0, 0.0, 0.0])), [100, 50], atol=1e-9)
    edge = 10 * 18 / 50                                    # right edge of the horizontal field of view
    np.testing.assert_allclose(cam.project(np.array([edge, 0.0, 0.0])), [200, 50], atol=1e-9)
    assert cam.project(np.array([0.0, 1.0, 0.0]))[1] < 50  # world up is image up


def test_keyframes_interpolate_linearly():
    cam = Camera(keyframes=[CameraKey(frame=1, position=(0, 1, 10), target=(0, 1, 0)),
                            CameraKey(frame=11, position=(10, 1, 10), target=(0, 1, 0))])
    np.testing.assert_allclose(camera_pose(cam, 6)[0], [5, 1, 10])
    np.testing.assert_allclose(camera_pose(cam, 0)[0], [0, 1, 10])
    np.testing.assert_allclose(camera_pose(cam, 20)[0], [10, 1, 10])
