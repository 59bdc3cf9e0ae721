"""The shot camera per frame, shared by the renderer and the USD cache so the two always agree.

Conventions: world Y up, metres. :func:`camera_to_world` returns the USD/OpenGL camera matrix (camera
looks down -Z, +X right, +Y up; column vectors, translation in the last column).
:func:`mitsuba_to_world` is the same pose in Mitsuba's sensor convention (looks down +Z, +X left),
i.e. the USD matrix times diag(-1, 1, -1, 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import Camera


@dataclass(frozen=True)
class CameraPose:
    """Camera at one (sub-)frame."""

    camera_to_world: np.ndarray   # (4,4) float64, USD convention (looks down -Z)
    focal_length_mm: float
    horizontal_aperture_mm: float
    vertical_aperture_mm: float
    near: float
    far: float
    f_stop: float
    focus_distance_m: float

    @property
    def fov_x_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.horizontal_aperture_mm / (2.0 * self.focal_length_mm)))

    @property
    def position(self) -> np.ndarray:
        return self.camera_to_world[:3, 3].copy()

    @property
    def world_to_camera(self) -> np.ndarray:
        return np.linalg.inv(self.camera_to_world)

    def mitsuba_to_world(self) -> np.ndarray:
        return self.camera_to_world @ np.diag([-1.0, 1.0, -1.0, 1.0])

    def projection(self, width: int, height: int) -> np.ndarray:
        """OpenGL-style projection to NDC in [-1, 1] (x right, y up), for ``worldToNDC``."""
        n, f = self.near, self.far
        tx = 2.0 * self.focal_length_mm / self.horizontal_aperture_mm
        ty = tx * width / height
        return np.array([[tx, 0, 0, 0], [0, ty, 0, 0],
                         [0, 0, -(f + n) / (f - n), -2 * f * n / (f - n)], [0, 0, -1, 0]], dtype=np.float64)

    def world_to_ndc(self, width: int, height: int) -> np.ndarray:
        return self.projection(width, height) @ self.world_to_camera

    def project(self, points: np.ndarray, width: int, height: int) -> np.ndarray:
        """World points (N,3) -> pixel coordinates (N,2), x right, y down, pixel centres at +0.5."""
        p = np.c_[points, np.ones(len(points))] @ self.world_to_ndc(width, height).T
        ndc = p[:, :2] / p[:, 3:4]
        return np.c_[(ndc[:, 0] + 1) * 0.5 * width, (1 - ndc[:, 1]) * 0.5 * height]


def look_at(position, target, up) -> np.ndarray:
    """USD-convention camera_to_world looking from ``position`` at ``target``."""
    p, t, u = (np.asarray(v, dtype=np.float64) for v in (position, target, up))
    back = p - t
    norm = np.linalg.norm(back)
    if norm < 1e-12:
        raise ValueError("camera position equals its target")
    back /= norm
    right = np.cross(u, back)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("camera up vector is parallel to the view direction")
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, true_up, back, p
    return m


def _keyed(cam: Camera, frame: float):
    keys = sorted(cam.keyframes, key=lambda k: k.frame)
    if not keys:
        return cam.position, cam.target
    if frame <= keys[0].frame:
        return keys[0].position, keys[0].target
    if frame >= keys[-1].frame:
        return keys[-1].position, keys[-1].target
    for a, b in zip(keys, keys[1:]):
        if a.frame <= frame <= b.frame:
            w = (frame - a.frame) / (b.frame - a.frame) if b.frame != a.frame else 0.0
            lerp = lambda x, y: tuple((1 - w) * np.asarray(x) + w * np.asarray(y))  # noqa: E731
            return lerp(a.position, b.position), lerp(a.target, b.target)
    return keys[-1].position, keys[-1].target


def camera_at(cam: Camera, frame: float, width: int, height: int) -> CameraPose:
    """The camera pose at a (possibly fractional) frame; keyframes interpolate linearly."""
    position, target = _keyed(cam, frame)
    return CameraPose(
        camera_to_world=look_at(position, target, cam.up),
        focal_length_mm=cam.focal_length_mm,
        horizontal_aperture_mm=cam.sensor_width_mm,
        vertical_aperture_mm=cam.sensor_width_mm * height / width,
        near=cam.near_clip_m, far=cam.far_clip_m, f_stop=cam.f_stop,
        focus_distance_m=cam.focus_distance_m)
