"""``emitters[].from_mesh``: the leaf cards of a tree asset (PLY, OBJ, USD Mesh or PointInstancer)
become leaves sitting exactly on their cards; the rest of the asset is bark (render, USD cache).

References are independent of leafpipe's reader: the card corners come back from the file through
meshio (PLY/OBJ) or pxr attribute reads, the placement is written out by hand, a PointInstancer's
rotations come from scipy."""

from __future__ import annotations

import numpy as np
import pytest

from imaging import crypto_matte, manifest, project, render_one

CARD_TOL_M = 1e-5


# ----------------------------------------------------------------------------- tiny assets
def _cards(n: int, seed: int = 3) -> np.ndarray:
    """``n`` rectangular cards (n, 4, 3) at random orientations around (0, 2, 0), corner order
    stem-left, stem-right, tip-right, tip-left."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        tan, lup = q[:, 0], q[:, 1]
        c = np.array([0.0, 2.0, 0.0]) + rng.uniform(-0.6, 0.6, 3)
        hw, ln = rng.uniform(0.02, 0.06), rng.uniform(0.05, 0.12)
        stem = c - 0.5 * ln * lup
        out.append([stem - hw * tan, stem + hw * tan, stem + hw * tan + ln * lup, stem - hw * tan + ln * lup])
    return np.asarray(out)


BARK = np.array([[-0.2, 0.0, 0.0], [0.2, 0.0, 0.0], [0.2, 1.6, 0.0], [-0.2, 1.6, 0.0]])   # a bark panel


def write_asset(path, cards: np.ndarray, bark: bool = True):
    """A PLY/OBJ asset through meshio: bark as 2 triangles, cards as quads (cards may be empty)."""
    import meshio

    pts = np.concatenate([BARK, cards.reshape(-1, 3)]) if bark else cards.reshape(-1, 3)
    cells = [("triangle", np.array([[0, 1, 2], [0, 2, 3]], np.int32))] if bark else []
    if len(cards):
        cells.append(("quad", (4 if bark else 0) + np.arange(4 * len(cards), dtype=np.int32).reshape(-1, 4)))
    kw = {"binary": True} if str(path).endswith(".ply") else {}
    meshio.write(str(path), meshio.Mesh(pts, cells), **kw)
    return path


def read_corners(path) -> np.ndarray:
    """The quad cells' corners as meshio reads them back: the independent reference."""
    import meshio

    m = meshio.read(str(path))
    return np.concatenate([m.points[c.data] for c in m.cells if c.type == "quad"]).astype(np.float64)


def place_y90(p, scale=2.0, translate=(1.0, 0.0, -1.0)):
    """scale, then 90 degrees about +Y ((x, y, z) -> (z, y, -x)), then translate: written out by hand."""
    p = np.asarray(p, np.float64) * scale
    return np.stack([p[..., 2], p[..., 1], -p[..., 0]], -1) + np.asarray(translate)


def shot_text(emitters: str, count: int, extra: str = "") -> str:
    return f"""version: 1
name: fm
seed: 11
frames: {{start: 1, end: 4, fps: 24}}
leaves: {{count: {count}, species: [{{name: maple, weight: 1}}, {{name: oak, weight: 1}}]}}
emitters: {emitters}
ground: {{height: 0.0, size_m: 30.0}}
camera: {{position: [0.0, 1.0, 9.0], target: [0.0, 1.0, 0.0]}}
render: {{resolution: [96, 54], spp: 4, max_depth: 3, motion_blur: {{shutter_deg: 0}}, denoise: false}}
outputs: {{exr: {{colour_space: rec709}}}}
{extra}
"""


FM = "{{name: tree, from_mesh: {{file: {file}{opts}}}, release: {{start_s: 1.0, end_s: 2.0, prerelease_sway_m: 0.0}}}}"
ELL = "{name: bush, center: [3.0, 2.0, 0.0], radii: [0.5, 0.5, 0.5], release: {start_s: 1.0, end_s: 2.0}}"


def write_shot(tmp_path, file, count, opts="", ellipsoid=True, extra=""):
    ems = "[" + FM.format(file=file, opts=opts) + (", " + ELL if ellipsoid else "") + "]"
    p = tmp_path / "shot.yaml"
    p.write_text(shot_text(ems, count, extra))
    return p


def hanging_quads(loaded, leaf_ids=None) -> tuple[np.ndarray, dict]:
    """(quad corners (N, 4, 3) at t = 0, before any release, in leaf-id order; the sim's statics)."""
    from leafpipe.sim import LeafSim

    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir, leaf_ids=leaf_ids, order="id")
    q = sim.quads(sim.state_at_time(0.0), normals=False)
    return np.asarray(q.vertex_positions, np.float64).reshape(-1, 4, 3), sim


# ----------------------------------------------------------------------------- leaves on cards
@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_cards_become_leaves_on_their_cards(tmp_path, backend_name, suffix):
    from leafpipe.config import load_shot

    asset = write_asset(tmp_path / f"tree{suffix}", _cards(5))
    loaded = load_shot(write_shot(tmp_path, asset.name, 5 + 40,
                                  opts=", scale: 2.0, rotate_deg: [0, 90, 0], translate: [1.0, 0.0, -1.0]"))
    quads, sim = hanging_quads(loaded)
    ref = place_y90(read_corners(asset))
    np.testing.assert_allclose(quads[:5], ref, atol=CARD_TOL_M, rtol=0)
    emitter = np.asarray(sim.cons.emitter)
    assert (emitter[:5] == 0).all() and (emitter[5:] == 1).all()      # the card count, and only those
    # the sizes are the cards' edge lengths; species and tint stay per-leaf random
    st = sim.static_numpy(order="id")
    np.testing.assert_allclose(st["size"][:5, 0], np.linalg.norm(ref[:, 1] - ref[:, 0], axis=1), rtol=1e-5)
    np.testing.assert_allclose(st["size"][:5, 1], np.linalg.norm(ref[:, 3] - ref[:, 0], axis=1), rtol=1e-5)
    assert len(set(st["species"].tolist())) == 2
    # the ellipsoid's leaves stay in their canopy
    centres = quads[5:].mean(axis=1)
    assert (np.linalg.norm(centres - [3.0, 2.0, 0.0], axis=1) < 0.5 + 0.2).all()


@pytest.mark.slow
def test_fewer_leaves_than_cards_sit_on_a_uniform_subset(tmp_path, backend_name):
    """leaves.count below the cards: each leaf hangs on a distinct card (matched against meshio's
    read-back corners), the subset is spread uniformly over the asset (its share of the first
    half of the cards is binomial), the ellipsoid gets none, and a chunk sees the same cards."""
    from leafpipe.config import load_shot

    asset = write_asset(tmp_path / "tree.ply", _cards(400))
    ref = read_corners(asset)
    loaded = load_shot(write_shot(tmp_path, asset.name, 100))
    quads, sim = hanging_quads(loaded)
    d = np.abs(quads[:, None] - ref[None]).max(axis=(2, 3))            # (leaf, card) largest corner gap
    card = d.argmin(axis=1)
    assert (d.min(axis=1) < CARD_TOL_M).all() and len(set(card.tolist())) == 100
    assert np.all(np.diff(card) > 0)                                    # kept in card order
    first_half = np.mean(card < 200)
    assert abs(first_half - 0.5) < 4 * np.sqrt(0.25 / 100) * np.sqrt(300 / 399)   # hypergeometric sd
    assert (np.asarray(sim.cons.emitter) == 0).all()
    part, _ = hanging_quads(loaded, leaf_ids=np.arange(40, 60))
    np.testing.assert_array_equal(part, quads[40:60])


@pytest.mark.slow
def test_tree_asset_leaves_sit_on_its_cards(tmp_path, backend_name):
    """`leafpipe asset tree` output: every card is a leaf, hanging on its card."""
    from leafpipe.config import load_shot
    from leafpipe.scene.tree import grow_tree, write_tree

    tree = grow_tree("birch", 2)
    asset = write_tree(tree, tmp_path / "birch.ply")
    n = len(tree.cards)
    loaded = load_shot(write_shot(tmp_path, asset.name, n, ellipsoid=False))
    quads, _ = hanging_quads(loaded)
    np.testing.assert_allclose(quads, read_corners(asset), atol=CARD_TOL_M, rtol=0)


@pytest.mark.slow
def test_chunking_invariance(tmp_path, backend_name):
    """A leaf's values do not depend on which other leaves are simulated (cards and ellipsoid alike)."""
    from leafpipe.config import load_shot

    asset = write_asset(tmp_path / "tree.ply", _cards(6))
    loaded = load_shot(write_shot(tmp_path, asset.name, 30))
    full, sim = hanging_quads(loaded)
    ids = np.array([17, 4, 0, 29, 5, 6], np.uint32)
    part, part_sim = hanging_quads(loaded, ids)
    assert np.array_equal(part, full[ids])                  # order='id': the order of leaf_ids
    for t in (1.3, 2.5):
        a = sim.to_numpy(sim.state_at_time(t))
        b = part_sim.to_numpy(part_sim.state_at_time(t))
        for k in ("positions", "orientations", "landing_time"):
            assert np.array_equal(b[k], a[k][np.sort(ids)]), k


# ----------------------------------------------------------------------------- USD
def _usd_asset(path, kind: str, extras: bool = False):
    """/Tree (translated by (0.5, 0, 0)) with a bark Mesh and its cards as a quad Mesh or a
    PointInstancer (prototype under it); ``extras``: also a triangle Mesh /Tree/Twig and an empty
    PointInstancer /Tree/Empty. Returns the reference corners (C, 4, 3)."""
    from pxr import Gf, Usd, UsdGeom, Vt
    from scipy.spatial.transform import Rotation

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    root = UsdGeom.Xform.Define(stage, "/Tree")
    root.AddTranslateOp().Set(Gf.Vec3d(0.5, 0.0, 0.0))
    bark = UsdGeom.Mesh.Define(stage, "/Tree/Bark")
    bark.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(BARK.astype(np.float32)))
    bark.CreateFaceVertexCountsAttr([4])
    bark.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    shift = np.array([0.5, 0.0, 0.0])
    if extras:
        twig = UsdGeom.Mesh.Define(stage, "/Tree/Twig")
        twig.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
        twig.CreateFaceVertexCountsAttr([3])
        twig.CreateFaceVertexIndicesAttr([0, 1, 2])
        UsdGeom.PointInstancer.Define(stage, "/Tree/Empty")
    if kind == "mesh":
        cards = _cards(4).astype(np.float32)
        m = UsdGeom.Mesh.Define(stage, "/Tree/Cards")
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(cards.reshape(-1, 3)))
        m.CreateFaceVertexCountsAttr([4] * len(cards))
        m.CreateFaceVertexIndicesAttr(list(range(4 * len(cards))))
        stage.Save()
        pts = np.array(m.GetPointsAttr().Get())                  # as stored (float32)
        return pts.reshape(-1, 4, 3).astype(np.float64) + shift
    inst = UsdGeom.PointInstancer.Define(stage, "/Tree/Leaves")
    proto = UsdGeom.Mesh.Define(stage, "/Tree/Leaves/Protos/card")
    proto.CreatePointsAttr([(-0.5, -0.5, 0), (0.5, -0.5, 0), (0.5, 0.5, 0), (-0.5, 0.5, 0)])
    proto.CreateFaceVertexCountsAttr([4])
    proto.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    inst.CreatePrototypesRel().SetTargets([proto.GetPath()])
    rng = np.random.default_rng(5)
    n = 7
    inst.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(rng.uniform(-1, 1, (n, 3)).astype(np.float32) + [0, 2, 0]))
    quats = Rotation.random(n, random_state=1).as_quat()                         # x, y, z, w
    inst.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(float(q[3]), *map(float, q[:3])) for q in quats]))
    inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(np.c_[rng.uniform(0.04, 0.1, n), np.ones(n), rng.uniform(0.04, 0.1, n)].astype(np.float32)))
    inst.CreateProtoIndicesAttr([0] * n)
    stage.Save()
    i2 = inst
    pos = np.array(i2.GetPositionsAttr().Get(), np.float64)
    ori = np.array([[q.GetImaginary()[0], q.GetImaginary()[1], q.GetImaginary()[2], q.GetReal()]
                    for q in i2.GetOrientationsAttr().Get()], np.float64)   # as stored (half precision)
    sc = np.array(i2.GetScalesAttr().Get(), np.float64)
    unit = np.array([[-0.5, 0.0, 0.5], [0.5, 0.0, 0.5], [0.5, 0.0, -0.5], [-0.5, 0.0, -0.5]])
    rot = Rotation.from_quat(ori).as_matrix()
    return np.einsum("nij,nkj->nki", rot, unit[None] * sc[:, None, :]) + pos[:, None] + shift


@pytest.mark.slow
@pytest.mark.parametrize("kind, prim", [("instancer", "/Tree/Leaves"), ("mesh", "/Tree/Cards")])
def test_usd_cards(tmp_path, backend_name, kind, prim):
    from leafpipe.config import load_shot
    from leafpipe.usd.from_sim import set_meshes_and_colours

    ref = _usd_asset(tmp_path / "tree.usda", kind)
    loaded = load_shot(write_shot(tmp_path, "tree.usda", len(ref), opts=f", cards: {prim}", ellipsoid=False))
    quads, _ = hanging_quads(loaded)
    np.testing.assert_allclose(quads, ref, atol=CARD_TOL_M, rtol=0)
    # the other Mesh prim (the bark panel, not the instancer's prototype) is set geometry
    meshes, colours = set_meshes_and_colours(loaded)
    assert [m[0] for m in meshes] == ["tree_bark"]                   # and no procedural trunk
    name, pts, counts, idx = meshes[0]
    np.testing.assert_allclose(np.sort(pts, axis=0), np.sort(BARK + [0.5, 0, 0], axis=0), atol=1e-6)
    assert len(counts) == 2 and (counts == 3).all()
    from leafpipe.colour import parse_colour
    np.testing.assert_allclose(colours["tree_bark"], parse_colour("#4a3b2e", "rec709"), atol=1e-6)


# ----------------------------------------------------------------------------- validation
def run_validate(path, capsys, *d):
    from leafpipe.cli import main

    rc = main(["validate", str(path), *[x for o in d for x in ("-D", o)]])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


@pytest.mark.parametrize("overrides, fragment", [
    (["emitters.0.from_mesh.file=nope.ply"], "emitters[0].from_mesh.file: asset file"),
    (["emitters.0.from_mesh.file=notes.txt"], "from_mesh.file must be one of .ply, .obj, .usd, .usda, .usdc"),
    (["emitters.0.from_mesh.file=bad.ply"], "emitters[0].from_mesh.file: cannot read mesh"),
    (["emitters.0.from_mesh.file=bare.ply"], "emitters[0].from_mesh.file: bare.ply has no leaf cards"),
    (["emitters.0.from_mesh.file=tree.usda"], "from_mesh.cards must be a USD prim path"),
    (["emitters.0.from_mesh.file=tree.usda", "emitters.0.from_mesh.cards=/Tree/Nope"],
     "emitters[0].from_mesh.cards: no prim /Tree/Nope in tree.usda"),
    (["emitters.0.from_mesh.file=tree.usda", "emitters.0.from_mesh.cards=/Tree"],
     "emitters[0].from_mesh.cards: prim /Tree is a Xform, not a Mesh or PointInstancer"),
    (["emitters.0.from_mesh.file=tree.usda", "emitters.0.from_mesh.cards=/Tree/Empty"],
     "emitters[0].from_mesh.cards: prim /Tree/Empty holds no cards"),
    (["emitters.0.from_mesh.file=tree.usda", "emitters.0.from_mesh.cards=/Tree/Twig"],
     "emitters[0].from_mesh.cards: prim /Tree/Twig: cards must be quads (a face has 3 vertices)"),
    (["emitters.0.center=[0, 2, 0]"], "emitter tree: give either center and radii or from_mesh, not both"),
    (["emitters.1.from_mesh={file: tree.ply}"], "emitter bush: give either center and radii or from_mesh"),
])
def test_validate_refuses(tmp_path, capsys, overrides, fragment):
    write_asset(tmp_path / "tree.ply", _cards(5))
    write_asset(tmp_path / "bare.ply", np.zeros((0, 4, 3)))
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat nonsense\n")
    _usd_asset(tmp_path / "tree.usda", "mesh", extras=True)
    path = write_shot(tmp_path, "tree.ply", 20)
    rc, err = run_validate(path, capsys, *overrides)
    assert rc == 2 and len(err) == 1 and str(path) in err[0] and fragment in err[0], err


def test_validate_count_rules(tmp_path, capsys):
    """Only from_mesh emitters: exactly the card count; with an ellipsoid: at least it."""
    write_asset(tmp_path / "tree.ply", _cards(5))
    only = write_shot(tmp_path, "tree.ply", 6, ellipsoid=False)
    rc, err = run_validate(only, capsys)
    assert rc == 2 and f"{only}:5: leaves.count: more leaves than cards, and no ellipsoid emitter" in err[0]
    assert "(got 6, expected at most 5)" in err[0]
    assert run_validate(only, capsys, "leaves.count=5")[0] == 0
    assert run_validate(only, capsys, "leaves.count=3")[0] == 0                  # a subset of the cards
    assert run_validate(write_shot(tmp_path, "tree.ply", 5), capsys)[0] == 0     # the ellipsoid gets none


def test_memory_check_counts_assets(tmp_path):
    from leafpipe.config import load_shot, memory_estimate_bytes
    from leafpipe.config.resources import ASSET_BYTES_PER_FILE_BYTE, asset_bytes
    from leafpipe.errors import ConfigError

    asset = write_asset(tmp_path / "tree.ply", _cards(5))
    path = write_shot(tmp_path, asset.name, 20)
    loaded = load_shot(path)
    assert asset_bytes(loaded) == 2 * ASSET_BYTES_PER_FILE_BYTE * asset.stat().st_size   # again as colliders (bark)
    need = memory_estimate_bytes(loaded.shot, workload="render", assets=asset_bytes(loaded))
    load_shot(path, memory_bytes=int(need / 0.8) + 1)                       # just fits
    with pytest.raises(ConfigError, match="MiB of mesh assets|bytes/leaf"):
        load_shot(path, memory_bytes=int((need - asset_bytes(loaded) // 2) / 0.8))


# ----------------------------------------------------------------------------- render
@pytest.mark.slow
def test_bark_renders_as_an_object(tmp_path, backend_name):
    """The asset's bark panel is a Cryptomatte object `<emitter>_bark` where it projects; no
    procedural trunk is drawn for a from_mesh emitter."""
    from leafpipe.config import load_shot

    write_asset(tmp_path / "tree.ply", _cards(2) + [0.0, 10.0, 0.0])             # cards out of frame
    loaded = load_shot(write_shot(tmp_path, "tree.ply", 2, ellipsoid=False,
                                  opts=", translate: [1.0, 0.0, 0.0]"))
    ch, hd = render_one(loaded, tmp_path, None)
    assert set(manifest(hd, "CryptoObject")) == {"ground", "leaves", "tree_bark"}          # no tree_trunk
    m = crypto_matte(ch, "tree_bark", "CryptoObject")
    (x0, y0), (x1, y1) = project([[0.8, 1.6, 0.0], [1.2, 0.0, 0.0]], 96, 54, (0.0, 1.0, 9.0))
    ys, xs = np.mgrid[0:54, 0:96] + 0.5
    inside = (xs > x0 + 1) & (xs < x1 - 1) & (ys > y0 + 1) & (ys < y1 - 1)
    outside = (xs < x0 - 1) | (xs > x1 + 1) | (ys < y0 - 1) | (ys > y1 + 1)
    assert inside.sum() >= 4
    np.testing.assert_allclose(m[inside], 1.0, atol=1e-6)
    assert m[outside].max() == 0.0


# ----------------------------------------------------------------------------- the release turn
@pytest.mark.slow
def test_release_turns_a_card_leaf_face_down_smoothly(tmp_path, backend_name):
    """A leaf leaves its card (any tilt) with the card's orientation and no spin, turns to its
    fall's own orientation over RELEASE_TURN_S (its output angular velocity is the finite
    difference of its output orientations, scipy, as closely as the fall model's own), and then
    falls mostly face down."""
    from scipy.spatial.transform import Rotation

    from leafpipe.config import load_shot
    from leafpipe.sim import LeafSim
    from leafpipe.sim.pose import RELEASE_TURN_S

    asset = write_asset(tmp_path / "tree.ply", _cards(200) + [0.0, 6.0, 0.0])   # high: no landing in the test
    loaded = load_shot(write_shot(tmp_path, asset.name, 200, ellipsoid=False))
    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir, order="id")
    rel = np.asarray(sim.cons.release_time, np.float64)
    card_q = sim.to_numpy(sim.state_at_time(0.0), order="id")["orientations"]

    def at(dt):
        """Each leaf's state dt after its own release (one time per leaf: a time per distinct release)."""
        out = {}
        for t in np.unique(rel + dt):
            s = sim.to_numpy(sim.state_at_time(float(t)), order="id")
            for k in ("orientations", "angular_velocities"):
                out.setdefault(k, np.zeros_like(s[k]))[np.isclose(rel + dt, t)] = s[k][np.isclose(rel + dt, t)]
        return out

    first = at(1e-4)
    np.testing.assert_allclose(np.abs(np.sum(first["orientations"] * card_q, axis=1)), 1.0, atol=1e-5)
    assert np.abs(first["angular_velocities"]).max() < 0.05
    h = 2e-3
    for dt in (0.15, 0.3):
        a, b, mid = at(dt - h), at(dt + h), at(dt)
        fd = (Rotation.from_quat(b["orientations"]) * Rotation.from_quat(a["orientations"]).inv()).as_rotvec() / (2 * h)
        w = mid["angular_velocities"]
        err = np.linalg.norm(fd - w, axis=1) / np.maximum(np.linalg.norm(fd, axis=1), 1.0)
        # the turn's rate is exact; what is left is the fall model's own (the same spread a second
        # after the turn: median ~1e-4, 90th percentile ~2 %)
        assert np.median(err) < 1e-3 and np.percentile(err, 90) < 0.05, (dt, np.percentile(err, [50, 90]))
    after = at(RELEASE_TURN_S + 0.3)["orientations"]
    normal = Rotation.from_quat(after).apply([0.0, 1.0, 0.0])
    assert np.mean(np.abs(normal[:, 1]) > 0.5) > 0.75            # within 60 deg of broadside (tumbling PT too)
    assert np.mean(np.abs(Rotation.from_quat(card_q).apply([0.0, 1.0, 0.0])[:, 1]) > 0.5) < 0.6   # cards were not
