"""Leaf textures from files (``leaves.species[].textures``): the albedo reaches the albedo AOV (times
the tint), opacity 0 is see-through, the file's top is the leaf's tip, bad files are refused by
``validate`` with one located line, and the USD cache's material references the same files.

References are independent of the code under test: the textures are 16 x 16 images the tests write
with Pillow / OpenEXR, the sRGB decoding curve is written out (``imaging.srgb_decode``), and pixel
classes come from the closed-form projection of the leaf quad (``imaging.project``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pxr import Usd, UsdShade

from conftest import MINIMAL_SHOT, refused
from imaging import Quads, facing_quad, load, project, render_one, rgb, srgb_decode, write_shot

W, H = 64, 48
HALF = 1.2                       # one square leaf of side 2.4 m at z = 0, 5 m from the camera
SRGB = (200, 120, 40)            # the albedo texture's colour, 8-bit sRGB
TINT = (0.9, 1.0, 1.1)


def png(path: Path, pixels: np.ndarray) -> Path:
    """A PNG of uint8 pixels: (16, 16) greyscale, (16, 16, 3) RGB or (16, 16, 4) RGBA."""
    mode = {2: "L", 3: "RGB", 4: "RGBA"}[pixels.ndim if pixels.ndim == 2 else pixels.shape[-1]]
    Image.fromarray(np.ascontiguousarray(pixels, np.uint8), mode=mode).save(path)
    return path


def solid(rgb8, alpha=None) -> np.ndarray:
    img = np.broadcast_to(np.asarray(rgb8, np.uint8), (16, 16, 3))
    return img if alpha is None else np.concatenate([img, np.asarray(alpha, np.uint8)[..., None]], -1)


def quad_pixels(margin=3.0):
    """(inside, upper, lower, left, right) pixel masks of the leaf quad's projection, each at least
    ``margin`` px inside its region (the bilinear filter and pixel footprints stay clear of edges)."""
    (x0, y1), (x1, y0) = project([[-HALF, 1.0 - HALF, 0.0], [HALF, 1.0 + HALF, 0.0]], W, H)
    ys, xs = np.mgrid[0:H, 0:W] + 0.5
    inside = (xs > x0 + margin) & (xs < x1 - margin) & (ys > y0 + margin) & (ys < y1 - margin)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    return (inside, inside & (ys < cy - margin), inside & (ys > cy + margin),
            inside & (xs < cx - margin), inside & (xs > cx + margin))


def textured_shot(tmp_path: Path, textures: str, **kw) -> Path:
    return write_shot(tmp_path / "s.yaml", res=(W, H), spp=4, aov_spp=8,
                      species=f"maple, textures: {{{textures}}}", **kw)


def leaf(tint=TINT):
    return Quads([facing_quad(0.0, 1.0, HALF)], species=0, tint=tint)


# ----------------------------------------------------------------------------- render
def test_solid_albedo_is_the_texture_times_the_tint(backend_name, tmp_path):
    """A solid-colour RGBA albedo (alpha 255 everywhere): every pixel of the quad is leaf, and its
    albedo AOV is the tint x the texture's sRGB-decoded colour (not the procedural detail)."""
    png(tmp_path / "a.png", solid(SRGB, np.full((16, 16), 255)))
    loaded = load(textured_shot(tmp_path, "albedo: a.png"))
    ch, _ = render_one(loaded, tmp_path, leaf())
    inside = quad_pixels()[0]
    assert inside.sum() > 300
    want = np.asarray(TINT) * srgb_decode(np.asarray(SRGB) / 255.0)
    albedo = rgb(ch, "albedo.")[inside]
    np.testing.assert_allclose(albedo, np.broadcast_to(want, albedo.shape), rtol=2e-3)
    # the alpha channel (opacity) is 1 everywhere: the whole square is leaf, no procedural silhouette
    np.testing.assert_array_equal(ch["A"][inside], 1.0)


def test_colours_default_to_white_under_an_albedo(tmp_path):
    """With an albedo and no colours, the tint is a variation around 1 (the scan shows as it is);
    colours given still tint it; without textures the old default stays."""
    png(tmp_path / "a.png", solid(SRGB))
    sp = load(textured_shot(tmp_path, "albedo: a.png")).shot.leaves.species[0]
    assert sp.colours == ["#ffffff"]
    given = write_shot(tmp_path / "g.yaml", species="maple, colours: ['#ff0000'], textures: {albedo: a.png}")
    assert load(given).shot.leaves.species[0].colours == ["#ff0000"]
    assert load(write_shot(tmp_path / "p.yaml")).shot.leaves.species[0].colours == ["#c8581e"]


def test_opacity_zero_is_see_through_and_the_file_top_is_the_tip(backend_name, tmp_path):
    """An opacity map 0 in its top half: the upper half of the leaf (towards its tip, world +Y) shows
    the sky (alpha 0), the lower half is leaf (alpha 1). The same from an RGBA albedo's alpha when
    no opacity map is given."""
    half = np.zeros((16, 16), np.uint8)
    half[8:] = 255                                      # image rows 8..15: the bottom half
    png(tmp_path / "o.png", half)
    png(tmp_path / "a.png", solid(SRGB, half))
    _, upper, lower, _, _ = quad_pixels()
    for i, textures in enumerate(("albedo: a.png", "opacity: o.png")):
        sub = tmp_path / str(i)
        sub.mkdir()
        for f in ("o.png", "a.png"):
            (sub / f).write_bytes((tmp_path / f).read_bytes())
        ch, _ = render_one(load(textured_shot(sub, textures)), sub, leaf())
        alpha = ch["A"].astype(np.float64)
        np.testing.assert_array_equal(alpha[upper], 0.0)
        np.testing.assert_array_equal(alpha[lower], 1.0)


def test_opacity_map_drops_leaf_coverage(backend_name, tmp_path):
    """A checker opacity (half its texels 0) halves the leaf's coverage of its square against a
    fully opaque map."""
    checker = np.where((np.add.outer(np.arange(16) // 4, np.arange(16) // 4) % 2) == 0, 255, 0)
    png(tmp_path / "full.png", np.full((16, 16), 255))
    png(tmp_path / "half.png", checker)
    inside = quad_pixels()[0]
    cover = {}
    for name in ("full", "half"):
        ch, _ = render_one(load(textured_shot(tmp_path, f"opacity: {name}.png")), tmp_path, leaf(), name=name)
        cover[name] = ch["A"].astype(np.float64)[inside].mean()
    assert cover["full"] == 1.0
    assert 0.4 < cover["half"] < 0.6, cover


def test_exr_albedo_is_linear(backend_name, tmp_path):
    """An EXR albedo is used as stored (linear Rec.709), no sRGB decoding."""
    import OpenEXR

    lin = (0.3, 0.2, 0.05)
    chans = {c: np.full((16, 16), v, np.float32) for c, v in zip("RGB", lin, strict=True)}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 chans).write(str(tmp_path / "a.exr"))
    png(tmp_path / "o.png", np.full((16, 16), 255))
    ch, _ = render_one(load(textured_shot(tmp_path, "albedo: a.exr, opacity: o.png")), tmp_path, leaf())
    inside = quad_pixels()[0]
    albedo = rgb(ch, "albedo.")[inside]
    np.testing.assert_allclose(albedo, np.broadcast_to(np.asarray(TINT) * lin, albedo.shape), rtol=2e-3)


# ----------------------------------------------------------------------------- validate
@pytest.mark.slow
@pytest.mark.parametrize("role, name, make, fragment", [
    ("albedo", "missing.png", None, "not found"),
    ("albedo", "junk.png", lambda p: p.write_bytes(b"\x89PNG not really"), "cannot read image"),
    ("opacity", "rgb.png", lambda p: png(p, solid(SRGB)), "has 3 channels, expected one channel"),
    ("albedo", "grey.png", lambda p: png(p, np.full((16, 16), 9)), "has 1 channel, expected RGB or RGBA"),
    ("translucency", "t.jpg", lambda p: p.write_bytes(b""), "expected a .png or .exr file"),
])
def test_validate_refuses_bad_textures(tmp_path, role, name, make, fragment):
    """One located line naming the shot file, the key and the value; exit 2; nothing rendered."""
    if make:
        make(tmp_path / name)
    shot = tmp_path / "s.yaml"
    shot.write_text(MINIMAL_SHOT.replace("  count: 50\n", f"  count: 50\n  species: [{{name: oak, textures: "
                                         f"{{{role}: {name}}}}}]\n"))
    msg = refused("validate", str(shot))
    assert str(shot) in msg and f"leaves.species[0].textures.{role}" in msg and name in msg, msg
    assert fragment in msg, msg
    out = tmp_path / "frames"
    msg = refused("render", str(shot), "--frames", "1", "--out", str(out))
    assert fragment in msg and not out.exists(), msg       # nothing written, not even the folder


# ----------------------------------------------------------------------------- USD
def test_usd_material_references_the_shot_files(tmp_path):
    """The cache's maple material reads the shot's albedo (sRGB) for diffuseColor and its opacity
    file's red channel for the cut-out; the other species keep the tint and the procedural alpha."""
    from leafpipe.cli import main

    png(tmp_path / "a.png", solid(SRGB))
    png(tmp_path / "o.png", np.full((16, 16), 255))
    shot = tmp_path / "s.yaml"
    shot.write_text(MINIMAL_SHOT.replace("  count: 50\n", "  count: 6\n  species: [{name: maple, textures: "
                                         "{albedo: a.png, opacity: o.png}}, {name: oak}]\n")
                    + "render: {resolution: [32, 18]}\n")
    assert main(["cache", str(shot), "--out", str(tmp_path / "c")]) == 0
    stage = Usd.Stage.Open(str(tmp_path / "c" / "tiny.usdc"))

    def source(inp):
        (src,) = inp.GetConnectedSources()[0]
        return UsdShade.Shader(src.source.GetPrim()), src.sourceName

    surf = UsdShade.Material(stage.GetPrimAtPath("/World/Looks/maple")).ComputeSurfaceSource()[0]
    tex, out = source(surf.GetInput("diffuseColor"))
    assert tex.GetIdAttr().Get() == "UsdUVTexture" and out == "rgb"
    assert Path(tex.GetInput("file").Get().resolvedPath).samefile(tmp_path / "a.png")
    assert tex.GetInput("sourceColorSpace").Get() == "sRGB"
    assert not tex.GetInput("scale")               # white colours: the scan as it is
    op, out = source(surf.GetInput("opacity"))
    assert out == "r" and Path(op.GetInput("file").Get().resolvedPath).samefile(tmp_path / "o.png")
    assert op.GetInput("sourceColorSpace").Get() == "raw"
    oak = UsdShade.Material(stage.GetPrimAtPath("/World/Looks/oak")).ComputeSurfaceSource()[0]
    reader, _ = source(oak.GetInput("diffuseColor"))
    assert reader.GetIdAttr().Get() == "UsdPrimvarReader_float3"


#: MaterialX port types -> the USD value types usdMtlx gives them (typed in from its docs)
MTLX_USD_TYPES = {"color3": "color3f", "color4": "color4f", "float": "float", "vector2": "float2", "string": "string",
                  "filename": "asset", "integer": "int", "surfaceshader": "token"}


def test_usd_material_keeps_the_per_leaf_tint_in_its_materialx_context(tmp_path):
    """A textured species' material has a MaterialX context whose diffuse colour is the albedo
    file times the per-instance ``displayColor``, and that primvar is the render's per-leaf tint
    (the simulation's, by leaf id), varying leaf to leaf. Each node is one of MaterialX's own
    definitions (its data library read with the MaterialX package), with the ports it declares;
    the universal context stays UsdPreviewSurface, and the stage validates."""
    mx = pytest.importorskip("MaterialX")
    from pxr import UsdGeom

    from leafpipe.cli import main
    from leafpipe.config import load_shot
    from leafpipe.sim import LeafSim
    from leafpipe.usd.validate import validate

    png(tmp_path / "a.png", solid(SRGB, alpha=np.full((16, 16), 255)))
    shot = tmp_path / "s.yaml"
    shot.write_text(MINIMAL_SHOT.replace("  count: 50\n", "  count: 8\n  species: [{name: maple, colours: "
                                         "['#ffffff', '#ff8040'], textures: {albedo: a.png}}]\n"))
    assert main(["cache", str(shot), "--out", str(tmp_path / "c"), "-q"]) == 0
    root = tmp_path / "c" / "tiny.usdc"
    stage = Usd.Stage.Open(str(root))
    mat = UsdShade.Material(stage.GetPrimAtPath("/World/Looks/maple"))
    assert mat.ComputeSurfaceSource()[0].GetIdAttr().Get() == "UsdPreviewSurface"

    def up(inp):
        (src,) = inp.GetConnectedSources()[0]
        return UsdShade.Shader(src.source.GetPrim())

    surf = up(mat.GetSurfaceOutput("mtlx"))
    assert surf.GetIdAttr().Get() == "ND_UsdPreviewSurface_surfaceshader"
    tinted = up(surf.GetInput("diffuseColor"))
    assert tinted.GetIdAttr().Get() == "ND_multiply_color3"
    rgb, tint = up(tinted.GetInput("in1")), up(tinted.GetInput("in2"))
    image = up(rgb.GetInput("in"))
    assert image.GetIdAttr().Get() == "ND_image_color4" and rgb.GetIdAttr().Get() == "ND_convert_color4_color3"
    assert Path(image.GetInput("file").Get().resolvedPath).samefile(tmp_path / "a.png")
    assert image.GetInput("file").GetAttr().GetColorSpace() == "srgb_texture"
    assert up(image.GetInput("texcoord")).GetInput("geomprop").Get() == "st"
    assert tint.GetIdAttr().Get() == "ND_geompropvalue_color3" and tint.GetInput("geomprop").Get() == "displayColor"
    # the primvar it reads is the render's per-leaf tint
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Leaves"))
    got = np.asarray(UsdGeom.PrimvarsAPI(inst).GetPrimvar("displayColor").Get())
    loaded = load_shot(str(shot))
    st = LeafSim(loaded.shot, base_dir=loaded.base_dir).static_numpy(order="id")
    by_id = dict(zip(st["leaf_id"].tolist(), st["tint"], strict=True))
    want = np.array([by_id[int(i)] for i in inst.GetIdsAttr().Get()])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    assert np.ptp(got, axis=0).max() > 0.05                           # leaf to leaf, not one colour
    # every node is a MaterialX definition with the ports authored on it
    lib = mx.createDocument()
    mx.loadLibraries(mx.getDefaultDataLibraryFolders(), mx.getDefaultDataSearchPath(), lib)
    nodes = [UsdShade.Shader(p) for p in Usd.PrimRange(mat.GetPrim()) if p.GetName().startswith("mtlx")]
    assert len(nodes) >= 5
    for node in nodes:
        nd = lib.getNodeDef(node.GetIdAttr().Get())
        assert nd is not None, node.GetIdAttr().Get()
        for inp in node.GetInputs():
            port = nd.getActiveInput(inp.GetBaseName())
            assert port is not None and MTLX_USD_TYPES[port.getType()] == str(inp.GetTypeName()), (nd.getName(), inp)
        (out,) = node.GetOutputs()
        assert MTLX_USD_TYPES[nd.getActiveOutput(out.GetBaseName()).getType()] == str(out.GetTypeName())
    assert validate(root) == []


# ----------------------------------------------------------------------------- atlas
def test_translucency_and_atlas_columns(tmp_path):
    """A translucency map lands in its species' column as principledthin's diff_trans (twice the
    share; an RGB PNG by its Rec.709 luminance of the decoded colour); other columns keep the
    procedural 0.45, silhouette and detail; no textures gives the procedural atlas unchanged."""
    from leafpipe.scene.atlas import atlas_images
    from leafpipe.scene.leaftextures import load_shot_textures, textured_atlas_images

    size = 32
    png(tmp_path / "t.png", solid((90, 200, 30)))
    loaded = load(write_shot(tmp_path / "s.yaml", species="oak, textures: {translucency: t.png}"))
    images = textured_atlas_images(load_shot_textures(loaded, size), size, 0.45)
    plain = atlas_images(size)
    share = srgb_decode(np.array([90, 200, 30]) / 255.0) @ [0.2126, 0.7152, 0.0722]
    oak = slice(size, 2 * size)                                   # SPECIES order: maple, oak, birch
    np.testing.assert_allclose(images["diff_trans"][:, oak], 2 * share, rtol=1e-5)
    np.testing.assert_array_equal(images["diff_trans"][:, :size], np.float32(0.45))
    for k in ("opacity", "detail"):
        np.testing.assert_array_equal(images[k], plain[k])        # no albedo or opacity given
    bare = textured_atlas_images({}, size, 0.45)
    assert set(bare) == {"opacity", "detail"}
    for k in bare:
        np.testing.assert_array_equal(bare[k], plain[k])


def test_one_texture_set_per_species_name(tmp_path):
    """Two entries of one species naming different textures are refused (one atlas column each)."""
    from leafpipe.errors import ConfigError

    png(tmp_path / "a.png", solid(SRGB))
    shot = write_shot(tmp_path / "s.yaml", species="maple, textures: {albedo: a.png}}, {name: maple")
    with pytest.raises(ConfigError, match=r"species\[1\] \(maple\) names other textures than species\[0\]"):
        load(shot)


def test_memory_check_counts_the_largest_texture(tmp_path):
    """The pre-flight's asset memory counts the largest texture's pixels (PNG and EXR headers)."""
    import OpenEXR

    from leafpipe.config.resources import TEXTURE_BYTES_PER_PIXEL, asset_bytes

    png(tmp_path / "a.png", np.full((40, 30, 3), 128))
    chans = {"R": np.zeros((64, 50), np.float32)}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 chans).write(str(tmp_path / "o.exr"))
    assert asset_bytes(load(textured_shot(tmp_path, "albedo: a.png"))) == TEXTURE_BYTES_PER_PIXEL * 40 * 30
    assert asset_bytes(load(textured_shot(tmp_path, "albedo: a.png, opacity: o.exr"))) == \
        TEXTURE_BYTES_PER_PIXEL * 64 * 50


def test_config_hash_follows_the_texture_contents(tmp_path):
    """Repainting a scan changes the config hash (so kept frames re-render); rewriting the same
    bytes does not."""
    png(tmp_path / "a.png", np.full((8, 8, 3), 128))
    shot = textured_shot(tmp_path, "albedo: a.png")
    h0 = load(shot).config_hash()
    png(tmp_path / "a.png", np.full((8, 8, 3), 128))
    assert load(shot).config_hash() == h0
    png(tmp_path / "a.png", np.full((8, 8, 3), 129))
    assert load(shot).config_hash() != h0


def test_multi_part_exr_albedo_reads_every_part(tmp_path):
    """An albedo EXR whose alpha lies in another part (as a DWAA beauty is split from the rest):
    the channels of every part are read, and has_alpha sees the A."""
    import OpenEXR

    from leafpipe.scene.leaftextures import has_alpha, read_texture

    head = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    rgb = {c: np.full((4, 4), v, np.float32) for c, v in zip("RGB", (0.5, 0.4, 0.3), strict=True)}
    parts = [OpenEXR.Part(dict(head, name="beauty"), rgb),
             OpenEXR.Part(dict(head, name="rest"), {"A": np.full((4, 4), 1.0, np.float32)})]
    OpenEXR.File(parts).write(str(tmp_path / "a.exr"))
    img = read_texture(tmp_path / "a.exr", "albedo")
    assert has_alpha(tmp_path / "a.exr") and img.shape == (4, 4, 4)
    np.testing.assert_allclose(img[0, 0], [0.5, 0.4, 0.3, 1.0], rtol=1e-6)
