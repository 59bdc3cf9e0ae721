"""Tests of the render stage: EXR layout, AOV conventions, Cryptomatte, motion, beauty statistics,
determinism, atomic writes and located errors.

Shots are generated per test (tiny: 64x36 pixels, a few spp, one or a few leaves); leaf geometry
comes from small :class:`leafpipe.render.frame.LeafSource` fixtures with known positions, so
expected values are closed forms (pinhole projection, camera depth of a plane). The statistical
test compares our frame loop (motion-blur sub-samples, spp split, seeds, half output) against
Mitsuba's own ``mi.render`` of the same scene with a per-pixel Z-test; significance per pixel
ALPHA = 1e-3 (|z| < 3.29), and the test passes when at least 95 % of pixels pass (under the null
about 99.9 % do; a biased loop, e.g. a wrong spp weighting or a missing sub-sample, fails most).
"""

from __future__ import annotations

import json

import math
import os

import numpy as np
import pytest

from imaging import Quads, facing_quad, load  # noqa: F401 - shared with the image tests
from leafpipe.render.frame import NoLeaves, channel_types, render_frames

W, H = 64, 36
ALPHA = 1e-3
Z_CRIT = 3.29          # two-sided normal quantile of ALPHA
PASS_RATE = 0.95


def write_shot(path, *, camera=None, ground=None, lighting=None, render=None, set_=None, extra="",
               emitters="[{name: tree, center: [0.0, 3.0, -2.0], radii: [1.0, 1.0, 1.0], trunk: false}]"):
    camera = camera or "{position: [0.0, 1.0, 5.0], target: [0.0, 1.0, 0.0], focal_length_mm: 35.0}"
    ground = ground or "{height: -50.0, size_m: 1.0}"
    lighting = lighting or "{type: sunsky, sun_elevation_deg: 40.0, sun_azimuth_deg: 20.0}"
    render = render or f"{{resolution: [{W}, {H}], spp: 4, aov_spp: 4, max_depth: 3, motion_blur: {{shutter_deg: 0}}}}"
    text = f"""version: 1
name: t
seed: 7
frames: {{start: 1, end: 3, fps: 24}}
leaves: {{count: 1}}
emitters: {emitters}
ground: {ground}
camera: {camera}
lighting: {lighting}
render: {render}
outputs: {{exr: {{colour_space: rec709}}}}
{('set: ' + set_) if set_ else ''}
{extra}
"""
    path.write_text(text)
    return path


def render_one(loaded, tmp_path, source, frame=1, name="out", **kw):
    out = str(tmp_path / name / "t.####.exr")
    render_frames(loaded, [frame], out, leaf_source=source, log_json=False, progress=False, command_line="test", **kw)
    from leafpipe.render.outputs.exr import read_exr

    return read_exr(out.replace("####", f"{frame:04d}"))


def focal_px(focal_mm=35.0, sensor_mm=36.0):
    return 0.5 * W / (0.5 * sensor_mm / focal_mm)


# ----------------------------------------------------------------------------- layout, determinism
def test_exr_channels_types_header_and_determinism(backend_name, tmp_path):
    from leafpipe.render.outputs import cryptomatte as cm

    rng = np.random.default_rng(3)
    centres = rng.uniform([-1.5, 0.3, -1.0], [1.5, 1.7, 0.5], (200, 3))
    corners = np.concatenate([np.array(facing_quad(c[0], c[1], 0.08, c[2]))[None] for c in centres])
    loaded = load(write_shot(tmp_path / "s.yaml", render=f"{{resolution: [{W}, {H}], spp: 4, aov_spp: 4, "
                             "max_depth: 3, motion_blur: {shutter_deg: 180, samples: 2}}"))
    ch, hd = render_one(loaded, tmp_path, Quads(corners, species=1))
    want = channel_types(loaded.shot.outputs.exr.layers)
    assert sorted(ch) == sorted(want)
    for name, typ in want.items():
        assert ch[name].dtype == (np.float16 if typ == "half" else np.float32), name
        assert ch[name].shape == (H, W)
    for key in ("chromaticities", "framesPerSecond", "worldToCamera", "worldToNDC", "leafpipe/version",
                "leafpipe/shot", "leafpipe/frame", "leafpipe/seed", "leafpipe/configHash", "leafpipe/commandLine"):
        assert key in hd, key
    for typ in ("CryptoLeaf", "CryptoObject"):
        prefix = f"cryptomatte/{cm.layer_key(typ)}/"
        assert hd[prefix + "name"] == typ
        assert hd[prefix + "hash"] == "MurmurHash3_32" and hd[prefix + "conversion"] == "uint32_to_float32"
        assert prefix + "manifest" in hd
    assert hd["leafpipe/frame"] == 1 and hd["leafpipe/configHash"] == loaded.config_hash()
    assert 0.0 < float(ch["A"].astype(np.float32).mean()) < 1.0
    # the same frame again: bit-identical pixels
    ch2, _ = render_one(loaded, tmp_path, Quads(corners, species=1), name="again")
    for name in ch:
        assert np.array_equal(ch[name], ch2[name]), name


# ----------------------------------------------------------------------------- depth
def test_depth_is_camera_z_of_a_plane(backend_name, tmp_path):
    # Camera 10 m above a large ground, looking straight down: Z is 10 everywhere, corners included,
    # where the ray length is 10 / cos(angle) (about 13 % longer for this lens).
    loaded = load(write_shot(tmp_path / "s.yaml", camera="{position: [0.0, 10.0, 0.0], target: [0.0, 0.0, 0.0], "
                             "up: [0.0, 0.0, -1.0], focal_length_mm: 35.0}",
                             ground="{height: 0.0, size_m: 200.0}"))
    ch, hd = render_one(loaded, tmp_path, NoLeaves())
    z = ch["Z"]
    np.testing.assert_allclose(z, 10.0, rtol=1e-5, atol=1e-5)
    corner_ray = 10.0 * math.hypot(1.0, math.hypot(0.5 * W, 0.5 * H) / focal_px())
    assert corner_ray > 10.0 * 1.1
    np.testing.assert_array_equal(ch["A"], 1.0)
    # normals face the camera (+Y); worldToCamera maps the ground point below to depth -10 (looks down -Z)
    np.testing.assert_allclose(ch["N.Y"].astype(np.float32), 1.0, atol=1e-3)
    p = np.array([0.0, 0.0, 0.0, 1.0]) @ np.asarray(hd["worldToCamera"], np.float64)
    np.testing.assert_allclose(p[:3], [0.0, 0.0, -10.0], atol=1e-5)


# ----------------------------------------------------------------------------- cryptomatte
def test_cryptomatte_matte_covers_the_leaf(backend_name, tmp_path):
    from leafpipe.render.outputs import cryptomatte as cm

    loaded = load(write_shot(tmp_path / "s.yaml", render=f"{{resolution: [{W}, {H}], spp: 4, aov_spp: 16, "
                             "max_depth: 3, motion_blur: {shutter_deg: 0}}"))
    cx, cy, half = -0.6, 1.3, 0.45            # off-centre (upper left), facing the camera at 5 m
    ch, hd = render_one(loaded, tmp_path, Quads([facing_quad(cx, cy, half)]))
    alpha = ch["A"].astype(np.float32)
    matte = cm.matte(ch, "leaf.0", "CryptoLeaf")
    # only one leaf: its matte is the pixel coverage (A is half: 1e-3)
    np.testing.assert_allclose(matte, alpha, atol=1e-3)
    obj = cm.matte(ch, "leaves", "CryptoObject")
    np.testing.assert_allclose(obj, alpha, atol=1e-3)
    # the manifest names exactly the leaf seen, with the ID its name hashes to
    manifest = json.loads(hd[f"cryptomatte/{cm.layer_key('CryptoLeaf')}/manifest"])
    assert manifest == {"leaf.0": cm.id_hex(cm.name_hash("leaf.0")[1])}
    # the matte lies inside the projected quad, and is the silhouette, not the square
    f = focal_px()
    x0, x1 = W / 2 + f * (cx - half) / 5.0, W / 2 + f * (cx + half) / 5.0
    y0, y1 = H / 2 - f * (cy - 1.0 + half) / 5.0, H / 2 - f * (cy - 1.0 - half) / 5.0
    ys, xs = np.nonzero(matte > 0)
    assert xs.min() >= math.floor(x0) and xs.max() <= math.ceil(x1)
    assert ys.min() >= math.floor(y0) and ys.max() <= math.ceil(y1)
    inside = matte[int(math.ceil(y0)):int(y1), int(math.ceil(x0)):int(x1)]
    assert 0.25 < inside.mean() < 0.9
    # worldToNDC maps the leaf centre to its pixel position / image size ((0, 0) top-left)
    q = np.array([cx, cy, 0.0, 1.0]) @ np.asarray(hd["worldToNDC"], np.float64)
    np.testing.assert_allclose(q[:2] / q[3], [(W / 2 + f * cx / 5.0) / W, (H / 2 - f * (cy - 1.0) / 5.0) / H],
                               atol=1e-5)
    # Z of the leaf is its camera depth (5 m); empty pixels read the far clip
    np.testing.assert_allclose(ch["Z"][alpha > 0.99], 5.0, rtol=1e-4)
    np.testing.assert_allclose(ch["Z"][alpha == 0], loaded.shot.camera.far_clip_m)


# ----------------------------------------------------------------------------- motion
def test_motion_vectors_of_a_moving_leaf(backend_name, tmp_path):
    # A leaf parallel to the image plane at 5 m moving (0.2, -0.1, 0) m per frame moves
    # f_px * (0.2, -0.1) / 5 pixels per frame (+Y up) everywhere on it.
    loaded = load(write_shot(tmp_path / "s.yaml"))
    d = np.array([0.2, -0.1, 0.0])
    ch, _ = render_one(loaded, tmp_path, Quads([facing_quad(0.3, 1.0, 0.6)], displacement=d))
    full = ch["A"].astype(np.float32) > 0.999
    assert full.sum() > 20
    f = focal_px()
    np.testing.assert_allclose(ch["motion.X"][full], f * d[0] / 5.0, rtol=1e-4)
    np.testing.assert_allclose(ch["motion.Y"][full], f * d[1] / 5.0, rtol=1e-4)
    np.testing.assert_array_equal(ch["motion.X"][ch["A"] == 0], 0.0)


def test_camera_motion_moves_static_geometry(backend_name, tmp_path):
    # Camera 10 m above the ground looking down, image right = +X, trucking +0.5 m/frame in X:
    # the static ground moves -f_px * 0.5 / 10 pixels per frame in X everywhere, 0 in Y.
    cam = ("{position: [0.0, 10.0, 0.0], target: [0.0, 0.0, 0.0], up: [0.0, 0.0, -1.0], keyframes: ["
           "{frame: 1, position: [0.0, 10.0, 0.0], target: [0.0, 0.0, 0.0]}, "
           "{frame: 3, position: [1.0, 10.0, 0.0], target: [1.0, 0.0, 0.0]}]}")
    loaded = load(write_shot(tmp_path / "s.yaml", camera=cam, ground="{height: 0.0, size_m: 200.0}"))
    ch, hd = render_one(loaded, tmp_path, NoLeaves(), frame=2)
    f = focal_px()
    np.testing.assert_allclose(ch["motion.X"], -f * 0.5 / 10.0, rtol=1e-4)
    np.testing.assert_allclose(ch["motion.Y"], 0.0, atol=1e-4)
    # frame 2 is halfway: the camera sits at x = 0.5
    p = np.array([0.5, 0.0, 0.0, 1.0]) @ np.asarray(hd["worldToCamera"], np.float64)
    np.testing.assert_allclose(p[:3], [0.0, 0.0, -10.0], atol=1e-5)


def test_rigid_vertex_displacement_closed_form():
    from leafpipe.render.tracing.leafmesh import rigid_vertex_displacement

    corners = np.array(facing_quad(0.0, 0.0, 1.0))[None]
    # rotation about +Z at 1 rad/s around the centre: corner (1, 1) moves (-1, 1) * dt
    d = rigid_vertex_displacement(corners, [[0, 0, 0]], [[0.5, 0, 0]], [[0, 0, 1.0]], 0.1).reshape(4, 3)
    np.testing.assert_allclose(d[2], [0.05 - 0.1, 0.1, 0.0], atol=1e-7)


# ----------------------------------------------------------------------------- beauty statistics
def test_beauty_matches_mitsuba_render_statistically(backend_name, tmp_path):
    import mitsuba as mi

    from leafpipe.render.tracing.integrator import register
    from leafpipe.render.tracing.mitsuba_scene import build_scene

    register()
    spp = 12
    loaded = load(write_shot(tmp_path / "s.yaml", camera="{position: [0.0, 1.5, 6.0], target: [0.0, 0.5, 0.0]}",
                             ground="{height: 0.0, size_m: 30.0, colour: '#808060'}",
                             render=f"{{resolution: [{W}, {H}], spp: {spp}, aov_spp: 2, max_depth: 4, "
                             "motion_blur: {shutter_deg: 180, samples: 3}}",
                             emitters="[{name: tree, center: [0.5, 2.0, -1.0], radii: [1.0, 1.0, 1.0]}]"))
    ch, _ = render_one(loaded, tmp_path, NoLeaves())
    ours = np.stack([ch[c].astype(np.float64) for c in "RGB"], -1)
    scene, _, _ = build_scene(loaded, 0, None)
    refs = np.stack([np.asarray(mi.render(scene, spp=spp, seed=10_000 + i), np.float64)[..., :3] for i in range(24)])
    mean, var = refs.mean(0), refs.var(0, ddof=1)
    var = var * (1.0 + 1.0 / len(refs)) + (1e-3 * np.abs(ours)) ** 2 + 1e-12   # + half quantisation
    z = (ours - mean) / np.sqrt(var)
    rate = float(np.mean(np.abs(z) < Z_CRIT))
    if rate < PASS_RATE:
        from leafpipe.render.outputs.exr import write_exr
        write_exr(tmp_path / "zerror.exr", {c: np.abs(z[..., i]) for i, c in enumerate("RGB")})
    assert rate >= PASS_RATE, f"only {rate:.3f} of pixel channels pass |z| < {Z_CRIT} (error image in {tmp_path})"
    assert abs(ours.mean() / mean.mean() - 1.0) < 0.02


# ----------------------------------------------------------------------------- atomic writes
def test_interrupted_write_leaves_nothing(tmp_path, monkeypatch):
    import OpenEXR

    from leafpipe.errors import LeafpipeError

    def broken_write(self, fh):
        fh.write(b"v/1\x01partial")
        assert any(p.name.startswith(".t.0001.tmp-") and p.suffix == ".exr" for p in (tmp_path / "out").iterdir())
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(OpenEXR.File, "write", broken_write)
    loaded = load(write_shot(tmp_path / "s.yaml"))
    with pytest.raises(LeafpipeError):
        render_one(loaded, tmp_path, Quads([facing_quad(0.0, 1.0, 0.3)]))
    assert os.listdir(tmp_path / "out") == []


# ----------------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize("case", ["missing_mesh", "bad_mesh", "missing_envmap", "bad_envmap"])
def test_bad_assets_exit_2_with_located_message(tmp_path, capsys, case):
    from leafpipe.cli import main

    (tmp_path / "junk.ply").write_text("this is not a ply file\n")
    (tmp_path / "junk.exr").write_text("nor an exr\n")
    kw = {}
    if case == "missing_mesh":
        kw["set_"] = "[{name: rock, file: rock.ply}]"
        key, fname = "set[0].file", "rock.ply"
    elif case == "bad_mesh":
        kw["set_"] = "[{name: rock, file: junk.ply}]"
        key, fname = "set[0].file", "junk.ply"
    elif case == "missing_envmap":
        kw["lighting"] = "{type: envmap, envmap: sky.exr}"
        key, fname = "lighting.envmap", "sky.exr"
    else:
        kw["lighting"] = "{type: envmap, envmap: junk.exr}"
        key, fname = "lighting.envmap", "junk.exr"
    shot = write_shot(tmp_path / "s.yaml", **kw)
    out = tmp_path / "renders"
    rc = main(["render", str(shot), "--out", str(out), "--frames", "1"])
    err = capsys.readouterr().err
    assert rc == 2
    assert f"{shot}:" in err and f": {key}: " in err and fname in err, err
    assert not out.exists() or not any(out.iterdir())


# ----------------------------------------------------------------------------- CLI end to end
def test_cli_render_with_the_simulation_and_preview(backend_name, tmp_path, capsys):
    from leafpipe.cli import main

    shot = write_shot(tmp_path / "s.yaml", camera="{position: [0.0, 2.0, 6.0], target: [0.0, 2.5, -2.0]}",
                      ground="{height: 0.0, size_m: 20.0}")
    out = tmp_path / "r"
    argv = ["render", str(shot), "--out", str(out), "--frames", "2", "--leaves", "300", "--res", "48x27",
            "--spp", "2", "--log-json", "--backend", backend_name]
    rc = main(argv)
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    import json

    line = json.loads(captured.out.strip().splitlines()[-1])
    assert set(line) >= {"frame", "simulate", "geometry", "bvh_update", "render", "aov", "write"}
    from leafpipe.render.outputs.exr import read_exr

    ch, hd = read_exr(out / "t.0002.exr")
    assert ch["R"].shape == (27, 48) and hd["leafpipe/commandLine"].startswith("leafpipe render")
    # idempotent: a complete frame of the same shot is kept; a changed shot or --force re-renders it
    exr = out / "t.0002.exr"
    stamp = exr.stat().st_mtime_ns
    base = ["render", str(shot), "--out", str(out), "--frames", "2", "--leaves", "300", "--res", "48x27", "--spp", "2",
            "--backend", backend_name]
    assert main(base) == 0
    assert "kept 1 complete frame(s)" in capsys.readouterr().err and exr.stat().st_mtime_ns == stamp
    assert main(base + ["-D", "seed=5"]) == 0
    assert "kept" not in capsys.readouterr().err and exr.stat().st_mtime_ns != stamp
    stamp = exr.stat().st_mtime_ns
    assert main(base + ["-D", "seed=5", "--force"]) == 0 and exr.stat().st_mtime_ns != stamp
    capsys.readouterr()
    prev = tmp_path / "prev"
    assert main(["preview", str(out / "t.0002.exr"), "-o", str(prev), "--exposure", "1"]) == 0
    png = (prev / "t.0002.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert int.from_bytes(png[16:20], "big") == 48 and int.from_bytes(png[20:24], "big") == 27
    assert (prev / "contact_sheet.png").exists()


def test_nonfinite_values_are_clamped_counted_and_reported(backend_name, tmp_path, capsys):
    """NaN/Inf never reach the file: clamped by the writer, counted in the frame's JSON line."""
    import io
    import json

    from leafpipe.render.outputs.exr import read_exr, write_exr

    def poisoning_writer(path, channels, **kw):
        channels = dict(channels)
        r = np.array(channels["R"], np.float32)
        r[0, 0], r[1, 1] = np.nan, np.inf
        channels["R"] = r
        return write_exr(path, channels, **kw)

    log = io.StringIO()
    loaded = load(write_shot(tmp_path / "s.yaml"))
    out = str(tmp_path / "o" / "t.####.exr")
    render_frames(loaded, [1], out, leaf_source=Quads([facing_quad(0.0, 1.0, 0.3)]), log_json=log,
                  progress=False, command_line="test", writer=poisoning_writer)
    line = json.loads(log.getvalue().strip().splitlines()[-1])
    assert line["clamped"] == {"R": 2}
    assert "frame 1: clamped 2 non-finite" in capsys.readouterr().err
    ch, _ = read_exr(out.replace("####", "0001"))
    assert np.isfinite(ch["R"].astype(np.float64)).all()
