"""A matchmove camera read from USD (``camera.usd: {file, prim}``): an animated ``UsdGeom.Camera``.

What is read, at every time the render or the cache asks for:

* the prim's local-to-world transform (``ComputeLocalToWorldTransform``: its own xform ops and
  every parent's composed; any rotation, roll included), translation scaled by the stage's
  ``metersPerUnit``; the axes are orthonormalised (a scale in the transform is dropped): the
  camera looks down its -Z with +Y up, as USD defines it;
* ``focalLength``, ``horizontalAperture``, ``verticalAperture``, ``horizontalApertureOffset``,
  ``verticalApertureOffset`` (millimetres, as every DCC writes them), ``focusDistance``,
  ``clippingRange`` (scene units, scaled to metres) and ``fStop`` (0: no depth of field).

Time: shot frame ``f`` (the shot's rate ``fps``) is the time code ``f * timeCodesPerSecond / fps``,
so a 24-code stage and a 24 fps shot share frame numbers. A fractional frame (a motion-blur
sub-frame, the next frame of the motion vectors) is USD's own value resolution between time
codes: linear interpolation of every attribute and xform op (Karma and usdview read the same),
holding the first and last samples outside them. The shot's frames themselves must lie within the
samples (:func:`check_usd_camera`, refused otherwise); only sub-frames past the ends and the frame
after the last (motion vectors) hold the end values.

Image fit: the horizontal aperture spans the image width (CameraUtil's "match horizontally"); the
vertical extent follows from the resolution (square pixels), so the vertical aperture only matters
where its aspect equals the resolution's (the cache writes it as read). The offsets shift the
principal point by ``-offset * width / horizontalAperture`` pixels (a positive
``horizontalApertureOffset`` moves the window right, the scene left), as ``Gf.Camera``'s frustum.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

LENS_ATTRS = ("focalLength", "horizontalAperture", "verticalAperture", "horizontalApertureOffset",
              "verticalApertureOffset", "clippingRange", "focusDistance", "fStop")


class UsdCameraError(ValueError):
    """A ``camera.usd`` that cannot be used; ``key`` is ``"file"`` or ``"prim"``."""

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key


@dataclass(frozen=True)
class UsdCameraSample:
    """The camera at one time code, in metres and millimetres."""

    camera_to_world: np.ndarray      # (4, 4) column vectors, orthonormal axes, looking down -Z
    focal_length_mm: float
    horizontal_aperture_mm: float
    vertical_aperture_mm: float
    horizontal_offset_mm: float
    vertical_offset_mm: float
    clipping: tuple[float, float]    # metres
    focus_distance: float            # metres
    f_stop: float


class UsdCamera:
    """An opened ``UsdGeom.Camera`` prim; :meth:`sample` evaluates it (cached); the render's
    camera of it: :func:`leafpipe.scene.camera.usd_camera_state`."""

    def __init__(self, path: Path, prim_path: str):
        from pxr import Usd, UsdGeom

        try:
            stage = Usd.Stage.Open(str(path), load=Usd.Stage.LoadAll)
        except Exception as e:  # noqa: BLE001 - pxr raises Tf.ErrorException
            raise UsdCameraError("file", f"cannot open USD file {str(path)!r}: {str(e).strip().splitlines()[-1]}") \
                from None
        prim = stage.GetPrimAtPath(prim_path) if prim_path.startswith("/") else Usd.Prim()
        if not prim:
            raise UsdCameraError("prim", f"no prim {prim_path!r} in {path.name}")
        if not prim.IsA(UsdGeom.Camera):
            raise UsdCameraError("prim", f"prim {prim_path!r} in {path.name} is a {prim.GetTypeName() or 'typeless prim'}, "
                                 "not a Camera")
        self.path, self.prim_path = path, prim_path
        self.camera = UsdGeom.Camera(prim)
        if self.camera.GetProjectionAttr().Get() != UsdGeom.Tokens.perspective:
            raise UsdCameraError("prim", f"camera {prim_path!r} is not perspective")
        self.tcps = float(stage.GetTimeCodesPerSecond())
        self.meters_per_unit = float(UsdGeom.GetStageMetersPerUnit(stage))
        self.times = _time_samples(prim)
        self._cache: dict[float, UsdCameraSample] = {}
        self._stage = stage        # keeps the prim alive

    def time_code(self, frame: float, fps) -> float:
        """The time code of shot frame ``frame`` at ``fps`` frames a second."""
        return float(frame) * self.tcps / float(Fraction(fps))

    def sample(self, time_code: float) -> UsdCameraSample:
        """The camera at ``time_code`` (USD's interpolation between samples)."""
        key = float(time_code)
        s = self._cache.get(key)
        if s is None:
            s = self._cache[key] = self._read(key)
        return s

    def _read(self, tc: float) -> UsdCameraSample:
        from pxr import Usd, UsdGeom

        t = Usd.TimeCode(tc)
        m = np.array(UsdGeom.Xformable(self.camera.GetPrim()).ComputeLocalToWorldTransform(t), np.float64).T
        c2w = orthonormal_camera(m, self.meters_per_unit)
        get = {a: self.camera.GetPrim().GetAttribute(a).Get(t) for a in LENS_ATTRS}
        near, far = (float(x) * self.meters_per_unit for x in get["clippingRange"])
        values = [float(get[a]) for a in LENS_ATTRS if a != "clippingRange"]
        if not all(math.isfinite(v) for v in values + [near, far]) or not np.all(np.isfinite(c2w)):
            raise UsdCameraError("prim", f"camera {self.prim_path!r} has a non-finite value at time code {tc:g}")
        focal, hap, vap, hoff, voff, focus, fstop = values
        return UsdCameraSample(c2w, focal, hap, vap, hoff, voff, (near, far), focus * self.meters_per_unit, fstop)


def orthonormal_camera(m: np.ndarray, meters_per_unit: float = 1.0) -> np.ndarray:
    """A column-vector camera-to-world matrix with its axes made orthonormal (Gram-Schmidt from the
    view axis -Z, then +Y) and its translation in metres."""
    back = m[:3, 2] / np.linalg.norm(m[:3, 2])
    up = m[:3, 1] - (m[:3, 1] @ back) * back
    up /= np.linalg.norm(up)
    right = np.cross(up, back)
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = right, up, back, m[:3, 3] * meters_per_unit
    return out


def _time_samples(prim) -> list[float]:
    """The time codes at which the camera's transform (its own ops and its parents') or lens has samples."""
    from pxr import UsdGeom

    times: set[float] = set()
    p = prim
    while p and not p.IsPseudoRoot():
        if p.IsA(UsdGeom.Xformable):
            times.update(UsdGeom.Xformable(p).GetTimeSamples())
        p = p.GetParent()
    for a in LENS_ATTRS:
        attr = prim.GetAttribute(a)
        if attr:
            times.update(attr.GetTimeSamples())
    return sorted(float(t) for t in times)


@functools.lru_cache(maxsize=8)
def _open(path: str, prim: str, mtime_ns: int, size: int) -> UsdCamera:
    return UsdCamera(Path(path), prim)


def usd_camera(shot, base_dir=None) -> UsdCamera:
    """The shot's ``camera.usd`` camera (the file relative to ``base_dir``), opened once per file version.

    Raises:
        UsdCameraError: the file is missing or unreadable, the prim missing or not a perspective camera.
    """
    spec = shot.camera.usd
    path = Path(spec.file)
    if not path.is_absolute():
        path = Path(base_dir or Path.cwd()) / path
    try:
        st = os.stat(path)
    except OSError:
        raise UsdCameraError("file", f"USD camera file {str(path)!r} not found") from None
    return _open(str(path), spec.prim, st.st_mtime_ns, st.st_size)


def check_usd_camera(loaded) -> None:
    """The pre-flight of ``camera.usd``: the file opens, the prim is a perspective camera, its values
    are finite and positive where they must be, and every frame of the shot lies within its time
    samples (module docstring). Raises the located :class:`leafpipe.errors.AssetError`."""
    from leafpipe.errors import located_error

    shot = loaded.shot
    if shot.camera.usd is None:
        return
    try:
        cam = usd_camera(shot, loaded.base_dir)
        fps = shot.frames.rate
        if cam.times:
            lo, hi = cam.time_code(shot.frames.start, fps), cam.time_code(shot.frames.end, fps)
            if lo < cam.times[0] - 1e-6 or hi > cam.times[-1] + 1e-6:
                raise UsdCameraError("prim", f"camera {cam.prim_path!r} has time samples {cam.times[0]:g}..{cam.times[-1]:g}, "
                                     f"the shot's frames {shot.frames.start}:{shot.frames.end} are time codes "
                                     f"{lo:g}..{hi:g} ({cam.tcps:g} codes/s, {float(fps):g} fps)")
        for tc in sorted({cam.time_code(f, fps) for f in (shot.frames.start, shot.frames.end)} | set(cam.times)):
            _check_sample(cam, cam.sample(tc), tc)
    except UsdCameraError as e:
        raise located_error(loaded, ("camera", "usd", e.key), str(e)) from None


def _check_sample(cam: UsdCamera, s: UsdCameraSample, tc: float) -> None:
    bad = [(n, v) for n, v in (("focalLength", s.focal_length_mm), ("horizontalAperture", s.horizontal_aperture_mm),
                               ("verticalAperture", s.vertical_aperture_mm)) if not v > 0]
    if not 0 < s.clipping[0] < s.clipping[1]:
        bad.append(("clippingRange", s.clipping))
    if s.f_stop < 0 or (s.f_stop > 0 and not s.focus_distance > 0):
        bad.append(("fStop/focusDistance", (s.f_stop, s.focus_distance)))
    if bad:
        name, v = bad[0]
        raise UsdCameraError("prim", f"camera {cam.prim_path!r}: {name} is {v} at time code {tc:g} "
                             "(expected positive; clippingRange near < far)")
