"""The ground as terrain (``ground.heightmap``, ``ground.mesh``): rendered as object ``ground``,
cached as ``/World/Ground``, its lowest point for the simulation's plane, and refused in one
located line when its files are bad.

References, all outside leafpipe: the height maps are written here (Pillow, OpenEXR) as a planar
ramp whose heights are a closed form of x and z (the convention of the schema's doc: top row at
-Z, left column at -X); the render's coverage is a pinhole ray cast against that plane written out
below; USD is read back with pxr.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import refused
from imaging import crypto_matte, load, render_one, rgb, write_shot
from leafpipe import backend
from leafpipe.render.frame import NoLeaves

W, H = 64, 36


@pytest.fixture(scope="module", autouse=True)
def _llvm():
    backend.init_backend("llvm")


# ----------------------------------------------------------------------------- height maps
ROWS, COLS = 4, 6            # the ramp: value (2 c + r) / 15 at row r, column c (0 .. 13/15)


def ramp_codes() -> np.ndarray:
    r, c = np.mgrid[0:ROWS, 0:COLS]
    return 2 * c + r


def write_ramp(path, kind: str):
    """The ramp as a 16-bit PNG (4369 = 65535 / 15 per step), an 8-bit PNG (17 = 255 / 15) or an
    EXR (float, channel Y): the same values (2 c + r) / 15, exactly."""
    from PIL import Image

    k = ramp_codes()
    if kind == "png16":
        Image.fromarray((4369 * k).astype(np.uint16)).save(path)
    elif kind == "png8":
        Image.fromarray((17 * k).astype(np.uint8)).save(path)
    else:
        import OpenEXR

        chans = {"Y": (k / 15.0).astype(np.float32)}
        OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, chans).write(str(path))
    return path


def ramp_height(x, z, size, height_m, base):
    """The closed form: column c = (x / size + 1/2) (COLS - 1), row r = (z / size + 1/2) (ROWS - 1)."""
    c = (np.asarray(x) / size + 0.5) * (COLS - 1)
    r = (np.asarray(z) / size + 0.5) * (ROWS - 1)
    return base + height_m * (2 * c + r) / 15.0


@pytest.mark.parametrize("kind", ["png16", "png8", "exr"])
def test_heightmap_caches_as_the_usd_ground(tmp_path, capsys, kind):
    """`leafpipe cache`: /World/Ground holds one point per pixel on the size_m square, at the ramp's
    closed-form height, 2 (W-1)(H-1) triangles wound counter-clockwise seen from above, and the
    plane's normal at every vertex (the ramp is planar); the trunk stands on the terrain's lowest
    point (here ground.height, value 0 at the top-left pixel)."""
    from pxr import Usd, UsdGeom

    from leafpipe.cli import main

    size, height_m, base = 6.0, 1.5, -0.25
    name = "ramp.exr" if kind == "exr" else "ramp.png"
    write_ramp(tmp_path / name, kind)
    shot = write_shot(tmp_path / "s.yaml",
                      ground=f"{{height: {base}, heightmap: {{file: {name}, size_m: {size}, height_m: {height_m}}}}}",
                      emitters="[{name: tree, center: [1.0, 3.0, -1.0], radii: [1.0, 0.5, 1.0]}]")
    assert main(["cache", str(shot), "--out", str(tmp_path / "c")]) == 0, capsys.readouterr().err
    stage = Usd.Stage.Open(str(tmp_path / "c" / "t.usdc"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Ground"))
    p = np.array(mesh.GetPointsAttr().Get(), np.float64)
    assert p.shape == (ROWS * COLS, 3)
    xs, zs = np.linspace(-size / 2, size / 2, COLS), np.linspace(-size / 2, size / 2, ROWS)
    np.testing.assert_allclose(np.unique(np.round(p[:, 0], 6)), xs, atol=1e-6)
    np.testing.assert_allclose(np.unique(np.round(p[:, 2], 6)), zs, atol=1e-6)
    np.testing.assert_allclose(p[:, 1], ramp_height(p[:, 0], p[:, 2], size, height_m, base), atol=1e-6)
    counts = np.array(mesh.GetFaceVertexCountsAttr().Get())
    tri = np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    assert (counts == 3).all() and len(tri) == 2 * (ROWS - 1) * (COLS - 1)
    n_geo = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])
    assert (n_geo[:, 1] > 0).all()                                   # counter-clockwise from above
    slope = np.array([-height_m * 2 / 15 * (COLS - 1) / size, 1.0, -height_m / 15 * (ROWS - 1) / size])
    normals = np.array(mesh.GetNormalsAttr().Get(), np.float64)
    assert mesh.GetNormalsInterpolation() == UsdGeom.Tokens.vertex
    np.testing.assert_allclose(normals, np.broadcast_to(slope / np.linalg.norm(slope), normals.shape), atol=1e-6)
    trunk = np.array(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Set/tree_trunk")).GetPointsAttr().Get())
    assert trunk[:, 1].min() == pytest.approx(base, abs=1e-6)


def test_heightmap_renders_as_ground(tmp_path):
    """A 2 x 2 height map (top row 1, bottom row 0) over an 8 m square, height_m 4, at ground.height
    -1: the plane y = 1 - z / 2 for |x|, |z| <= 4, seen by the default camera at (0, 1, 5) looking
    down -Z. Every pixel whose four corners' rays hit that square is all 'ground' in Cryptomatte,
    with the ground's albedo and the plane's normal; every pixel whose corners all miss has none
    of it (the sky). The flat plane would cover none of these pixels (it lies 50 m down)."""
    from PIL import Image

    Image.fromarray(np.array([[65535, 65535], [0, 0]], np.uint16)).save(tmp_path / "tilt.png")
    shot = write_shot(tmp_path / "s.yaml", res=(W, H), spp=4,
                      ground="{height: -1.0, colour: '#808080', heightmap: {file: tilt.png, size_m: 8.0, height_m: 4.0}}")
    ch, _ = render_one(load(shot), tmp_path, NoLeaves())
    f = W * 35.0 / 36.0

    def hits(px, py):
        dx, dy = (px - W / 2) / f, -(py - H / 2) / f           # direction (dx, dy, -1)
        with np.errstate(divide="ignore"):
            t = np.where(dy < 0.5, 2.5 / (0.5 - dy), np.inf)    # 1 + t dy = 1 - (5 - t) / 2
        x, z = t * dx, 5.0 - t
        return np.isfinite(t) & (np.abs(x) <= 4.0) & (np.abs(z) <= 4.0)

    px, py = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    corners = np.stack([hits(px + a, py + b) for a in (0, 1) for b in (0, 1)])
    inside, outside = corners.all(0), ~corners.any(0)
    assert inside.sum() > 0.4 * W * H and outside.sum() > 0.1 * W * H
    matte = crypto_matte(ch, "ground", "CryptoObject")
    assert (matte[inside] > 0.99).all() and (matte[outside] < 0.01).all()
    from imaging import srgb_decode

    np.testing.assert_allclose(rgb(ch, "albedo.")[inside], srgb_decode(128 / 255.0), rtol=2e-3)
    n = np.array([0.0, 1.0, 0.5]) / np.linalg.norm([0.0, 1.0, 0.5])
    np.testing.assert_allclose(rgb(ch, "N.", "XYZ")[inside], np.broadcast_to(n, (inside.sum(), 3)), atol=2e-3)
    assert rgb(ch)[inside].mean() > 0.01                              # lit, not black


def test_far_ground_reaches_the_horizon_beyond_a_terrain(tmp_path):
    """Rays below the horizon that miss a small terrain (a 2 m flat height field at y = -1) see the
    far, lit ground as they do beyond the flat plane (the same shot with a 1 m ground square at
    y = -1): the same radiance, not black. Pixels chosen where the ray meets y = -1 more than
    1.5 m from the origin in x or z (off both squares)."""
    from PIL import Image

    Image.fromarray(np.zeros((2, 2), np.uint16)).save(tmp_path / "flat.png")
    frames = {}
    for name, ground in (("terrain", "{height: -1.0, heightmap: {file: flat.png, size_m: 2.0, height_m: 1.0}}"),
                         ("plane", "{height: -1.0, size_m: 1.0}")):
        shot = write_shot(tmp_path / f"{name}.yaml", res=(W, H), spp=4, ground=ground)
        frames[name], _ = render_one(load(shot), tmp_path, NoLeaves(), name=name)
    f = W * 35.0 / 36.0
    px, py = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    dx, dy = (px - W / 2) / f, -(py - H / 2) / f
    t = np.where(dy < 0, 2.0 / np.maximum(-dy, 1e-9), np.inf)           # 1 + t dy = -1
    far = (dy < -0.02) & ((np.abs(t * dx) > 1.5) | (np.abs(5.0 - t) > 1.5))
    assert far.sum() > 0.2 * W * H
    terrain, plane = rgb(frames["terrain"])[far], rgb(frames["plane"])[far]
    assert terrain.mean() > 0.01
    np.testing.assert_allclose(terrain, plane, rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("kind", ["obj", "usda"])
def test_ground_mesh_is_placed_and_cached(tmp_path, capsys, kind):
    """ground.mesh: the file's triangle (OBJ, or a USD Mesh prim under a translated Xform) scaled,
    rotated 90 degrees about Y (x -> -z, z -> x), translated and raised by ground.height, in the
    cache; the trunk stands on its lowest point, below ground.height."""
    from pxr import Gf, Usd, UsdGeom

    from leafpipe.cli import main
    from leafpipe.scene.terrain import ground_collider, ground_floor

    pts = np.array([[-2.0, -0.5, -2.0], [-2.0, 0.0, 2.0], [2.0, 0.2, 0.0]])
    if kind == "obj":
        (tmp_path / "g.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in pts) + "f 1 2 3\n")
        file, prim, own = "g.obj", "", np.zeros(3)
    else:
        stage = Usd.Stage.CreateNew(str(tmp_path / "g.usda"))
        UsdGeom.Xform.Define(stage, "/Env").AddTranslateOp().Set(Gf.Vec3d(0.0, 0.1, 0.0))
        m = UsdGeom.Mesh.Define(stage, "/Env/Hill")
        m.CreatePointsAttr([Gf.Vec3f(*map(float, p)) for p in pts])
        m.CreateFaceVertexCountsAttr([3])
        m.CreateFaceVertexIndicesAttr([0, 1, 2])
        stage.GetRootLayer().Save()
        file, prim, own = "g.usda", ", prim: /Env/Hill", np.array([0.0, 0.1, 0.0])
    shot = write_shot(tmp_path / "s.yaml", ground=f"{{height: 0.3, mesh: {{file: {file}{prim}, scale: 2.0, "
                      "rotate_deg: [0, 90, 0], translate: [1.0, 0.0, -1.0]}}",
                      emitters="[{name: tree, center: [0.0, 3.0, 0.0], radii: [1.0, 0.5, 1.0]}]")
    q = 2.0 * (pts + own)
    want = np.stack([q[:, 2] + 1.0, q[:, 1] + 0.3, -q[:, 0] - 1.0], axis=1)
    assert main(["cache", str(shot), "--out", str(tmp_path / "c")]) == 0, capsys.readouterr().err
    stage = Usd.Stage.Open(str(tmp_path / "c" / "t.usdc"))
    got = np.array(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Ground")).GetPointsAttr().Get(), np.float64)
    np.testing.assert_allclose(got, want, atol=1e-5)
    trunk = np.array(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Set/tree_trunk")).GetPointsAttr().Get())
    assert trunk[:, 1].min() == pytest.approx(want[:, 1].min(), abs=1e-5) and want[:, 1].min() < 0.3
    loaded = load(shot)
    assert ground_floor(loaded.shot, loaded.base_dir) == pytest.approx(want[:, 1].min(), abs=1e-5)
    name, v, f = ground_collider(loaded.shot, loaded.base_dir)
    assert name == "ground" and len(f) == 1
    np.testing.assert_allclose(v[f[0]], want, atol=1e-5)


def test_repainting_the_height_map_changes_the_config_hash(tmp_path):
    """The height map's bytes are in the shot's config hash (a kept frame or cache layer made with
    the old terrain is not kept)."""
    from PIL import Image

    Image.fromarray(np.zeros((2, 2), np.uint16)).save(tmp_path / "h.png")
    shot = write_shot(tmp_path / "s.yaml", ground="{heightmap: {file: h.png, size_m: 2.0, height_m: 1.0}}")
    before = load(shot).config_hash()
    Image.fromarray(np.full((2, 2), 7, np.uint16)).save(tmp_path / "h.png")
    assert load(shot).config_hash() != before


def test_flat_ground_has_no_terrain_and_its_floor_is_ground_height(tmp_path):
    from leafpipe.scene.terrain import ground_collider, ground_floor, terrain_mesh

    loaded = load(write_shot(tmp_path / "s.yaml", ground="{height: -0.75}"))
    assert terrain_mesh(loaded.shot, loaded.base_dir) is None and ground_collider(loaded.shot, loaded.base_dir) is None
    assert ground_floor(loaded.shot, loaded.base_dir) == -0.75


def test_the_collider_drops_degenerate_triangles_only(tmp_path):
    """A mesh ground of one good triangle and one of three collinear points: the collider keeps the
    good one (a degenerate triangle has no normal), the cache keeps both as the file has them."""
    from leafpipe.scene.terrain import ground_collider

    (tmp_path / "g.obj").write_text("v 0 0 0\nv 0 0 1\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 3 4 5\n")
    loaded = load(write_shot(tmp_path / "s.yaml", ground="{mesh: {file: g.obj}}"))
    _, v, f = ground_collider(loaded.shot, loaded.base_dir)
    np.testing.assert_array_equal(np.sort(v[f.reshape(-1)], axis=0), np.sort(np.array([[0, 0, 0], [0, 0, 1],
                                                                                         [1, 0, 0]], np.float32), axis=0))


# ----------------------------------------------------------------------------- bad input
def _bad_files(d):
    import OpenEXR
    from PIL import Image

    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(d / "rgb.png")
    Image.fromarray(np.zeros((1, 8), np.uint16)).save(d / "thin.png")
    Image.fromarray(np.zeros((2, 4100), np.uint8)).save(d / "huge.png")
    Image.fromarray(np.zeros((4, 4), np.uint16)).save(d / "ok.png")
    (d / "corrupt.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    a = np.zeros((3, 3), np.float32)
    a[1, 2] = np.inf
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, {"Y": a}).write(str(d / "inf.exr"))
    (d / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 0 1\nf 1 3 2\n")
    (d / "line.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    (d / "junk.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    (d / "good.obj").write_text("v 0 0 0\nv 0 0 1\nv 1 0 0\nf 1 2 3\n")
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(d / "env.usda"))
    UsdGeom.Xform.Define(stage, "/Env")
    stage.GetRootLayer().Save()
    (d / "corrupt.usda").write_text("#usda 1.0\n( this is not usd\n")


HM = "heightmap: {{file: {}, size_m: 10.0, height_m: 1.0}}"


@pytest.mark.parametrize("ground, key, fragment", [
    (HM.format("missing.png"), "ground.heightmap.file", "missing.png' not found"),
    (HM.format("corrupt.png"), "ground.heightmap.file", "cannot read height map 'corrupt.png'"),
    (HM.format("rgb.png"), "ground.heightmap.file", "has PNG mode RGB: expected 16-bit or 8-bit greyscale"),
    (HM.format("thin.png"), "ground.heightmap.file", "is 8 x 1 pixels: expected 2 to 4096 a side"),
    (HM.format("huge.png"), "ground.heightmap.file", "is 4100 x 2 pixels: expected 2 to 4096 a side"),
    (HM.format("inf.exr"), "ground.heightmap.file", "pixel (row 1, column 2) is inf"),
    (HM.format("ok.tif"), "ground.heightmap.file", "a height map must be a .png or .exr file (got 'ok.tif')"),
    ("heightmap: {file: ok.png, size_m: 10.0, height_m: -1.0}", "ground.heightmap.height_m", "(got -1.0, expected a value >= 0.0)"),
    ("mesh: {file: missing.obj}", "ground.mesh.file", "mesh file"),
    ("mesh: {file: junk.ply}", "ground.mesh.file", "cannot read mesh"),
    ("mesh: {file: nan.obj}", "ground.mesh.file", "vertex 2 is not finite"),
    ("mesh: {file: line.obj}", "ground.mesh.file", "has no face of positive area"),
    ("mesh: {file: corrupt.usda, prim: /Env}", "ground.mesh.file", "cannot read USD stage"),
    ("mesh: {file: env.usda, prim: /Env/Nothing}", "ground.mesh.prim", "no prim /Env/Nothing in env.usda"),
    ("mesh: {file: env.usda, prim: /Env}", "ground.mesh.prim", "prim /Env is a Xform, not a Mesh"),
    ("mesh: {file: env.usda}", "ground.mesh.prim", "a .usda file needs the path of the Mesh prim to read "
     "(got None, expected a prim path /...)"),
    ("mesh: {file: good.obj, prim: /Env}", "ground.mesh.prim", "a prim path is for USD files only"),
    ("mesh: {file: good.obj}, " + HM.format("ok.png"), "ground.heightmap",
     "ground.mesh and ground.heightmap are mutually exclusive (got ['mesh', 'heightmap'], expected one of them)"),
])
def test_bad_terrain_is_refused_at_its_line(tmp_path, ground, key, fragment):
    """`leafpipe validate`: exit 2, one line `FILE:LINE: key: message` at the ground's key."""
    _bad_files(tmp_path)
    shot = write_shot(tmp_path / "s.yaml", ground="\n  {" + ground + "}")
    line = next(i for i, t in enumerate(shot.read_text().splitlines(), 1) if "heightmap:" in t or "mesh:" in t)
    msg = refused("validate", str(shot))
    assert msg.startswith(f"leafpipe: {shot}:{line}: {key}: "), msg
    assert fragment in msg, msg


def test_validate_counts_the_height_map_in_its_memory_estimate(tmp_path):
    """A 1024 x 1024 height map: the summary's estimate grows by 2 x 250 bytes a vertex (the render's
    grid and the colliders' copy) over the flat shot's, within 1 MiB."""
    from PIL import Image

    from conftest import leafpipe

    Image.fromarray(np.zeros((1024, 1024), np.uint16)).save(tmp_path / "big.png")
    flat = write_shot(tmp_path / "flat.yaml", ground="{height: 0.0}")
    hill = write_shot(tmp_path / "hill.yaml", ground="{height: 0.0, heightmap: {file: big.png, size_m: 20.0, height_m: 2.0}}")

    def mib(shot):
        rc, out, err = leafpipe("validate", str(shot))
        assert rc == 0, err
        return [float(w[1:]) for w in out.replace(",", " ").split() if w.startswith("~")]

    extra = np.subtract(mib(hill), mib(flat))
    np.testing.assert_allclose(extra, 2 * 250 * 1024 * 1024 / 2**20, atol=1.0)


def test_hanging_leaves_stay_above_the_terrain_under_them(tmp_path):
    """A canopy that dips into a tilted terrain (the ramp, 0 .. 2.6 m over 6 m): every leaf still
    hanging at t = 0 has its centre above the ramp's closed-form height under it (by at least half
    its size), not only above the terrain's lowest point; and leaves whose canopy point is above
    the high side start higher than those above the low side would be lifted to."""
    from leafpipe.sim import LeafSim

    size, height_m, base = 6.0, 3.0, 0.0
    write_ramp(tmp_path / "ramp.png", "png16")
    shot = write_shot(tmp_path / "s.yaml",
                      ground=f"{{height: {base}, heightmap: {{file: ramp.png, size_m: {size}, height_m: {height_m}}}}}",
                      emitters="[{name: tree, center: [0.0, 0.6, 0.0], radii: [2.5, 0.5, 2.5], trunk: false, "
                               "release: {start_s: 5.0, end_s: 6.0}}]",
                      extra="collision: {enabled: false}")
    loaded = load(shot, ["leaves.count=400"])
    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir)
    st = sim.to_numpy(sim.state_at_time(0.0))
    p = st["positions"].astype(np.float64)
    half = 0.5 * np.asarray(sim.geo.size[0]).max()
    ground = ramp_height(p[:, 0], p[:, 2], size, height_m, base)
    assert (p[:, 1] >= ground + 0.5 * half - 1e-4).all(), float((p[:, 1] - ground).min())
    assert (ground > 1.2).mean() > 0.2            # a good share hangs over ground above the canopy's bottom
