"""Write the assets of scenes/plate.yaml: the matchmove camera (scenes/assets/plate_camera.usda), the
crate standing in the plate (scenes/assets/plate_crate.obj) and a synthetic plate
(scenes/assets/plate.1012.png): `python tools/make_plate_assets.py [--frames 1001,1012] [--res 480x270]`.

The camera is what a matchmove hands over: a ``UsdGeom.Camera`` under a tracked rig, 24 time codes a
second, frames 1001-1024: the rig dollies right, the camera rolls from +4 to -3 degrees and zooms
from 30 to 40 mm on a 36 x 20.25 mm film back with a small film-back offset.

The plate stands in for the photographed one: a paved courtyard and the crate, lit by the shot's
sun (the same direction as ``lighting`` in the shot) with the crate's own shadow, and a sky
gradient, ray cast here in numpy through leafpipe's reading of the camera at that frame
(``leafpipe.scene.usdcamera``, tested against pxr's ``Gf.Camera``), so the crate in the plate
lies where the shot's holdout crate is. It is an sRGB PNG, display-referred like a graded plate.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "scenes" / "assets"
CRATE = ((-0.55, 0.0, -0.45), (0.55, 0.8, 0.45))    # where the shot puts it (translate 0): min, max corners
SUN_ELEVATION_DEG, SUN_AZIMUTH_DEG = 38.0, 120.0    # scenes/plate.yaml's lighting
KEYS = {1001: (30.0, 4.0, -0.4), 1012: (33.0, 0.5, 0.0), 1024: (40.0, -3.0, 0.45)}   # focal mm, roll deg, dolly x


def write_camera(path: Path) -> None:
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.CreateInMemory()
    stage.SetTimeCodesPerSecond(24.0)
    stage.SetStartTimeCode(1001)
    stage.SetEndTimeCode(1024)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    rig = UsdGeom.Xform.Define(stage, "/Matchmove/Rig")
    move = rig.AddTranslateOp()
    rig.AddRotateYOp().Set(-6.0)
    cam = UsdGeom.Camera.Define(stage, "/Matchmove/Rig/Camera")
    cam.AddTranslateOp().Set(Gf.Vec3d(0.0, 1.5, 5.2))
    rot = cam.AddRotateXYZOp()
    for t, (focal, roll, x) in KEYS.items():
        move.Set(Gf.Vec3d(x, 0.0, 0.0), t)
        rot.Set(Gf.Vec3f(-11.0, 0.0, roll), t)
        cam.GetFocalLengthAttr().Set(focal, t)
    cam.GetHorizontalApertureAttr().Set(36.0)
    cam.GetVerticalApertureAttr().Set(20.25)
    cam.GetHorizontalApertureOffsetAttr().Set(0.4)
    cam.GetVerticalApertureOffsetAttr().Set(-0.25)
    cam.GetClippingRangeAttr().Set(Gf.Vec2f(0.05, 500.0))
    cam.GetFocusDistanceAttr().Set(5.5)
    cam.GetFStopAttr().Set(0.0)
    text = stage.GetRootLayer().ExportToString().replace("#usda 1.0\n", "#usda 1.0\n# written by tools/make_plate_assets.py\n", 1)
    path.write_text(text)


def write_crate(path: Path) -> None:
    (x0, y0, z0), (x1, y1, z1) = CRATE
    v = [(x, y, z) for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)]
    quads = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    lines = ["# the crate of scenes/plate.yaml (a holdout), written by tools/make_plate_assets.py"]
    lines += [f"v {x:.3f} {y:.3f} {z:.3f}" for x, y, z in v]
    lines += [f"f {a} {b} {c}\nf {a} {c} {d}" for a, b, c, d in quads]
    path.write_text("\n".join(lines) + "\n")


def sun_direction() -> np.ndarray:
    el, az = math.radians(SUN_ELEVATION_DEG), math.radians(SUN_AZIMUTH_DEG)
    return np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])


def box_hit(o, d):
    """Ray-box (slab) distances and the hit face's normal for rays ``o + t d`` (inf where missed)."""
    lo, hi = np.array(CRATE[0]), np.array(CRATE[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (lo - o) / d, (hi - o) / d
    tmin, tmax = np.minimum(t0, t1), np.maximum(t0, t1)
    near, far = tmin.max(-1), tmax.min(-1)
    hit = (near <= far) & (far > 1e-6)
    t = np.where(hit, np.where(near > 1e-6, near, far), np.inf)
    axis = tmin.argmax(-1)
    n = np.zeros(d.shape)
    np.put_along_axis(n, axis[..., None], -np.sign(np.take_along_axis(d, axis[..., None], -1)), -1)
    return t, n


def paving(p):
    """Albedo of the paving at ground points: 0.6 x 0.4 m stones of varying grey, dark joints."""
    u, v = p[..., 0] / 0.6, p[..., 2] / 0.4 + 0.5 * (np.floor(p[..., 0] / 0.6) % 2)
    iu, iv = np.floor(u), np.floor(v)
    rnd = np.sin(iu * 12.9898 + iv * 78.233) * 43758.5453
    shade = 0.8 + 0.3 * (rnd - np.floor(rnd))
    joint = (np.minimum(u - iu, 1 - (u - iu)) < 0.03) | (np.minimum(v - iv, 1 - (v - iv)) < 0.045)
    base = np.array([0.36, 0.33, 0.29])
    return np.where(joint[..., None], base * 0.45, base * shade[..., None])


def plate(frame: int, width: int, height: int) -> np.ndarray:
    """The plate at ``frame``: sRGB uint8 (H, W, 3)."""
    from types import SimpleNamespace

    from leafpipe.scene.camera import usd_camera_state
    from leafpipe.scene.usdcamera import usd_camera

    shot = SimpleNamespace(camera=SimpleNamespace(usd=SimpleNamespace(file=str(OUT / "plate_camera.usda"),
                                                                      prim="/Matchmove/Rig/Camera")))
    cam = usd_camera_state(usd_camera(shot), frame, width, height, 24)
    ys, xs = np.mgrid[0:height, 0:width] + 0.5
    x = (xs - 0.5 * width - cam.offset_x_px) / cam.focal_px
    y = (0.5 * height - cam.offset_y_px - ys) / cam.focal_px
    d = x[..., None] * cam.right + y[..., None] * cam.up + cam.forward
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.broadcast_to(cam.origin, d.shape)
    sun = sun_direction()
    t_box, n_box = box_hit(o, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(d[..., 1] < 0, -o[..., 1] / d[..., 1], np.inf)
    ground = t_ground < t_box
    p = o + d * np.where(ground, t_ground, np.where(np.isfinite(t_box), t_box, 0.0))[..., None]
    shadowed = np.isfinite(box_hit(p + 1e-4 * sun, np.broadcast_to(sun, d.shape))[0])
    n = np.where(ground[..., None], np.array([0.0, 1.0, 0.0]), n_box)
    albedo = np.where(ground[..., None], paving(p), np.array([0.42, 0.27, 0.14]))
    sky_light = np.array([0.40, 0.47, 0.60]) * (0.55 + 0.45 * n[..., 1:2])
    direct = np.clip(n @ sun, 0, None)[..., None] * np.array([1.0, 0.93, 0.82]) * (~shadowed)[..., None]
    lin = albedo * (direct * 1.3 + sky_light)
    haze = 1 - np.exp(-np.where(np.isfinite(t_ground) | np.isfinite(t_box), np.minimum(t_ground, t_box), 1e9) / 60.0)
    sky = np.array([0.55, 0.68, 0.88]) - 0.25 * np.clip(d[..., 1:2], 0, 1)
    lin = np.where(np.isfinite(np.minimum(t_ground, t_box))[..., None], lin * (1 - haze[..., None]) + sky * haze[..., None], sky)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.clip(lin, 0.0031308, None) ** (1 / 2.4) - 0.055)
    return (np.clip(srgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="1012", help="plate frames to write, comma-separated (default 1012)")
    ap.add_argument("--res", default="480x270", help="plate resolution WxH (the shot's)")
    ap.add_argument("--out", default=str(OUT), help="folder of the plates (default scenes/assets)")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.res.split("x"))
    OUT.mkdir(parents=True, exist_ok=True)
    write_camera(OUT / "plate_camera.usda")
    write_crate(OUT / "plate_crate.obj")
    for f in (int(s) for s in args.frames.split(",")):
        path = Path(args.out) / f"plate.{f:04d}.png"
        Image.fromarray(plate(f, w, h)).save(path, optimize=True)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
