"""The shot camera: pose at a (fractional) frame, keyframes, and the pinhole model the AOVs, the
EXR header matrices and the USD cache share. Plain numpy; Mitsuba is not needed here."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraState:
    """A pinhole camera at one instant (thin-lens DOF only changes the beauty's rays).

    Attributes:
        origin, forward, up, right: world position and orthonormal axes (``right`` = image +x,
            ``up`` = image -y, ``forward`` = view axis).
        fov_x_deg: horizontal field of view.
        width, height: image size in pixels.
    """

    origin: np.ndarray
    forward: np.ndarray
    up: np.ndarray
    right: np.ndarray
    fov_x_deg: float
    width: int
    height: int
    near: float = 0.05
    far: float = 1000.0

    @staticmethod
    def look_at(position, target, up, fov_x_deg, width, height, near=0.05, far=1000.0) -> "CameraState":
        o = np.asarray(position, np.float64)
        f = np.asarray(target, np.float64) - o
        n = np.linalg.norm(f)
        if n < 1e-12:
            raise ValueError("camera: position and target coincide")
        f /= n
        r = np.cross(f, np.asarray(up, np.float64))
        if np.linalg.norm(r) < 1e-9:
            raise ValueError("camera: up vector is parallel to the view direction")
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        return CameraState(o, f, u, r, float(fov_x_deg), int(width), int(height), float(near), float(far))

    @property
    def tan_half_x(self) -> float:
        return math.tan(math.radians(self.fov_x_deg) / 2.0)

    @property
    def focal_px(self) -> float:
        """Focal length in pixels."""
        return 0.5 * self.width / self.tan_half_x

    def camera_coords(self, p: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> (right, up, depth) coordinates (..., 3); depth along the view axis."""
        d = np.asarray(p, np.float64) - self.origin
        return np.stack([d @ self.right, d @ self.up, d @ self.forward], axis=-1)

    def project(self, p: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> continuous pixel coordinates (..., 2): x right, y down, (0, 0) the
        top-left corner of the image."""
        c = self.camera_coords(p)
        z = np.where(np.abs(c[..., 2]) < 1e-12, 1e-12, c[..., 2])
        x = 0.5 * self.width + self.focal_px * c[..., 0] / z
        y = 0.5 * self.height - self.focal_px * c[..., 1] / z
        return np.stack([x, y], axis=-1)

    def camera_to_world(self) -> np.ndarray:
        """USD/OpenGL camera matrix (column vectors): looks down -Z, +X right, +Y up; the cache's
        ``/World/Camera`` transform, so render and cache share one camera."""
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = self.right, self.up, -self.forward, self.origin
        return m

    def world_to_camera(self) -> np.ndarray:
        """OpenEXR ``worldToCamera`` (Imath row vectors: ``p_cam = [p, 1] @ M``), camera looking down
        -Z with +X right and +Y up (the convention Nuke and Maya read)."""
        rot = np.stack([self.right, self.up, -self.forward], axis=1)   # columns: camera axes
        m = np.eye(4)
        m[:3, :3] = rot
        m[3, :3] = -self.origin @ rot
        return m

    def world_to_ndc(self) -> np.ndarray:
        """OpenEXR ``worldToNDC`` (row vectors, then divide by w): (0, 0) top-left and (1, 1)
        bottom-right of the display window; z/w is the camera depth's reciprocal mapping
        ``near -> 0``, ``far -> 1`` (OpenGL-style, in [0, 1])."""
        tx = self.tan_half_x
        ty = tx * self.height / self.width
        n, f = self.near, self.far
        # column-vector form acting on camera coords (x, y, z) with z = -depth
        p = np.array([[0.5 / tx, 0.0, -0.5, 0.0],
                      [0.0, -0.5 / ty, -0.5, 0.0],
                      [0.0, 0.0, -f / (f - n), -f * n / (f - n)],
                      [0.0, 0.0, -1.0, 0.0]])
        return self.world_to_camera() @ p.T


def fov_x_deg(focal_length_mm: float, sensor_width_mm: float) -> float:
    """Horizontal field of view of a focal length on a film back width."""
    return math.degrees(2.0 * math.atan(0.5 * sensor_width_mm / focal_length_mm))


def camera_pose(cam, frame: float) -> tuple[np.ndarray, np.ndarray]:
    """(position, target) of the shot camera at a (fractional) frame: keyframes interpolated
    linearly, held before the first and after the last key; no keys -> the static pose."""
    keys = sorted(cam.keyframes, key=lambda k: k.frame)
    if not keys:
        return np.asarray(cam.position, np.float64), np.asarray(cam.target, np.float64)
    fr = np.array([k.frame for k in keys], np.float64)
    pos = np.array([k.position for k in keys], np.float64)
    tgt = np.array([k.target for k in keys], np.float64)
    p = np.array([np.interp(frame, fr, pos[:, i]) for i in range(3)])
    t = np.array([np.interp(frame, fr, tgt[:, i]) for i in range(3)])
    return p, t


def camera_state(shot, frame: float) -> CameraState:
    """The :class:`CameraState` of ``shot`` at a (fractional) frame."""
    cam = shot.camera
    w, h = shot.render.resolution
    p, t = camera_pose(cam, frame)
    return CameraState.look_at(p, t, cam.up, fov_x_deg(cam.focal_length_mm, cam.sensor_width_mm), w, h,
                               cam.near_clip_m, cam.far_clip_m)


# ----------------------------------------------------------------------------- exposure
#: ISO 12232 saturation-based exposure: at EV100 a sensor saturates at 1.2 x 2^EV100 nits
#: (78 / (0.65 x 100) = 1.2): that luminance is a pixel value of 1.
SATURATION_NITS_AT_EV0 = 1.2


def ev100(cam) -> float | None:
    """The camera's EV100: ``ev100``, else ``log2(N^2 / t) - log2(ISO / 100)`` from ``f_stop``,
    ``shutter_s`` and ``iso``, else None (no exposure: the frame holds the sky's units)."""
    if cam.ev100 is not None:
        return float(cam.ev100)
    if cam.shutter_s is not None:
        return math.log2(cam.f_stop ** 2 / cam.shutter_s) - math.log2(cam.iso / 100.0)
    return None


def exposure_scale(cam) -> float:
    """What the render multiplies the sky's radiance units by: ``76 000 nits / (1.2 x 2^EV100)``
    (:data:`leafpipe.scene.lighting.LUX_PER_MITSUBA_UNIT` nits a unit), 1 without an exposure."""
    from leafpipe.scene.lighting import LUX_PER_MITSUBA_UNIT

    ev = ev100(cam)
    return 1.0 if ev is None else LUX_PER_MITSUBA_UNIT / (SATURATION_NITS_AT_EV0 * 2.0 ** ev)


def usd_exposure(cam) -> float:
    """The USD camera's ``exposure`` (log2 of what a nit becomes in the image): a UsdLux-lit render of
    the cache (its lights in nits and lux, :mod:`.lighting`) then shows the frame's pixel values."""
    from leafpipe.scene.lighting import LUX_PER_MITSUBA_UNIT

    return math.log2(exposure_scale(cam) / LUX_PER_MITSUBA_UNIT)
