"""The shot camera: pose at a (fractional) frame, keyframes or a matchmove camera read from USD
(:mod:`.usdcamera`), and the pinhole model (with film-back offsets) the AOVs, the EXR header
matrices and the USD cache share. Plain numpy; Mitsuba is not needed here."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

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
    offset_x_px: float = 0.0        # principal point right of the image centre, pixels (film-back offset)
    offset_y_px: float = 0.0        # principal point above the image centre, pixels
    focal_length_mm: float = 0.0    # the lens, for depth of field (0: not given)
    f_stop: float = 0.0             # 0: a pinhole
    focus_distance: float = 0.0     # metres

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
    def aperture_radius_m(self) -> float:
        """The thin lens's aperture radius (focal length / (2 f-stop)), metres; 0 for a pinhole."""
        return self.focal_length_mm / 1000.0 / (2.0 * self.f_stop) if self.f_stop > 0 else 0.0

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
        x = 0.5 * self.width + self.offset_x_px + self.focal_px * c[..., 0] / z
        y = 0.5 * self.height - self.offset_y_px - self.focal_px * c[..., 1] / z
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
        ``near -> 0``, ``far -> 1`` (OpenGL-style, in [0, 1]); the film-back offsets shift the window."""
        tx = self.tan_half_x
        ty = tx * self.height / self.width
        n, f = self.near, self.far
        # column-vector form acting on camera coords (x, y, z) with z = -depth
        ox, oy = self.offset_x_px / self.width, self.offset_y_px / self.height
        p = np.array([[0.5 / tx, 0.0, -0.5 - ox, 0.0],
                      [0.0, -0.5 / ty, -0.5 + oy, 0.0],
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


def camera_state(shot, frame: float, base_dir=None) -> CameraState:
    """The :class:`CameraState` of ``shot`` at a (fractional) frame: from ``camera.usd`` (the file
    relative to ``base_dir``, the shot's folder; :mod:`.usdcamera`) when given, else from the
    YAML keys."""
    cam = shot.camera
    w, h = shot.render.resolution
    if cam.usd is not None:
        from leafpipe.scene.usdcamera import usd_camera

        return usd_camera_state(usd_camera(shot, base_dir), frame, w, h, shot.frames.rate)
    p, t = camera_pose(cam, frame)
    return replace(CameraState.look_at(p, t, cam.up, fov_x_deg(cam.focal_length_mm, cam.sensor_width_mm), w, h,
                                       cam.near_clip_m, cam.far_clip_m),
                   focal_length_mm=float(cam.focal_length_mm), f_stop=float(cam.f_stop),
                   focus_distance=float(cam.focus_distance_m))


def usd_camera_state(cam, frame: float, width: int, height: int, fps) -> CameraState:
    """The :class:`CameraState` of a :class:`leafpipe.scene.usdcamera.UsdCamera` at (fractional)
    shot ``frame`` (its module docstring: time codes, image fit, offsets)."""
    s = cam.sample(cam.time_code(frame, fps))
    m = s.camera_to_world
    px_per_mm = width / s.horizontal_aperture_mm
    return CameraState(origin=m[:3, 3].copy(), forward=-m[:3, 2], up=m[:3, 1].copy(), right=m[:3, 0].copy(),
                       fov_x_deg=fov_x_deg(s.focal_length_mm, s.horizontal_aperture_mm), width=int(width),
                       height=int(height), near=s.clipping[0], far=s.clipping[1],
                       offset_x_px=-s.horizontal_offset_mm * px_per_mm,
                       offset_y_px=-s.vertical_offset_mm * px_per_mm,
                       focal_length_mm=s.focal_length_mm, f_stop=s.f_stop, focus_distance=s.focus_distance)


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
