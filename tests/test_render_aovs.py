"""AOV values through the renderer: albedo and N of known surfaces, Z as the closest sample,
Cryptomatte mattes of ground, trunks and PLY/OBJ set pieces, header values, DWAA parts.

Rendered through :func:`leafpipe.render.frame.render_frames` and read back with OpenEXR. The
expected values are closed forms: the configured sRGB colour decoded by the IEC formula and taken
to the output space by colour-science's matrix, plane normals, camera depths of planes parallel
to the image, pinhole projections, the published primaries of ACEScg (AP1, ACES white) and Rec.709.
"""

from __future__ import annotations

import fractions
import math

import numpy as np
import OpenEXR
import pytest

from imaging import (Quads, crypto_id, crypto_matte, facing_quad, focal_px, load, manifest, project, render_one, rgb,
                     srgb_decode, write_obj_quad, write_ply_quad, write_shot)
from leafpipe.render.frame import NoLeaves

W, H = 64, 36
HALF_ATOL = 2e-3            # half floats near 1: 2^-11 relative, plus the jitter-free AOV values


def to_space(rgb709, space):
    import colour

    if space == "rec709":
        return np.asarray(rgb709, np.float64)
    m = colour.matrix_RGB_to_RGB(colour.RGB_COLOURSPACES["ITU-R BT.709"], colour.RGB_COLOURSPACES["ACEScg"],
                                 chromatic_adaptation_transform="Bradford")
    return np.asarray(rgb709, np.float64) @ np.asarray(m).T


# ----------------------------------------------------------------------------- albedo and N
@pytest.mark.parametrize("space", ["acescg", "rec709"])
def test_albedo_and_normal_of_the_ground(backend_name, tmp_path, space):
    """An oblique view of a large ground of colour #a06040: wherever the pixel is all ground, the
    albedo is that colour, sRGB-decoded and in the output space, and N is the plane's +Y."""
    loaded = load(write_shot(tmp_path / "s.yaml", camera="{position: [0.0, 4.0, 6.0], target: [0.0, 0.0, 0.0]}",
                             ground="{height: 0.0, size_m: 200.0, colour: '#a06040'}", colour_space=space))
    ch, _ = render_one(loaded, tmp_path, NoLeaves())
    full = ch["A"].astype(np.float64) == 1.0
    assert full.sum() > 0.5 * W * H
    want = to_space(srgb_decode(np.array([0xa0, 0x60, 0x40]) / 255.0), space)
    np.testing.assert_allclose(rgb(ch, "albedo.")[full], np.broadcast_to(want, (full.sum(), 3)), rtol=2e-3)
    np.testing.assert_allclose(rgb(ch, "N.", "XYZ")[full], np.broadcast_to([0.0, 1.0, 0.0], (full.sum(), 3)),
                               atol=HALF_ATOL)


def _tilted_quad(tilt_deg, flip=False):
    """A 1.6 m square leaf at the origin, tilted by ``tilt_deg`` about +X (its normal goes from +Z
    towards +Y); ``flip`` reverses the winding (geometric normal away from the camera)."""
    c = np.array(facing_quad(0.0, 0.0, 0.8))
    a = math.radians(tilt_deg)
    rot = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    c = c @ rot.T + [0.0, 1.0, 0.0]
    return c[::-1] if flip else c, rot @ [0.0, 0.0, 1.0]


@pytest.mark.parametrize("flip", [False, True])
def test_normal_of_a_tilted_leaf_faces_the_camera(backend_name, tmp_path, flip):
    """Where the leaf covers the whole pixel, N is the leaf's plane normal (tilted 30 degrees
    towards +Y), on the side facing the camera whichever way the quad is wound."""
    corners, normal = _tilted_quad(-30.0, flip)
    loaded = load(write_shot(tmp_path / "s.yaml", spp=2, aov_spp=8))
    ch, _ = render_one(loaded, tmp_path, Quads([corners], species=1))
    full = crypto_matte(ch, "leaf.0", "CryptoLeaf") > 0.999
    assert full.sum() > 50
    np.testing.assert_allclose(rgb(ch, "N.", "XYZ")[full], np.broadcast_to(normal, (full.sum(), 3)), atol=HALF_ATOL)


# ----------------------------------------------------------------------------- Z
def test_z_is_the_closest_sample(backend_name, tmp_path):
    """An oak leaf at 5 m in front of an OBJ wall at 8 m: every pixel the leaf touches, even
    partly, has the leaf's depth 5 (the closest sample, not a blend); the wall's pixels 8."""
    write_obj_quad(tmp_path / "wall.obj", facing_quad(0.0, 1.0, 3.0, z=-3.0))
    loaded = load(write_shot(tmp_path / "s.yaml", aov_spp=16, set_="[{name: wall, file: wall.obj}]"))
    ch, _ = render_one(loaded, tmp_path, Quads([facing_quad(0.0, 1.0, 0.7)], species=1))
    leaf = crypto_matte(ch, "leaf.0", "CryptoLeaf")
    wall = crypto_matte(ch, "wall", "CryptoObject")
    partial = (leaf > 0) & (leaf < 1) & (wall > 0)
    assert partial.sum() > 20 and (leaf == 1).sum() > 20
    np.testing.assert_allclose(ch["Z"][leaf > 0], 5.0, rtol=1e-5)
    np.testing.assert_allclose(ch["Z"][(leaf == 0) & (wall == 1)], 8.0, rtol=1e-5)


# ----------------------------------------------------------------------------- Cryptomatte
def _ground_fraction(width, height, eye, target, ground_half, sub=6, margin=0.25):
    """Fraction of each pixel's sub-points whose pinhole ray meets the ground square (y = 0,
    |x|, |z| < ground_half): a ray-plane intersection per point. The points span the pixel and
    ``margin`` px beyond at a spacing of 0.25 px, so 0 means no ground in the pixel (straight edges)
    and 1 the whole pixel on the ground."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    fwd = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(fwd, [0, 1, 0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    f = focal_px(width)
    t = (np.arange(sub) + 0.5) / sub * (1 + 2 * margin) - margin
    ys, xs = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    px = (xs[..., None, None] + t[None, None, None, :] - 0.5 * width) / f
    py = (ys[..., None, None] + t[None, None, :, None] - 0.5 * height) / f
    d = fwd + px[..., None] * right - py[..., None] * up
    s = -eye[1] / np.where(d[..., 1] < 0, d[..., 1], -1e-30)
    hit = (d[..., 1] < 0) & (np.abs(eye[0] + s * d[..., 0]) < ground_half) & (np.abs(eye[2] + s * d[..., 2]) < ground_half)
    return hit.reshape(height, width, -1).mean(-1)


def test_cryptomatte_mattes_of_ground_trunk_and_set_pieces(backend_name, tmp_path):
    """Ground, a procedural trunk, an OBJ and a PLY set piece: the manifest names each with the ID
    its name hashes to, and each matte lies where the object projects."""
    write_obj_quad(tmp_path / "rock.obj", facing_quad(0.0, 0.0, 0.5))
    write_ply_quad(tmp_path / "slab.ply", facing_quad(0.0, 0.0, 0.5))
    set_ = ("[{name: rock, file: rock.obj, translate: [1.8, 1.6, 0.0]}, "
            "{name: slab, file: slab.ply, translate: [0.8, 0.5, 0.0], scale: 0.6}]")
    eye, target = (0.0, 1.0, 9.0), (0.0, 1.0, 0.0)
    loaded = load(write_shot(tmp_path / "s.yaml", res=(96, 54), aov_spp=16, set_=set_,
                             camera="{position: [0.0, 1.0, 9.0], target: [0.0, 1.0, 0.0]}",
                             ground="{height: 0.0, size_m: 30.0}",
                             emitters="[{name: oak, center: [-2.0, 3.0, 0.0], radii: [1.0, 1.0, 1.0], trunk: true}]"))
    ch, hd = render_one(loaded, tmp_path, NoLeaves())
    names = manifest(hd, "CryptoObject")
    assert names == {n: f"{int(crypto_id(n)):08x}" for n in
                                                ("ground", "oak_trunk", "rock", "slab")}
    total = sum(crypto_matte(ch, n, "CryptoObject") for n in names)
    np.testing.assert_allclose(total, ch["A"].astype(np.float64), atol=2e-3)      # mattes partition alpha
    # set pieces: the matte is 1 inside the projected square (1 px in), 0 beyond 1 px outside
    for name, centre, half in (("rock", (1.8, 1.6), 0.5), ("slab", (0.8, 0.5), 0.3)):
        m = crypto_matte(ch, name, "CryptoObject")
        (x0, y0), (x1, y1) = project([[centre[0] - half, centre[1] + half, 0.0],
                                      [centre[0] + half, centre[1] - half, 0.0]], 96, 54, eye)
        ys, xs = np.mgrid[0:54, 0:96] + 0.5
        inside = (xs > x0 + 1) & (xs < x1 - 1) & (ys > y0 + 1) & (ys < y1 - 1)
        outside = (xs < x0 - 1) | (xs > x1 + 1) | (ys < y0 - 1) | (ys > y1 + 1)
        assert inside.sum() >= 4, name
        np.testing.assert_allclose(m[inside], 1.0, atol=1e-6, err_msg=name)
        assert m[outside].max() == 0.0, name
    # the trunk: a thin vertical column over x = -2 between the ground (y = 0) and the canopy (y = 3)
    trunk = crypto_matte(ch, "oak_trunk", "CryptoObject")
    (xa, ytop), (_, ybot) = project([[-2.0, 3.0, 0.0], [-2.0, 0.0, 0.0]], 96, 54, eye)
    ys, xs = np.nonzero(trunk > 0)
    assert trunk.sum() > 5
    assert abs(np.average(xs + 0.5, weights=trunk[ys, xs]) - xa) < 1.0
    assert np.abs(xs + 0.5 - xa).max() < 0.5 * focal_px(96) / 9.0 + 1      # radius < 0.5 m
    assert ys.min() >= math.floor(ytop) - 1 and ys.max() <= math.ceil(ybot)
    # the ground: where the pixel's rays all meet the 30 m square and no other object is near
    frac = _ground_fraction(96, 54, eye, target, 15.0)
    others = sum(crypto_matte(ch, n, "CryptoObject") for n in ("oak_trunk", "rock", "slab"))
    from scipy.ndimage import binary_dilation
    clear = ~binary_dilation(others > 0, iterations=2)
    g = crypto_matte(ch, "ground", "CryptoObject")
    assert (clear & (frac == 1)).sum() > 500
    np.testing.assert_allclose(g[clear & (frac == 1)], 1.0, atol=1e-6)
    # no ground above the horizon (beyond the square, below it, the horizon fix may extend the ground)
    assert g[_ground_fraction(96, 54, eye, target, np.inf) == 0].max() == 0.0


# ----------------------------------------------------------------------------- header values
ACESCG_XY = (0.713, 0.293, 0.165, 0.830, 0.128, 0.044, 0.32168, 0.33767)   # AP1 + ACES white (S-2014-004)
REC709_XY = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)           # ITU-R BT.709 + D65


@pytest.mark.parametrize("space,fps,xy,rate", [("acescg", "24", ACESCG_XY, fractions.Fraction(24, 1)),
                                               ("rec709", "'24000/1001'", REC709_XY, fractions.Fraction(24000, 1001))])
def test_header_chromaticities_and_fps_values(backend_name, tmp_path, space, fps, xy, rate):
    """The file's chromaticities are the output space's published primaries and white, and
    framesPerSecond is the exact rational (read with OpenEXR itself)."""
    loaded = load(write_shot(tmp_path / "s.yaml", res=(8, 4), spp=1, aov_spp=1, colour_space=space, fps=fps))
    render_one(loaded, tmp_path, NoLeaves())
    hd = OpenEXR.File(str(tmp_path / "out" / "t.0001.exr")).header()
    np.testing.assert_allclose(hd["chromaticities"], xy, atol=1e-5)     # float32 attribute
    got = hd["framesPerSecond"]
    assert fractions.Fraction(got) == rate and fractions.Fraction(got).denominator == rate.denominator
    assert hd["leafpipe/colourSpace"] == space


# ----------------------------------------------------------------------------- DWAA
def test_dwaa_beauty_part_and_lossless_aovs(backend_name, tmp_path):
    """outputs.exr.compression dwaa: the beauty R, G, B, A in a DWAA part, every AOV in a lossless
    part, bit-identical to the ZIP render of the same frame (the seeds do not depend on the
    compression); the beauty within DWAA's loss of it."""
    rng = np.random.default_rng(2)
    centres = rng.uniform([-1.5, 0.3, -1.0], [1.5, 1.7, 0.5], (60, 3))
    leaves = Quads([facing_quad(c[0], c[1], 0.12, c[2]) for c in centres], species=2)
    res = (128, 72)              # DWAA works on 32-line blocks: give it a few
    zipped = load(write_shot(tmp_path / "z.yaml", res=res, compression="zip"))
    dwaa = load(write_shot(tmp_path / "d.yaml", res=res, compression="dwaa"))
    ref, _ = render_one(zipped, tmp_path, leaves, name="zip")
    render_one(dwaa, tmp_path, leaves, name="dwaa")
    f = OpenEXR.File(str(tmp_path / "dwaa" / "t.0001.exr"), separate_channels=True)
    parts = {p.header["compression"]: p for p in f.parts}
    assert set(parts) == {OpenEXR.DWAA_COMPRESSION, OpenEXR.ZIP_COMPRESSION}
    beauty, aovs = parts[OpenEXR.DWAA_COMPRESSION].channels, parts[OpenEXR.ZIP_COMPRESSION].channels
    assert sorted(beauty) == ["A", "B", "G", "R"]
    assert sorted(aovs) == sorted(set(ref) - set("RGBA"))
    for name, c in aovs.items():
        assert c.pixels.dtype == ref[name].dtype and np.array_equal(c.pixels.view(np.uint8), ref[name].view(np.uint8)), name
    # A is not a colour channel for DWAA: stored losslessly even in the DWAA part
    np.testing.assert_array_equal(beauty["A"].pixels, ref["A"])
    b, r = np.stack([beauty[c].pixels.astype(np.float64) for c in "RGB"], -1), rgb(ref)
    assert np.abs(b - r).mean() < 0.02 * np.abs(r).mean()         # DWAA at level 45: ~1 % mean error
    assert not np.array_equal(b, r)                                  # and lossy indeed
