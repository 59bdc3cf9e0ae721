"""The matchmove camera from USD (``camera.usd``): render, EXR header and cache against pxr's own
``Gf.Camera`` (issue: leaves over a plate).

References: the camera is written here with pxr (a parent transform with a translation and a yaw,
the camera's own roll and an animated focal length, film-back offsets), and every expectation
comes from pxr: ``UsdGeom.Camera.GetCamera(t).frustum`` projects the markers and gives the view
and projection matrices; the cache is read back with ``Usd.Stage``.
"""

from __future__ import annotations

import numpy as np
import pytest

from imaging import load, render_one, write_shot
from leafpipe.render.frame import NoLeaves

RES = (96, 54)
HAP = 36.0
VAP = HAP * RES[1] / RES[0]          # the resolution's aspect: Gf's frustum is the rendered window
FOCAL = {1: 30.0, 3: 45.0}           # time code -> focal length (mm): a zoom
ROLL = {1: 12.0, 3: -20.0}           # time code -> roll about the view axis (deg)
MARKER = np.array([0.3, 1.15, -0.4])


def write_camera(path, tcps=24.0, offsets=(1.2, -0.8), meters_per_unit=1.0, focal=FOCAL, roll=ROLL):
    """An animated camera under a moved, yawed parent: ``/Shot/Rig/Cam``."""
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    stage.SetTimeCodesPerSecond(tcps)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    s = 1.0 / meters_per_unit
    rig = UsdGeom.Xform.Define(stage, "/Shot/Rig")
    rig.AddTranslateOp().Set(Gf.Vec3d(0.2 * s, 1.0 * s, 4.0 * s))
    rig.AddRotateYOp().Set(8.0)
    cam = UsdGeom.Camera.Define(stage, "/Shot/Rig/Cam")
    cam.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.1 * s, 0.5 * s))
    rot = cam.AddRotateXYZOp()
    for t in sorted(set(focal) | set(roll)):
        rot.Set(Gf.Vec3f(-3.0, 0.0, roll.get(t, 0.0)), t)
        cam.GetFocalLengthAttr().Set(focal.get(t, 35.0), t)
    cam.GetHorizontalApertureAttr().Set(HAP)
    cam.GetVerticalApertureAttr().Set(VAP)
    cam.GetHorizontalApertureOffsetAttr().Set(offsets[0])
    cam.GetVerticalApertureOffsetAttr().Set(offsets[1])
    cam.GetClippingRangeAttr().Set(Gf.Vec2f(0.1 * s, 100.0 * s))
    stage.GetRootLayer().Save()
    return path


def write_marker(path, centre, half=0.03):
    """An octahedron (OBJ) around ``centre``: its projected coverage is centred on the centre's projection."""
    c = np.asarray(centre, float)
    v = [c + half * np.array(d) for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))]
    faces = [(1, 3, 5), (3, 2, 5), (2, 4, 5), (4, 1, 5), (3, 1, 6), (2, 3, 6), (4, 2, 6), (1, 4, 6)]
    path.write_text("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in v)
                    + "".join(f"f {a} {b} {c}\n" for a, b, c in faces))
    return path


def plate_shot(tmp_path, camera="{usd: {file: cam.usda, prim: /Shot/Rig/Cam}}", spp=16, extra=""):
    write_camera(tmp_path / "cam.usda")
    write_marker(tmp_path / "marker.obj", MARKER)
    return write_shot(tmp_path / "shot.yaml", res=RES, spp=spp, camera=camera,
                      set_="[{name: marker, file: marker.obj, collide: false}]", extra=extra)


def gf_project(tc, points, path):
    """Pixel coordinates (x right, y down) of world points through pxr's frustum of the camera at ``tc``."""
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    fr = UsdGeom.Camera(stage.GetPrimAtPath("/Shot/Rig/Cam")).GetCamera(Usd.TimeCode(tc)).frustum
    m = fr.ComputeViewMatrix() * fr.ComputeProjectionMatrix()
    out = []
    for p in np.atleast_2d(points):
        q = m.Transform(Gf.Vec3d(*map(float, p)))        # NDC in [-1, 1], y up
        out.append(((q[0] + 1) / 2 * RES[0], (1 - q[1]) / 2 * RES[1]))
    return np.array(out)


def centroid(alpha):
    ys, xs = np.mgrid[0:alpha.shape[0], 0:alpha.shape[1]]
    w = alpha.astype(np.float64)
    return np.array([(w * (xs + 0.5)).sum() / w.sum(), (w * (ys + 0.5)).sum() / w.sum()])


@pytest.mark.parametrize("frame", [1, 3])
def test_marker_lands_where_gf_camera_projects_it(tmp_path, frame):
    """Bug caught: roll dropped, focal animation not read, offsets of the wrong sign, parents not composed."""
    shot = load(plate_shot(tmp_path))
    ch, header = render_one(shot, tmp_path, NoLeaves(), frame=frame)
    got = centroid(ch["A"])
    want = gf_project(frame, MARKER, tmp_path / "cam.usda")[0]
    assert np.abs(got - want).max() < 1.0, (got, want)
    # the two frames differ by more than the tolerance: zoom and roll move the marker
    other = gf_project(4 - frame, MARKER, tmp_path / "cam.usda")[0]
    assert np.abs(other - want).max() > 3.0


def test_exr_matrices_agree_with_pxr(tmp_path):
    """worldToCamera is Gf's view matrix; worldToNDC maps points as Gf's view x projection does."""
    from pxr import Gf, Usd, UsdGeom

    shot = load(plate_shot(tmp_path, spp=1))
    _, header = render_one(shot, tmp_path, NoLeaves(), frame=3)
    stage = Usd.Stage.Open(str(tmp_path / "cam.usda"))
    fr = UsdGeom.Camera(stage.GetPrimAtPath("/Shot/Rig/Cam")).GetCamera(Usd.TimeCode(3)).frustum
    view = np.array(fr.ComputeViewMatrix(), np.float64)
    w2c = np.array(header["worldToCamera"], np.float64).reshape(4, 4)
    np.testing.assert_allclose(w2c, view, atol=1e-5)
    w2n = np.array(header["worldToNDC"], np.float64).reshape(4, 4)
    pv = fr.ComputeViewMatrix() * fr.ComputeProjectionMatrix()
    for p in ([0.3, 1.2, -0.4], [-1.0, 0.5, -3.0], [2.0, 2.0, -10.0]):
        q = np.r_[p, 1.0] @ w2n
        g = pv.Transform(Gf.Vec3d(*p))
        np.testing.assert_allclose(q[:3] / q[3], [(g[0] + 1) / 2, (1 - g[1]) / 2, (g[2] + 1) / 2], atol=1e-5)


def test_cache_writes_the_camera_back(tmp_path):
    """The cache's /World/Camera equals the input at every frame (transform, focal length, offsets)."""
    from pxr import Usd, UsdGeom

    from leafpipe.usd.cache import cache_frames

    shot = load(plate_shot(tmp_path), ["leaves.count=2"])
    cache_frames(shot, [1, 2, 3], tmp_path / "cache", layer_format="usda", stitch_root=True, command_line="t")
    root = Usd.Stage.Open(str(tmp_path / "cache" / "t.usda"))
    src = Usd.Stage.Open(str(tmp_path / "cam.usda"))
    a = UsdGeom.Camera(root.GetPrimAtPath("/World/Camera"))
    b = UsdGeom.Camera(src.GetPrimAtPath("/Shot/Rig/Cam"))
    for f in (1, 2, 3):
        t = Usd.TimeCode(f)
        ma = np.array(a.ComputeLocalToWorldTransform(t))
        mb = np.array(b.ComputeLocalToWorldTransform(t))
        np.testing.assert_allclose(ma, mb, atol=1e-4)
        ga, gb = a.GetCamera(t), b.GetCamera(t)
        for attr in ("focalLength", "horizontalAperture", "verticalAperture", "horizontalApertureOffset",
                     "verticalApertureOffset", "fStop", "focusDistance"):
            assert getattr(ga, attr) == pytest.approx(getattr(gb, attr), abs=1e-4), (f, attr)
        assert (ga.clippingRange.min, ga.clippingRange.max) == pytest.approx((gb.clippingRange.min, gb.clippingRange.max), abs=1e-4)


@pytest.mark.parametrize("camera, key, fragment", [
    ("{usd: {file: nope.usda, prim: /Shot/Rig/Cam}}", "camera.usd.file", "nope.usda' not found"),
    ("{usd: {file: junk.usda, prim: /Shot/Rig/Cam}}", "camera.usd.file", "cannot open USD file"),
    ("{usd: {file: cam.abc, prim: /Shot/Rig/Cam}}", "camera.usd.file", "must be one of .usd, .usda, .usdc"),
    ("{usd: {file: cam.usda, prim: /Shot/Nope}}", "camera.usd.prim", "no prim '/Shot/Nope' in cam.usda"),
    ("{usd: {file: cam.usda, prim: /Shot/Rig}}", "camera.usd.prim", "is a Xform, not a Camera"),
    ("{usd: {file: cam.usda, prim: Shot}}", "camera.usd.prim", "should match pattern"),
    ("{usd: {file: cam.usda}}", "camera.usd.prim", "Field required"),
    ("{usd: {file: cam.usda, prim: /Shot/Rig/Cam}, focal_length_mm: 50}", "camera.focal_length_mm",
     "camera.usd gives the camera's pose and lens"),
    ("{usd: {file: short.usda, prim: /Shot/Rig/Cam}}", "camera.usd.prim", "the shot's frames 1:3 are time codes"),
])
def test_bad_usd_camera_is_refused_at_its_line(tmp_path, camera, key, fragment):
    """`leafpipe validate`: exit 2, one located line, for every way camera.usd can be wrong."""
    from conftest import refused

    shot = plate_shot(tmp_path, camera=camera)
    (tmp_path / "junk.usda").write_text("#usda 1.0\n(((( not usd\n")
    write_camera(tmp_path / "short.usda", focal={1: 30.0, 2: 35.0}, roll={1: 0.0, 2: 0.0})   # no sample at 3
    msg = refused("validate", str(shot))
    assert msg.startswith(f"leafpipe: {shot}:"), msg
    assert f": {key}: " in msg and fragment in msg, msg


def _gf(path, tc):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    return UsdGeom.Camera(stage.GetPrimAtPath("/Shot/Rig/Cam")).GetCamera(Usd.TimeCode(tc))


@pytest.mark.parametrize("tcps, fps, frame", [(24.0, "24", 2.25), (48.0, "24", 1.25), (24.0, "48", 5.0)])
def test_time_codes_and_sub_frames_follow_the_stage_rate(tmp_path, tcps, fps, frame):
    """Frame f of a shot at fps is time code f x tcps / fps, sub-frames between codes included
    (USD's interpolation, read through pxr): bug caught, frames taken as time codes, or sub-frames
    snapped to the nearest sample."""
    from leafpipe.scene.camera import camera_state

    write_camera(tmp_path / "cam.usda", tcps=tcps)
    shot = load(write_shot(tmp_path / "s.yaml", res=RES, fps=fps,
                           camera="{usd: {file: cam.usda, prim: /Shot/Rig/Cam}}"), ["frames.end=6"]).shot
    tc = frame * tcps / float(fps)
    state = camera_state(shot, frame, tmp_path)
    gf = _gf(tmp_path / "cam.usda", tc)
    np.testing.assert_allclose(state.camera_to_world(), np.array(gf.transform).T, atol=1e-9)
    assert state.focal_length_mm == pytest.approx(gf.focalLength, abs=1e-6)
    assert gf.focalLength not in (FOCAL[1], FOCAL[3])                 # between the samples


def test_metres_per_unit_scales_the_pose_and_the_clip(tmp_path):
    """A centimetre stage: the same camera in metres."""
    from leafpipe.scene.camera import camera_state

    write_camera(tmp_path / "m.usda")
    write_camera(tmp_path / "cm.usda", meters_per_unit=0.01)
    a, b = (camera_state(load(write_shot(tmp_path / f"{n}.yaml", res=RES, camera=f"{{usd: {{file: {n}.usda, "
                                                   "prim: /Shot/Rig/Cam}}")).shot, 2, tmp_path) for n in ("m", "cm"))
    np.testing.assert_allclose(a.camera_to_world(), b.camera_to_world(), atol=1e-9)
    assert (a.near, a.far) == pytest.approx((b.near, b.far))


def test_f_stop_gives_the_thin_lens_blur(tmp_path):
    """fStop > 0: the marker, out of focus, spreads over more pixels, the aperture radius being
    focal / (2 N) (closed form); fStop 0 keeps it sharp."""
    from pxr import Usd, UsdGeom

    from leafpipe.scene.camera import camera_state

    alphas = {}
    for n in (0.0, 1.4):
        sub = tmp_path / f"n{n}"
        sub.mkdir()
        shot = plate_shot(sub, spp=32)
        stage = Usd.Stage.Open(str(sub / "cam.usda"))
        cam = UsdGeom.Camera(stage.GetPrimAtPath("/Shot/Rig/Cam"))
        cam.GetFStopAttr().Set(n)
        cam.GetFocusDistanceAttr().Set(0.5)            # far in front of the marker: ~7 px of blur
        stage.GetRootLayer().Save()
        loaded = load(shot)
        state = camera_state(loaded.shot, 3, sub)
        assert state.aperture_radius_m == pytest.approx(0.0 if n == 0 else FOCAL[3] / 1000 / (2 * n))
        ch, _ = render_one(loaded, sub, NoLeaves(), frame=3)
        alphas[n] = ch["A"].astype(np.float64)
    sharp, blurred = alphas[0.0], alphas[1.4]
    assert abs(blurred.sum() - sharp.sum()) < 0.25 * sharp.sum()       # the same light, spread
    assert (blurred > 0.02).sum() > 2 * (sharp > 0.02).sum()
