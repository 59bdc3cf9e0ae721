"""Optics and scene features through the renderer: motion-blur sub-frame timing, thin-lens depth
of field, constant environment maps, PLY/OBJ set pieces in the USD cache, the ACEScg default
beauty, and --res / --spp invalidating a kept frame.

References are closed forms: the pinhole shift of a plane moving parallel to the image, the
circle of confusion ``D = 2 R f_px |1/d_f - 1/d|`` of a thin lens of aperture radius
``R = focal / (2 N)`` (a uniform disc, whose edge spread function is the disc's chord area), the
radiance ``albedo x L`` of a diffuse plane under a constant environment ``L``, and
colour-science's Rec.709 -> ACEScg matrix. Monte Carlo noise is handled by comparing means over
many pixels (the tolerance of each test says what it covers).
"""

from __future__ import annotations


import numpy as np
import pytest

from imaging import (Quads, crypto_matte, disc_edge_spread, facing_quad, focal_px, load, render_one, rgb, srgb_decode,
                     write_constant_envmap, write_obj_quad, write_ply_quad, write_shot)
from leafpipe.render.frame import NoLeaves


def acescg(rgb709):
    import colour

    m = colour.matrix_RGB_to_RGB(colour.RGB_COLOURSPACES["ITU-R BT.709"], colour.RGB_COLOURSPACES["ACEScg"],
                                 chromatic_adaptation_transform="Bradford")
    return np.asarray(rgb709, np.float64) @ np.asarray(m).T


# ----------------------------------------------------------------------------- motion blur
def test_motion_blur_smears_a_moving_leaf_over_the_shutter(backend_name, tmp_path):
    """A dark leaf parallel to the image at 5 m moves 32 px per frame to the right, in front of a
    constant white environment. With a 180 degree shutter and 4 sub-frame samples (offsets -3/16,
    -1/16, 1/16, 3/16 of a frame about the frame) the frame is the mean of the still leaf shifted
    by -6, -2, 2 and 6 px: a smear 12 px wider than the leaf.

    Reference: a still render of the leaf at the frame's position, shifted (an in-plane move at
    constant depth is an exact image translation; the light is at infinity, so the shading does not
    change). Compared: column sums over 40 rows of the leaf's contrast ``1 - luminance`` (the
    background is exactly 1), 16 spp; noise ~1 % of the peak. A 360 degree shutter (shifts
    -12..12 px) or none misses by > 20 % of the peak."""
    w, h = 96, 48
    v = 32.0 * 5.0 / focal_px(w)                      # m per frame: 32 px at 5 m
    corners = np.array(facing_quad(-0.6, 1.0, 0.5))
    write_constant_envmap(tmp_path / "white.exr", (1.0, 1.0, 1.0))
    common = dict(res=(w, h), spp=16, aov_spp=1, lighting="{type: envmap, envmap: white.exr}",
                  ground="{height: -50.0, size_m: 1.0, colour: '#ffffff'}")
    moving = write_shot(tmp_path / "m.yaml", shutter="{shutter_deg: 180, samples: 4}", **common)
    still = write_shot(tmp_path / "s.yaml", **common)
    dark = (0.05, 0.05, 0.05)
    ch, _ = render_one(load(moving), tmp_path, Quads([corners], tint=dark, displacement=(v, 0, 0)), frame=2, name="m")
    ref, _ = render_one(load(still), tmp_path, Quads([corners + [v, 0, 0]], tint=dark), frame=1, name="s")
    blur = (1.0 - rgb(ch).mean(-1))[4:44].sum(0)
    leaf = (1.0 - rgb(ref).mean(-1))[4:44].sum(0)

    def smeared(shifts):
        return np.mean([np.roll(leaf, s) for s in shifts], axis=0)

    peak = leaf.max()
    want = smeared([-6, -2, 2, 6])
    assert np.abs(blur - want).max() < 0.06 * peak, np.abs(blur - want).max() / peak
    for wrong in ([-12, -4, 4, 12], [0, 0, 0, 0]):           # the comparison discriminates
        assert np.abs(smeared(wrong) - want).max() > 0.2 * peak


# ----------------------------------------------------------------------------- depth of field
def test_thin_lens_blurs_an_out_of_focus_edge_over_the_circle_of_confusion(backend_name, tmp_path):
    """f/0.5 at 100 mm focused at 5 m: the left edge of a plane at 5 m is sharp (a step at the
    pixel boundary of its projection), the same edge of a plane at 20 m is blurred by a disc of
    D = 2 R f_px |1/5 - 1/20| = 10.7 px (R = 0.1 m). The planes are grey, the environment a
    constant white, so each row's profile normalised between its two levels is the disc's edge
    spread function box-filtered by the pixel.

    Tolerance: 0.06 on a normalised profile averaged over 20 rows at 64 spp (noise < 0.02); a
    circle of confusion 25 % smaller or larger misses by more."""
    w, h, focal, n_stop, d_f, d_far = 128, 64, 100.0, 0.5, 5.0, 20.0
    write_constant_envmap(tmp_path / "white.exr", (1.0, 1.0, 1.0))
    write_obj_quad(tmp_path / "near.obj", [[0, 1.0, 0], [3, 1.0, 0], [3, 3, 0], [0, 3, 0]])
    write_obj_quad(tmp_path / "far.obj", [[0, -5, -15], [8, -5, -15], [8, 1.0, -15], [0, 1.0, -15]])
    shot = write_shot(tmp_path / "s.yaml", res=(w, h), spp=64, aov_spp=1,
                      camera=f"{{position: [0.0, 1.0, 5.0], target: [0.0, 1.0, 0.0], focal_length_mm: {focal}, "
                      f"f_stop: {n_stop}, focus_distance_m: {d_f}}}",
                      ground="{height: -50.0, size_m: 1.0, colour: '#ffffff'}",
                      lighting="{type: envmap, envmap: white.exr}",
                      set_="[{name: near, file: near.obj, colour: [0.5, 0.5, 0.5]}, "
                           "{name: far, file: far.obj, colour: [0.5, 0.5, 0.5]}]")
    ch, _ = render_one(load(shot), tmp_path, NoLeaves())
    lum = rgb(ch).mean(-1)
    f_px = w * focal / 36.0
    diameter = 2 * (focal / 1000 / (2 * n_stop)) * f_px * abs(1 / d_f - 1 / d_far)
    edge = 0.5 * w                                              # x = 0 projects to the centre column

    def profile(rows):
        p = lum[rows].mean(0)
        return (p[:20].mean() - p) / (p[:20].mean() - p[-20:].mean())    # 0 background, 1 plane

    def expected(d):
        sub = (np.arange(16) + 0.5) / 16
        c = np.arange(w)[:, None] + sub[None] - edge
        return disc_edge_spread(c, d).mean(1) if d > 0 else (c > 0).mean(1)

    sharp, blurred = profile(slice(4, 24)), profile(slice(40, 60))
    np.testing.assert_allclose(sharp, expected(0.0), atol=0.06)
    np.testing.assert_allclose(blurred, expected(diameter), atol=0.06)
    for wrong in (0.75 * diameter, 1.25 * diameter):
        assert np.abs(blurred - expected(wrong)).max() > 0.06


# ----------------------------------------------------------------------------- envmap, ACEScg
@pytest.mark.parametrize("space", [None, "rec709"])
def test_constant_envmap_lights_a_diffuse_plane_to_albedo_times_radiance(backend_name, tmp_path, space):
    """A constant EXR environment of Rec.709 radiance L (scaled by envmap_scale 1.5) lights a
    diffuse OBJ plane facing the camera: the plane's pixels read albedo x L and the background L,
    in ACEScg by default (colour-science's matrix) or Rec.709.

    The ground (far below) is white: under a constant environment a white diffuse ground has
    radiance L too, so the plane sees L in every direction whatever the ground's extent.
    Tolerance: 1.5 % on means over > 300 pixels (MIS between light and BSDF sampling is not
    zero-variance; the mean's error at 16 spp is ~0.2 %)."""
    radiance = np.array([0.8, 0.4, 0.1]) * 1.5
    write_constant_envmap(tmp_path / "env.exr", radiance / 1.5)
    write_obj_quad(tmp_path / "plane.obj", facing_quad(0.0, 1.0, 0.9))
    shot = write_shot(tmp_path / "s.yaml", spp=16, aov_spp=4, max_depth=4, colour_space=space,
                      ground="{height: -50.0, size_m: 1.0, colour: '#ffffff'}",
                      lighting="{type: envmap, envmap: env.exr, envmap_scale: 1.5}",
                      set_="[{name: plane, file: plane.obj, colour: '#9a9a9a'}]")
    ch, hd = render_one(load(shot), tmp_path, NoLeaves())
    assert hd["leafpipe/colourSpace"] == (space or "acescg")
    albedo = srgb_decode(0x9a / 255.0)
    conv = acescg if space is None else (lambda x: np.asarray(x))
    plane = crypto_matte(ch, "plane", "CryptoObject") == 1.0
    from scipy.ndimage import binary_erosion

    background = binary_erosion(ch["A"].astype(np.float64) == 0.0, iterations=2)   # no plane edge in reach
    assert plane.sum() > 300 and background.sum() > 300
    b = rgb(ch)
    np.testing.assert_allclose(b[plane].mean(0), conv(albedo * radiance), rtol=0.015)
    np.testing.assert_allclose(b[background].mean(0), conv(radiance), rtol=2e-3)     # primary rays: exact


# ----------------------------------------------------------------------------- set pieces in USD
def test_ply_and_obj_set_pieces_in_the_usd_cache(tmp_path, capsys):
    """`leafpipe cache` writes the OBJ and PLY set pieces as meshes under /World/Set whose points
    are the files' vertices scaled and translated as the shot says."""
    from pxr import Usd, UsdGeom

    from leafpipe.cli import main

    corners = np.array(facing_quad(0.0, 0.0, 0.5))
    write_obj_quad(tmp_path / "rock.obj", corners)
    write_ply_quad(tmp_path / "slab.ply", corners)
    shot = write_shot(tmp_path / "s.yaml", set_="[{name: rock, file: rock.obj, translate: [1.0, 2.0, -3.0]}, "
                      "{name: slab, file: slab.ply, translate: [0.5, 0.0, 1.0], scale: 2.0}]")
    assert main(["cache", str(shot), "--out", str(tmp_path / "c")]) == 0, capsys.readouterr().err
    stage = Usd.Stage.Open(str(tmp_path / "c" / "t.usdc"))
    for name, t, s in (("rock", [1.0, 2.0, -3.0], 1.0), ("slab", [0.5, 0.0, 1.0], 2.0)):
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/Set/{name}"))
        assert mesh, name
        pts = np.array(mesh.GetPointsAttr().Get(), np.float64)
        np.testing.assert_allclose(np.sort(pts, 0), np.sort(corners * s + t, 0), atol=1e-6, err_msg=name)
        assert sum(mesh.GetFaceVertexCountsAttr().Get()) == 6


# ----------------------------------------------------------------------------- kept frames
@pytest.mark.slow
def test_res_and_spp_invalidate_a_kept_frame(tmp_path, capsys):
    """A complete frame is kept when the same command runs again, and re-rendered when --spp or
    --res changes (the frame it holds is not the frame asked for)."""
    from leafpipe.cli import main
    from leafpipe.render.outputs.exr import read_exr

    shot = write_shot(tmp_path / "s.yaml", aov_spp=1)
    out = tmp_path / "r"
    exr = out / "t.0001.exr"
    base = ["render", str(shot), "--out", str(out), "--frames", "1"]

    def run(*extra):
        assert main([*base, *extra]) == 0
        return capsys.readouterr().err

    run("--res", "16x8", "--spp", "1")
    stamp = exr.stat().st_mtime_ns
    assert "kept 1 complete frame" in run("--res", "16x8", "--spp", "1") and exr.stat().st_mtime_ns == stamp
    err = run("--res", "16x8", "--spp", "2")
    assert "kept" not in err and exr.stat().st_mtime_ns != stamp
    assert "kept 1 complete frame" in run("--res", "16x8", "--spp", "2")
    assert "kept" not in run("--res", "20x10", "--spp", "2")
    assert read_exr(exr)[0]["R"].shape == (10, 20)
