"""The USD cache's look: leaf material network, ground/set colours, sun and dome, rotated set pieces,
and the render's sun convention (the shadow falls where the azimuth says).

References are independent of the code under test: the sRGB decoding curve written out
(IEC 61966-2-1), scipy's Euler rotation for ``rotate_deg``, numerical integrals of the sunsky
emitter's ``eval`` on a direction grid (the code uses the emitter's ``sample_direction``), and the
rendered image's shadow located through the camera's own rays.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdLux, UsdShade
from scipy.spatial.transform import Rotation

from conftest import MINIMAL_SHOT
from leafpipe.cli import main
from leafpipe.usd.validate import validate

GROUND = "#336699"
ROCK = "#aa4422"
ROT = (30.0, 45.0, 60.0)
SCALE, TRANSLATE = 1.5, (2.0, 0.0, -1.0)
#: A tetrahedron with distinct vertices (any rotation error shows).
TETRA = np.array([[0.0, 0.0, 0.0], [1.0, 0.1, 0.0], [0.2, 1.0, 0.3], [0.1, 0.2, 0.8]], np.float32)
TETRA_FACES = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
Y709 = np.array([0.2126, 0.7152, 0.0722])


def srgb_to_linear(hex_colour: str) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding of ``#rrggbb``."""
    c = np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)]) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def write_ply(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    lines = ["ply", "format ascii 1.0", f"element vertex {len(verts)}", "property float x",
             "property float y", "property float z", f"element face {len(faces)}",
             "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(f"{x:.6f}" for x in v) for v in verts]
    lines += ["3 " + " ".join(map(str, f)) for f in faces]
    path.write_text("\n".join(lines) + "\n")


def look_shot(tmp: Path, lighting: str = "lighting: {sun_elevation_deg: 30, sun_azimuth_deg: 100}") -> Path:
    write_ply(tmp / "rock.ply", TETRA, TETRA_FACES)
    text = (MINIMAL_SHOT.replace("count: 50", "count: 12") + "render: {resolution: [32, 18]}\n"
            + f"ground: {{colour: '{GROUND}'}}\n" + lighting + "\n"
            + f"set:\n  - {{name: rock, file: rock.ply, colour: '{ROCK}', rotate_deg: {list(ROT)}, "
            f"scale: {SCALE}, translate: {list(TRANSLATE)}}}\n")
    (tmp / "s.yaml").write_text(text)
    return tmp / "s.yaml"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("look")
    shot = look_shot(tmp)
    assert main(["cache", str(shot), "--out", str(tmp / "c")]) == 0
    return shot, tmp / "c" / "tiny.usdc"


def source_of(inp: UsdShade.Input) -> tuple[UsdShade.Shader, str]:
    (src,) = inp.GetConnectedSources()[0]
    return UsdShade.Shader(src.source.GetPrim()), src.sourceName


# --------------------------------------------------------------------------------------- material

def test_leaf_material_reads_the_tint_and_cuts_out_the_atlas(cache):
    _, root = cache
    stage = Usd.Stage.Open(str(root))
    used = [p.name for p in UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Leaves")).GetPrototypesRel().GetTargets()]
    assert used and set(used) <= {"maple", "oak", "birch"}        # the species its 12 leaves have
    for species in used:
        mat = UsdShade.Material(stage.GetPrimAtPath(f"/World/Looks/{species}"))
        surf = mat.ComputeSurfaceSource()[0]
        assert surf.GetIdAttr().Get() == "UsdPreviewSurface"
        reader, out = source_of(surf.GetInput("diffuseColor"))
        assert reader.GetIdAttr().Get() == "UsdPrimvarReader_float3" and out == "result"
        assert reader.GetInput("varname").Get() == "displayColor"
        tex, out = source_of(surf.GetInput("opacity"))
        assert tex.GetIdAttr().Get() == "UsdUVTexture" and out == "a"
        assert Path(tex.GetInput("file").Get().resolvedPath).is_file()
        st, _ = source_of(tex.GetInput("st"))
        assert st.GetInput("varname").Get() == "st"
        assert surf.GetInput("opacityThreshold").Get() == pytest.approx(0.5)
        # the prototype the material is bound to is what the instancer draws
        proto = stage.GetPrimAtPath(f"/World/Leaves/Prototypes/{species}")
        assert UsdShade.MaterialBindingAPI(proto).ComputeBoundMaterial()[0].GetPath() == mat.GetPath()
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Leaves"))
    tint = UsdGeom.PrimvarsAPI(inst).GetPrimvar("displayColor")
    assert len(tint.Get()) == len(inst.GetIdsAttr().Get()) == 12


def test_colours_are_the_shots_in_linear_rec709(cache):
    _, root = cache
    stage = Usd.Stage.Open(str(root))
    world = stage.GetPrimAtPath("/World")
    assert Usd.ColorSpaceAPI(world).GetColorSpaceNameAttr().Get() == "lin_rec709_scene"
    for path, hex_colour in (("/World/Ground", GROUND), ("/World/Set/rock", ROCK),
                             ("/World/Set/tree_trunk", "#4a3b2e")):
        prim = stage.GetPrimAtPath(path)
        want = srgb_to_linear(hex_colour)
        np.testing.assert_allclose(np.array(UsdGeom.Gprim(prim).GetDisplayColorAttr().Get()[0]), want, atol=2e-6)
        mat = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
        diffuse = mat.ComputeSurfaceSource()[0].GetInput("diffuseColor").Get()
        np.testing.assert_allclose(np.array(diffuse), want, atol=2e-6)


def test_validation_is_clean(cache):
    assert validate(cache[1]) == []


# ------------------------------------------------------------------------------------------ lights

def sunsky(elevation, azimuth, sun_scale, sky_scale):
    import mitsuba as mi

    from leafpipe.scene.lighting import sun_direction

    return mi.load_dict({"type": "sunsky", "sun_direction": sun_direction(elevation, azimuth), "turbidity": 3.0,
                         "sun_scale": sun_scale, "sky_scale": sky_scale,
                         "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90.0)})


def integrate_eval(emitter, axis: np.ndarray, max_angle_deg: float, normal: np.ndarray, n: int = 1024) -> np.ndarray:
    """Midpoint rule of ``L(w) max(0, n.w)`` over the cone of half-angle ``max_angle_deg`` about ``axis``."""
    import drjit as dr
    import mitsuba as mi

    c0 = math.cos(math.radians(max_angle_deg))
    cos_t = 1.0 - (np.arange(n) + 0.5) / n * (1.0 - c0)
    phi = (np.arange(n) + 0.5) / n * 2 * math.pi
    ct, ph = (a.ravel() for a in np.meshgrid(cos_t, phi))
    st = np.sqrt(1 - ct ** 2)
    a = axis / np.linalg.norm(axis)
    u = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    w = (st * np.cos(ph))[:, None] * u + (st * np.sin(ph))[:, None] * v + ct[:, None] * a
    si = dr.zeros(mi.SurfaceInteraction3f, len(ct))
    si.wi = mi.Vector3f(-w[:, 0], -w[:, 1], -w[:, 2])        # eval looks along -wi
    L = np.stack([np.asarray(c) for c in emitter.eval(si)], axis=1)
    cos_n = np.maximum(0.0, w @ normal)
    d_omega = 2 * math.pi * (1.0 - c0) / len(ct)
    return (L * cos_n[:, None]).sum(axis=0) * d_omega


def test_sun_and_dome_carry_the_sunsky_in_lux_and_nits(cache):
    from leafpipe.scene.lighting import LUX_PER_MITSUBA_UNIT, sun_direction

    _, root = cache
    stage = Usd.Stage.Open(str(root))
    d = np.array(sun_direction(30.0, 100.0))
    sun = UsdLux.DistantLight(stage.GetPrimAtPath("/World/Sun"))
    assert sun.GetNormalizeAttr().Get() is True and sun.GetAngleAttr().Get() == pytest.approx(0.53)
    e_sun = integrate_eval(sunsky(30.0, 100.0, 1.0, 0.0), d, 1.0, d)
    lux = sun.GetIntensityAttr().Get()
    assert lux == pytest.approx(LUX_PER_MITSUBA_UNIT * Y709 @ e_sun, rel=0.02)
    assert 40_000 < lux < 110_000                                # a clear-day sun at 30 degrees
    colour = np.array(sun.GetColorAttr().Get())
    assert Y709 @ colour == pytest.approx(1.0, abs=1e-3) and colour[0] > colour[2]   # warm, unit Y
    dome = UsdLux.DomeLight(stage.GetPrimAtPath("/World/Sky"))
    e_sky = integrate_eval(sunsky(30.0, 100.0, 0.0, 1.0), np.array([0.0, 1, 0]), 90.0, np.array([0.0, 1, 0]))
    nits = dome.GetIntensityAttr().Get()
    assert nits == pytest.approx(LUX_PER_MITSUBA_UNIT * (Y709 @ e_sky) / math.pi, rel=0.02)
    assert 1_000 < nits < 10_000                                 # clear-sky luminance
    sky = np.array(dome.GetColorAttr().Get())
    assert sky[2] > sky[0] and not dome.GetTextureFileAttr().HasAuthoredValue()   # blue, uniform


def test_envmap_shot_gets_a_textured_dome_and_no_sun(tmp_path, llvm):
    import mitsuba as mi

    mi.Bitmap(np.full((8, 16, 3), 0.5, np.float32)).write(str(tmp_path / "env.exr"))
    shot = look_shot(tmp_path, "lighting: {type: envmap, envmap: env.exr, envmap_scale: 2.0}")
    assert main(["cache", str(shot), "--out", str(tmp_path / "c")]) == 0
    root = tmp_path / "c" / "tiny.usdc"
    stage = Usd.Stage.Open(str(root))
    assert not stage.GetPrimAtPath("/World/Sun")
    dome = UsdLux.DomeLight(stage.GetPrimAtPath("/World/Sky"))
    assert Path(dome.GetTextureFileAttr().Get().resolvedPath) == (tmp_path / "env.exr").resolve()
    assert dome.GetTextureFormatAttr().Get() == "latlong"
    assert dome.GetIntensityAttr().Get() == pytest.approx(2.0 * 76_000)
    assert validate(root) == []


# ------------------------------------------------------------------------------------- set pieces

def test_rotated_set_piece_in_usd_and_render(cache):
    from leafpipe.config import load_shot
    from leafpipe.render.tracing.mitsuba_scene import set_piece_shape

    shot, root = cache
    want = Rotation.from_euler("xyz", ROT, degrees=True).apply(TETRA * SCALE) + TRANSLATE
    stage = Usd.Stage.Open(str(root))
    pts = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Set/rock")).GetPointsAttr().Get())
    np.testing.assert_allclose(pts, want, atol=1e-5)
    shape, _ = set_piece_shape(load_shot(shot), 0)
    verts = np.asarray(shape.vertex_positions_buffer()).reshape(-1, 3)
    np.testing.assert_allclose(verts, pts, atol=1e-6)


def test_no_rotation_is_scale_then_translate_exactly(tmp_path):
    """Without rotate_deg a set piece's vertices are ``scale * p + translate`` (float64, stored
    float32), bit for bit: the rotation adds nothing, not even rounding."""
    from leafpipe.config import load_shot
    from leafpipe.scene.setpieces import set_mesh_arrays

    write_ply(tmp_path / "rock.ply", TETRA, TETRA_FACES)
    (tmp_path / "s.yaml").write_text(MINIMAL_SHOT + "set: [{name: rock, file: rock.ply, translate: [0.3, -1.7, 2.9], "
                                     "scale: 1.37}]\n")
    verts, faces, _ = set_mesh_arrays(load_shot(tmp_path / "s.yaml"), 0)
    want = (TETRA.astype(np.float32).astype(np.float64) * 1.37 + np.array([0.3, -1.7, 2.9])).astype(np.float32)
    assert np.array_equal(verts, want) and np.array_equal(faces, TETRA_FACES)


# --------------------------------------------------------------------------------- sun convention

@pytest.mark.parametrize("azimuth, away", [(90.0, (-1.0, 0.0)), (0.0, (0.0, -1.0))])
def test_render_shadow_falls_opposite_the_azimuth(tmp_path, backend_name, azimuth, away):
    """A 2 m pole lit by a sun at 30 degrees elevation: at azimuth 90 (sun towards +X) its shadow
    lies along -X, at azimuth 0 (towards +Z) along -Z; 2 / tan 30 = 3.46 m long."""
    import mitsuba as mi

    from leafpipe.config import load_shot
    from leafpipe.render.tracing.integrator import register
    from leafpipe.render.tracing.mitsuba_scene import build_scene

    register()
    box = np.array([[x, y, z] for x in (-0.3, 0.3) for y in (0.0, 2.0) for z in (-0.3, 0.3)], np.float32)
    faces = [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
             [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
    write_ply(tmp_path / "pole.ply", box, np.array(faces))
    text = (MINIMAL_SHOT.replace("count: 50", "count: 1")
            .replace("radii: [1, 0.5, 1]}", "radii: [1, 0.5, 1], trunk: false}")
            + "render: {resolution: [48, 48], spp: 16}\n"
            "camera: {position: [0, 9, 0.001], target: [0, 0, 0], up: [0, 0, -1], focal_length_mm: 30}\n"
            f"lighting: {{sun_elevation_deg: 30, sun_azimuth_deg: {azimuth}}}\n"
            "set: [{name: pole, file: pole.ply}]\n")
    (tmp_path / "s.yaml").write_text(text)
    scene, _, _ = build_scene(load_shot(tmp_path / "s.yaml"), 0, None)
    img = np.asarray(mi.render(scene, spp=16), np.float64)[..., :3] @ Y709
    sensor = scene.sensors()[0]
    h, w = img.shape
    ys, xs = np.mgrid[0:h, 0:w]
    pos = mi.Point2f(((xs.ravel() + 0.5) / w), ((ys.ravel() + 0.5) / h))
    rays, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    o, dvec = (np.stack([np.asarray(c) for c in v], 1) for v in (rays.o, rays.d))
    ground = o - (o[:, 1] / dvec[:, 1])[:, None] * dvec             # where each pixel's ray meets y = 0
    lum = img.ravel()
    r = np.hypot(ground[:, 0], ground[:, 2])
    ring = (r > 0.6) & (r < 4.5)
    shadow = ring & (lum < 0.5 * np.median(lum[ring]))
    assert shadow.sum() >= 10
    centre = ground[shadow][:, [0, 2]].mean(axis=0)                 # (x, z) of the shadow
    along = centre @ np.array(away)
    assert 1.5 < along < 3.0 and abs(centre[0] * away[1] - centre[1] * away[0]) < 0.15 * along, centre


def test_only_the_species_the_shot_uses_get_prototypes(tmp_path):
    """A shot of oaks and birches: the cache's instancer has exactly those two prototypes (no
    maple prototype or material), each leaf drawn with the prototype of its own species (the
    simulation's atlas index: 0 maple, 1 oak, 2 birch), and the stage validates."""
    from leafpipe.config import load_shot
    from leafpipe.sim import LeafSim

    shot = tmp_path / "s.yaml"
    shot.write_text(MINIMAL_SHOT.replace("count: 50", "count: 40\n  species: [{name: birch, weight: 1}, "
                                         "{name: oak, weight: 2}]"))
    assert main(["cache", str(shot), "--out", str(tmp_path / "c"), "-q"]) == 0
    stage = Usd.Stage.Open(str(tmp_path / "c" / "tiny.usdc"))
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Leaves"))
    names = [p.name for p in inst.GetPrototypesRel().GetTargets()]
    assert sorted(names) == ["birch", "oak"], names
    assert [p.GetName() for p in stage.GetPrimAtPath("/World/Looks").GetChildren()
            if p.GetName() in ("maple", "oak", "birch")] and not stage.GetPrimAtPath("/World/Looks/maple")
    loaded = load_shot(str(shot))
    static = LeafSim(loaded.shot, base_dir=loaded.base_dir).static_numpy(order="id")
    ids = np.asarray(inst.GetIdsAttr().Get())
    species = dict(zip(static["leaf_id"].tolist(), static["species"].tolist(), strict=True))
    drawn = [names[k] for k in inst.GetProtoIndicesAttr().Get()]
    assert drawn == [("maple", "oak", "birch")[species[int(i)]] for i in ids]
    assert {"oak", "birch"} == set(drawn)
    assert validate(tmp_path / "c" / "tiny.usdc") == []
