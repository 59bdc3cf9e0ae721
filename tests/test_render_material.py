"""The leaf material through the renderer: the atlas mask, the per-leaf tint, principledthin.

Each test renders a tiny shot through :func:`leafpipe.render.frame.render_frames` (the public
entry point) and reads the EXR back with OpenEXR. References are independent of the renderer:
the atlas silhouette and detail arrays (the *inputs* of the material) sampled at the closed-form
pinhole projection of each pixel, colour-science's matrix for the output space, and a scene the
test assembles itself from Mitsuba's own plugins (``mask``, ``principledthin``, ``bitmap``).
"""

from __future__ import annotations

import math

import numpy as np

from imaging import Quads, facing_quad, focal_px, load, render_one, rgb, crypto_matte, write_shot
from leafpipe.render.frame import NoLeaves

W, H = 96, 64
CX, CY, HALF = 0.0, 1.0, 1.5          # one big maple leaf in the plane z = 0, 5 m from the camera
DEPTH = 5.0
SUB = 6                               # sub-pixel points per axis of the footprint reference


def footprint_uv(cx, cy, half, width=W, height=H, sub=SUB, margin=0.25):
    """Leaf (u, v) of ``sub`` x ``sub`` points spread over each pixel (and ``margin`` px beyond,
    for the bilinear texture filter), from the pinhole projection onto the plane z = 0:
    (H, W, sub*sub) arrays each."""
    f = focal_px(width)
    t = (np.arange(sub) + 0.5) / sub * (1 + 2 * margin) - margin
    ys, xs = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    px = xs[..., None, None] + t[None, None, None, :]
    py = ys[..., None, None] + t[None, None, :, None]
    wx = (px - 0.5 * width) * DEPTH / f
    wy = 1.0 - (py - 0.5 * height) * DEPTH / f
    u, v = np.broadcast_arrays((wx - (cx - half)) / (2 * half), (wy - (cy - half)) / (2 * half))
    return u.reshape(height, width, -1), v.reshape(height, width, -1)


def sample_texture(tex, u, v):
    """Bilinear lookup of a (size, size) texture at (u, v) (texel centres at (i + 0.5) / size, row i
    follows v: the atlas convention); outside [0, 1] the leaf's cell reads 0."""
    n = tex.shape[0]
    x, y = u * n - 0.5, v * n - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    pad = np.pad(tex, 1)

    def at(i, j):
        return pad[np.clip(i + 1, 0, n + 1), np.clip(j + 1, 0, n + 1)]

    out = (at(y0, x0) * (1 - fx) * (1 - fy) + at(y0, x0 + 1) * fx * (1 - fy)
           + at(y0 + 1, x0) * (1 - fx) * fy + at(y0 + 1, x0 + 1) * fx * fy)
    inside = (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
    return np.where(inside, out, 0.0)


def opacity_classes(cx=CX, cy=CY, half=HALF):
    """Pixels whose whole footprint is opaque, and pixels inside the quad whose whole footprint is
    transparent, from the maple silhouette of the atlas."""
    from leafpipe.scene.atlas import leaf_opacity

    u, v = footprint_uv(cx, cy, half)
    op = sample_texture(leaf_opacity("maple", 256).astype(np.float64), u, v)
    inside = ((u > 0) & (u < 1) & (v > 0) & (v < 1)).all(-1)
    return op.min(-1) >= 0.999, inside & (op.max(-1) <= 1e-6)


def test_atlas_mask_lets_the_sky_through_transparent_texels(backend_name, tmp_path):
    """Inside the leaf's square, transparent texels show the sky (beauty as without the leaf,
    alpha 0, no matte); opaque texels hide it (alpha 1, matte 1, a different colour)."""
    loaded = load(write_shot(tmp_path / "s.yaml", res=(W, H), spp=8, aov_spp=8))
    ch, _ = render_one(loaded, tmp_path, Quads([facing_quad(CX, CY, HALF)], species=0, tint=(0.8, 0.2, 0.1)))
    sky, _ = render_one(loaded, tmp_path, NoLeaves(), name="sky")
    opaque, clear = opacity_classes()
    # enough pixels of each kind, and the clear ones lie inside the quad's projection: a square
    # leaf (no mask) would cover them
    assert opaque.sum() > 400 and clear.sum() > 300, (opaque.sum(), clear.sum())
    alpha = ch["A"].astype(np.float64)
    matte = crypto_matte(ch, "leaf.0", "CryptoLeaf")
    np.testing.assert_array_equal(alpha[opaque], 1.0)
    np.testing.assert_array_equal(alpha[clear], 0.0)
    np.testing.assert_allclose(matte[opaque], 1.0, atol=1e-6)
    np.testing.assert_array_equal(matte[clear], 0.0)
    b, s = rgb(ch), rgb(sky)
    # transparent texels: the sky seen straight through. Primary rays through a clear texel reach
    # the same sky direction, so only the pixel jitter differs (sky gradient over a pixel: < 1 %).
    np.testing.assert_allclose(b[clear], s[clear], rtol=0.02)
    # opaque texels: the leaf (orange tint, lit by the sky) replaces the blue sky
    ratio = b[opaque].mean(0) / s[opaque].mean(0)
    assert ratio[2] < 0.5 and b[opaque][:, 0].mean() > b[opaque][:, 2].mean(), ratio


def test_tint_reaches_albedo_and_beauty_in_acescg(backend_name, tmp_path):
    """Two leaves, red and blue tinted: the albedo AOV is tint x atlas detail converted to ACEScg
    (per pixel its chromaticity is exactly the tint's, as the detail is grey), and the beauty
    takes each leaf's hue."""
    import colour

    from leafpipe.scene.atlas import leaf_albedo_variation

    half = 0.8
    tints = np.array([[0.8, 0.1, 0.05], [0.05, 0.1, 0.8]])
    corners = [facing_quad(-0.9, 1.0, half), facing_quad(0.9, 1.0, half)]
    loaded = load(write_shot(tmp_path / "s.yaml", res=(W, H), spp=8, aov_spp=16, colour_space="acescg"))
    ch, _ = render_one(loaded, tmp_path, Quads(corners, species=0, tint=tints))
    m = colour.matrix_RGB_to_RGB(colour.RGB_COLOURSPACES["ITU-R BT.709"], colour.RGB_COLOURSPACES["ACEScg"],
                                 chromatic_adaptation_transform="Bradford")
    albedo, beauty = rgb(ch, "albedo."), rgb(ch)
    for k, cx in enumerate((-0.9, 0.9)):
        opaque, _ = opacity_classes(cx, 1.0, half)
        assert opaque.sum() > 60
        want = m @ tints[k]
        # chromaticity: albedo / sum(albedo) per pixel equals the tint's (half floats: 1e-3)
        got = albedo[opaque] / albedo[opaque].sum(-1, keepdims=True)
        np.testing.assert_allclose(got, np.broadcast_to(want / want.sum(), got.shape), atol=2e-3)
        # magnitude: the mean detail multiplier of the atlas over those pixels (MC jitter of 16
        # samples a pixel over a detail map in [0.6, 1]: well under 2 % on the mean)
        u, v = footprint_uv(cx, 1.0, half)
        detail = sample_texture(leaf_albedo_variation("maple", 256).astype(np.float64), u, v).mean(-1)
        np.testing.assert_allclose(albedo[opaque].mean(0), want * detail[opaque].mean(), rtol=0.02)
        hue = beauty[opaque].mean(0)
        assert (hue[0] > 2 * hue[2]) if k == 0 else (hue[2] > 2 * hue[0]), hue


# ----------------------------------------------------------------------------- principledthin
def _quadrant_envmap(path):
    """A lat-long map of four longitude quadrants of different colours (whatever the mapping's
    convention, the leaf's front (+Z) and back (-Z) hemispheres see different light), black below
    the horizon: with a black ground, the ground's extent cannot change the leaf's light."""
    import OpenEXR

    w, h = 32, 16
    q = (np.arange(w) * 4) // w
    cols = np.array([[3.0, 0.4, 0.2], [0.3, 2.0, 0.3], [0.2, 0.3, 1.5], [1.0, 1.0, 1.0]])
    img = np.broadcast_to(cols[q][None], (h, w, 3)).astype(np.float32).copy()
    img[h // 2:] = 0.0                      # lat-long rows run from the zenith (row 0) down
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {c: np.ascontiguousarray(img[..., i]) for i, c in enumerate("RGB")}).write(str(path))
    return path


def _reference_leaf_scene(envmap, tint, spp, roughness=0.6, diff_trans=0.45):
    """The documented leaf material built by hand from Mitsuba plugins: mask(atlas opacity) over
    principledthin(roughness, diff_trans, base_color = tint x atlas detail), on a rectangle with
    the leaf's uv (u along +X, v along +Y), seen by the shot's pinhole camera."""
    import mitsuba as mi

    from leafpipe.scene.atlas import leaf_albedo_variation, leaf_opacity

    base = leaf_albedo_variation("maple", 256)[..., None] * np.asarray(tint, np.float32)
    fov = math.degrees(2 * math.atan(0.5 * 36.0 / 35.0))
    return mi.load_dict({
        "type": "scene", "integrator": {"type": "path", "max_depth": 3},
        "sensor": {"type": "perspective", "fov": fov, "fov_axis": "x",
                   "to_world": mi.ScalarTransform4f().look_at([0, 1, 5], [0, 1, 0], [0, 1, 0]),
                   "sampler": {"type": "independent", "sample_count": spp},
                   "film": {"type": "hdrfilm", "width": W, "height": H, "pixel_format": "rgb",
                            "rfilter": {"type": "box"}}},
        "sky": {"type": "envmap", "filename": str(envmap)},
        "leaf": {"type": "rectangle",
                 "to_world": mi.ScalarTransform4f().translate([CX, CY, 0.0]) @ mi.ScalarTransform4f().scale(HALF),
                 "bsdf": {"type": "mask",
                          "opacity": {"type": "bitmap", "raw": True, "filter_type": "bilinear",
                                      "bitmap": mi.Bitmap(np.ascontiguousarray(leaf_opacity("maple", 256)[..., None]))},
                          "bsdf": {"type": "principledthin", "roughness": roughness, "diff_trans": diff_trans,
                                   "base_color": {"type": "bitmap", "raw": True, "filter_type": "bilinear",
                                                  "bitmap": mi.Bitmap(np.ascontiguousarray(base, np.float32))}}}}})


def test_leaf_material_matches_a_hand_built_principledthin(backend_name, tmp_path):
    """The beauty of a leaf lit from both sides by different colours equals, in the mean over its
    opaque pixels, Mitsuba's render of the documented material (mask + principledthin, roughness
    0.6, diffuse transmission 0.45, base colour tint x detail) built by the test.

    Tolerance: 2 % per channel on a mean over > 400 pixels x 64 spp; the per-pixel standard
    deviation of this scene is about 15 % at 64 spp (measured), so the mean's error is ~0.1 %,
    far below the 2 % band. Diffuse transmission 0 instead of 0.45 moves the mean by > 10 %."""
    import mitsuba as mi

    env = _quadrant_envmap(tmp_path / "env.exr")
    tint = (0.7, 0.35, 0.1)
    spp = 64
    loaded = load(write_shot(tmp_path / "s.yaml", res=(W, H), spp=spp, aov_spp=1,
                             ground="{height: -50.0, size_m: 1.0, colour: '#000000'}",
                             lighting="{type: envmap, envmap: env.exr}"))
    ch, _ = render_one(loaded, tmp_path, Quads([facing_quad(CX, CY, HALF)], species=0, tint=tint))
    ours = rgb(ch)
    opaque, _ = opacity_classes()
    ref = np.asarray(mi.render(_reference_leaf_scene(env, tint, spp), spp=spp, seed=123), np.float64)[..., :3]
    np.testing.assert_allclose(ours[opaque].mean(0), ref[opaque].mean(0), rtol=0.02)
    # the reference discriminates: a leaf without diffuse transmission is clearly different
    opaque_ref = np.asarray(mi.render(_reference_leaf_scene(env, tint, spp, diff_trans=0.0), spp=spp, seed=5),
                            np.float64)[..., :3]
    assert np.abs(opaque_ref[opaque].mean(0) / ref[opaque].mean(0) - 1.0).max() > 0.1
