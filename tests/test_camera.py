"""Camera poses shared by render and cache: USD convention, projection, keyframes."""

import numpy as np
import pytest

from leafpipe.camera import camera_at, look_at
from leafpipe.config import Camera, CameraKey


def test_look_at_convention():
    m = look_at((0, 0, 5), (0, 0, 0), (0, 1, 0))
    np.testing.assert_allclose(m[:3, 2], [0, 0, 1])      # camera looks down -Z
    np.testing.assert_allclose(m[:3, 0], [1, 0, 0])      # +X right
    np.testing.assert_allclose(m[:3, 3], [0, 0, 5])


def test_projection_centre_and_edge():
    cam = Camera(position=(0, 0, 10), target=(0, 0, 0), focal_length_mm=50, sensor_width_mm=36)
    pose = camera_at(cam, 1, 200, 100)
    px = pose.project(np.array([[0.0, 0.0, 0.0]]), 200, 100)
    np.testing.assert_allclose(px, [[100, 50]], atol=1e-9)
    # a point at the right edge of the horizontal field of view: x = d * (aperture/2)/focal
    edge = 10 * 18 / 50
    np.testing.assert_allclose(pose.project(np.array([[edge, 0.0, 0.0]]), 200, 100), [[200, 50]], atol=1e-9)
    # y up in the world is up in the image (smaller row index)
    assert pose.project(np.array([[0.0, 1.0, 0.0]]), 200, 100)[0, 1] < 50
    assert pose.fov_x_deg == pytest.approx(np.degrees(2 * np.arctan(18 / 50)))


def test_keyframes_interpolate_linearly():
    cam = Camera(keyframes=[CameraKey(frame=1, position=(0, 1, 10), target=(0, 1, 0)),
                            CameraKey(frame=11, position=(10, 1, 10), target=(0, 1, 0))])
    np.testing.assert_allclose(camera_at(cam, 6, 64, 36).position, [5, 1, 10])
    np.testing.assert_allclose(camera_at(cam, 0, 64, 36).position, [0, 1, 10])
    np.testing.assert_allclose(camera_at(cam, 20, 64, 36).position, [10, 1, 10])


def test_mitsuba_convention_flips_x_and_z():
    pose = camera_at(Camera(position=(1, 2, 3), target=(1, 2, 0)), 1, 64, 36)
    m = pose.mitsuba_to_world()
    np.testing.assert_allclose(m[:3, 2], [0, 0, -1])     # Mitsuba looks down +Z (its forward)
    np.testing.assert_allclose(m[:3, 3], [1, 2, 3])
