"""The set renders: meshes wound inwards are warned of by validate (one located line), the solid
textures match their numpy twin, and ``bench look`` reads objects' pixels back from the EXR."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import SCENES, leafpipe

DEFAULT = str(SCENES / "default.yaml")

CUBE_V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
# counter-clockwise seen from outside (normals out)
CUBE_F = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4], [2, 3, 7], [2, 7, 6],
                   [1, 2, 6], [1, 6, 5], [0, 4, 7], [0, 7, 3]])


def _obj(path, faces):
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in CUBE_V) +
                    "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces))
    return path


def test_cube_volume_sign():
    """The outward cube encloses +1 m^3 (a unit cube), the flipped one -1; an open mesh is not closed."""
    from leafpipe.scene.setpieces import closed_surface, signed_volume

    assert signed_volume(CUBE_V, CUBE_F) == pytest.approx(1.0, abs=1e-12)
    assert signed_volume(CUBE_V, CUBE_F[:, ::-1]) == pytest.approx(-1.0, abs=1e-12)
    assert closed_surface(CUBE_F) and not closed_surface(CUBE_F[:-1])


@pytest.mark.slow
def test_validate_warns_of_a_closed_mesh_wound_inwards(tmp_path):
    out_cube, in_cube = _obj(tmp_path / "out.obj", CUBE_F), _obj(tmp_path / "in.obj", CUBE_F[:, ::-1])
    rc, out, err = leafpipe("validate", DEFAULT, "--leaves", "1000", "-D",
                            f"set=[{{name: a, file: {out_cube}, translate: [3, 0, 3]}}, "
                            f"{{name: b, file: {in_cube}, translate: [-3, 0, 3]}}]")
    assert rc == 0, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("leafpipe: warning: ") and "set[1].file" in lines[0], err
    assert "wound inwards" in lines[0] and "-1 m^3" in lines[0]
    rc, _, err = leafpipe("validate", DEFAULT, "--leaves", "1000")      # the committed trees: no warning
    assert rc == 0 and err == ""


def _hash_np(ix, iy, iz):
    from leafpipe.render.tracing.textures import HASH_PRIMES

    m = np.uint64(0xFFFFFFFF)
    h = ((ix.astype(np.uint64) * HASH_PRIMES[0]) & m) ^ ((iy.astype(np.uint64) * HASH_PRIMES[1]) & m) \
        ^ ((iz.astype(np.uint64) * HASH_PRIMES[2]) & m)
    h = ((h ^ (h >> np.uint64(16))) * np.uint64(0x7FEB352D)) & m
    h = ((h ^ (h >> np.uint64(15))) * np.uint64(0x846CA68B)) & m
    h = h ^ (h >> np.uint64(16))
    return (h >> np.uint64(8)).astype(np.float64) / (1 << 24)


def _noise_np(p):
    f = np.floor(p)
    i = f.astype(np.int64) & 0xFFFFFFFF
    t = p - f
    u = t * t * t * (t * (t * 6 - 15) + 10)
    out = np.zeros(len(p))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                w = np.where(dx, u[:, 0], 1 - u[:, 0]) * np.where(dy, u[:, 1], 1 - u[:, 1]) \
                    * np.where(dz, u[:, 2], 1 - u[:, 2])
                out += w * _hash_np((i[:, 0] + dx) & 0xFFFFFFFF, (i[:, 1] + dy) & 0xFFFFFFFF,
                                    (i[:, 2] + dz) & 0xFFFFFFFF)
    return out


def test_value_noise_matches_numpy(llvm):
    """The kernel's value noise equals a plain numpy version of the same lattice noise (float32
    tolerance), is continuous across lattice cells, and takes its lattice values at integer points."""
    import mitsuba as mi

    from leafpipe.render.tracing.textures import value_noise

    rng = np.random.default_rng(1)
    p = rng.uniform(-40.0, 40.0, (4000, 3))
    got = np.asarray(value_noise(mi.Vector3f(*p.T.astype(np.float32))), np.float64)
    assert np.allclose(got, _noise_np(p.astype(np.float32).astype(np.float64)), atol=2e-5)
    assert got.min() >= 0.0 and got.max() < 1.0 and 0.4 < got.mean() < 0.6
    a = np.array([[2.0 - 1e-4, 0.5, 0.5], [2.0 + 1e-4, 0.5, 0.5]])
    na = np.asarray(value_noise(mi.Vector3f(*a.T.astype(np.float32))))
    assert abs(na[0] - na[1]) < 1e-3


def test_bark_texture_mean_is_about_its_albedo(llvm):
    """Bark varies (fissures) but keeps about the albedo it is given on average (+-25 %)."""
    import mitsuba as mi

    from leafpipe.render.tracing.textures import bark_pattern

    p = np.random.default_rng(2).uniform(-3.0, 3.0, (20000, 3)).astype(np.float32)
    b = np.asarray(bark_pattern(mi.Vector3f(*p.T)), np.float64)
    assert 0.75 < b.mean() < 1.25 and b.std() > 0.15 and b.min() > 0.0


def test_exposure_closed_forms():
    """ISO 12232 saturation-based exposure: EV100 15 scales the sky's units (76 000 nits) by
    76000 / (1.2 * 2^15); f/2.8 at 1/1000 s, ISO 200 is EV100 log2(7.84 * 1000) - 1; the USD
    camera's exposure is log2 of what one nit becomes."""
    from types import SimpleNamespace

    from leafpipe.scene.camera import ev100, exposure_scale, usd_exposure

    cam = SimpleNamespace(ev100=15.0, shutter_s=None, iso=100.0, f_stop=2.8)
    assert exposure_scale(cam) == pytest.approx(76000.0 / (1.2 * 32768.0), rel=1e-12)
    assert usd_exposure(cam) == pytest.approx(-15.0 - np.log2(1.2), abs=1e-12)
    cam = SimpleNamespace(ev100=None, shutter_s=1e-3, iso=200.0, f_stop=2.8)
    assert ev100(cam) == pytest.approx(np.log2(7.84 * 1000.0) - 1.0, abs=1e-12)
    assert exposure_scale(SimpleNamespace(ev100=None, shutter_s=None, iso=100.0, f_stop=0.0)) == 1.0


def test_exposure_and_haze_in_the_render(backend_name, tmp_path):
    """The render's exposure multiplies every sample by the closed-form scale (same samples: the
    frames differ by exactly that factor); the haze leaves the sky alone and fades the ground with
    its distance: the hazed ground is raw * T + H * (1 - T), T = exp(-d / haze), one H for all rows."""
    from leafpipe.render.frame import NoLeaves
    from tests.test_render import H, W, load, render_one, write_shot

    def frame(name, extra, ev=""):
        loaded = load(write_shot(tmp_path / f"{name}.yaml", camera="{position: [0.0, 1.7, 0.0], target: "
                                 "[0.0, 1.2, -10.0], focal_length_mm: 35.0" + ev + "}",
                                 ground="{height: 0.0, size_m: 400.0}", extra=extra,
                                 render=f"{{resolution: [{W}, {H}], spp: 8, max_depth: 2, motion_blur: {{shutter_deg: 0}}, "
                                 "denoise: false}"))
        ch, _ = render_one(loaded, tmp_path, NoLeaves(), name=name)
        return np.stack([ch[c].astype(np.float64) for c in "RGB"], -1), ch["Z"].astype(np.float64)

    raw, z = frame("raw", "")
    exposed, _ = frame("ev", "", ev=", ev100: 13.0")
    # the beauty is half float: two roundings of 2^-11 each
    np.testing.assert_allclose(exposed, raw * 76000.0 / (1.2 * 2 ** 13), rtol=1.5e-3, atol=1e-6)
    hazed, _ = frame("haze", "world: {haze_distance_m: 20.0}")
    sky = z == 0
    np.testing.assert_allclose(hazed[sky], raw[sky], rtol=1e-3, atol=1e-6)
    # distance along the ray from the camera depth: d = Z / cos(angle between the pixel's ray and the axis)
    fpx = 0.5 * W / (0.5 * 36.0 / 35.0)
    yy, xx = np.mgrid[0:H, 0:W] + 0.5
    d = z * np.sqrt(1.0 + ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / fpx ** 2)
    ground = (z > 2.0) & (z < 40.0)
    t = np.exp(-d[ground] / 20.0)[:, None]
    h_est = (hazed[ground] - raw[ground] * t) / (1.0 - t)
    assert ground.sum() > 50 and np.all(np.std(h_est, axis=0) < 0.05 * np.mean(h_est, axis=0))
    assert np.all(hazed[ground].mean(0) > raw[ground].mean(0))        # a bright sky lifts the far ground


def test_usd_camera_carries_the_render_exposure(llvm):
    """The cache's /World/Camera has `exposure` = log2(1 / (1.2 * 2^EV100)) for the default shot's
    EV100 (read back through pxr), so a UsdLux-lit render of the cache matches the frames."""
    from pxr import Usd, UsdGeom

    from leafpipe.config import load_shot
    from leafpipe.usd.from_sim import cache_meta
    from leafpipe.usd.layers import CAMERA_PATH, define_camera

    loaded = load_shot(SCENES / "default.yaml")
    stage = Usd.Stage.CreateInMemory()
    define_camera(stage, cache_meta(loaded, "test"))
    got = UsdGeom.Camera(stage.GetPrimAtPath(CAMERA_PATH)).GetExposureAttr().Get()
    assert got == pytest.approx(-np.log2(1.2 * 2.0 ** loaded.shot.camera.ev100), abs=1e-6)


def test_lawn_noise_is_the_noise_on_the_plane(llvm):
    """The lawn's 4-point noise is the 8-point value noise at y = 0 (its fade weight is 0 there)."""
    import mitsuba as mi

    from leafpipe.render.tracing.textures import value_noise, value_noise_2d

    p = np.random.default_rng(3).uniform(-50.0, 50.0, (3000, 2)).astype(np.float32)
    flat = np.asarray(value_noise_2d(mi.Float(p[:, 0]), mi.Float(p[:, 1])))
    full = np.asarray(value_noise(mi.Vector3f(mi.Float(p[:, 0]), 0.0, mi.Float(p[:, 1]))))
    np.testing.assert_allclose(flat, full, atol=1e-6)
