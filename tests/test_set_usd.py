"""Set pieces from USD (``set[].file`` a .usd/.usda/.usdc with ``prim``), ``set[].collide``, and
the checks every set piece passes (non-finite vertices, no face of positive area).

The USD files are written here with pxr (points and an Xform whose world transform the test
applies by hand); the render's coverage is the closed-form pinhole projection of
:func:`imaging.project`; the cache is read back with pxr.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import refused
from imaging import crypto_matte, facing_quad, load, project, render_one, write_obj_quad, write_shot
from leafpipe import backend
from leafpipe.render.frame import NoLeaves

W, H = 64, 36


@pytest.fixture(scope="module", autouse=True)
def _llvm():
    backend.init_backend("llvm")


def write_usd_board(path, corners, offset=(0.0, 0.0, 0.0), prim="/Props/Board"):
    """A USD stage with an Xform /Props translated by ``offset`` holding the Mesh ``prim``: one quad
    face of ``corners`` (counter-clockwise seen from the side it faces), plus an unrelated Mesh
    /Other far away that must not be read."""
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.Xform.Define(stage, "/Props").AddTranslateOp().Set(Gf.Vec3d(*offset))
    for p, pts in ((prim, corners), ("/Other", np.asarray(corners) + 100.0)):
        m = UsdGeom.Mesh.Define(stage, p)
        m.CreatePointsAttr([Gf.Vec3f(*map(float, c)) for c in pts])
        m.CreateFaceVertexCountsAttr([4])
        m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    stage.GetRootLayer().Save()
    return path


@pytest.mark.parametrize("suffix", [".usda", ".usdc"])
def test_usd_set_piece_renders_where_it_projects(tmp_path, suffix):
    """A 1.2 m USD board facing the camera at z = 0 (its Xform moves it 0.3 m to +X, the set piece
    0.5 m up): Cryptomatte 'board' covers the pixels inside its projection, none outside."""
    corners = np.array(facing_quad(0.0, 0.5, 0.6))
    write_usd_board(tmp_path / f"board{suffix}", corners, offset=(0.3, 0.0, 0.0))
    shot = write_shot(tmp_path / "s.yaml", res=(W, H),
                      set_=f"[{{name: board, file: board{suffix}, prim: /Props/Board, translate: [0.0, 0.5, 0.0]}}]")
    ch, _ = render_one(load(shot), tmp_path, NoLeaves())
    (x0, y0), (x1, y1) = project([[-0.3, 1.6, 0.0], [0.9, 0.4, 0.0]], W, H)     # top-left, bottom-right
    px, py = np.meshgrid(np.arange(W), np.arange(H))
    inside = (px >= np.ceil(x0)) & (px + 1 <= np.floor(x1)) & (py >= np.ceil(y0)) & (py + 1 <= np.floor(y1))
    outside = (px + 1 < x0) | (px > x1) | (py + 1 < y0) | (py > y1)
    matte = crypto_matte(ch, "board", "CryptoObject")
    assert inside.sum() > 100
    assert (matte[inside] > 0.99).all() and (matte[outside] < 0.01).all()


def test_usd_set_piece_is_cached_placed(tmp_path, capsys):
    """`leafpipe cache`: /World/Set/board holds the prim's points through its Xform, scaled by 2,
    rotated 90 degrees about Y (x -> -z, z -> x) and translated; /Other is not read."""
    from pxr import Usd, UsdGeom

    from leafpipe.cli import main

    corners = np.array(facing_quad(0.0, 0.0, 0.5))
    write_usd_board(tmp_path / "board.usd", corners, offset=(0.0, 0.25, 0.0))
    shot = write_shot(tmp_path / "s.yaml", set_="[{name: board, file: board.usd, prim: /Props/Board, scale: 2.0, "
                      "rotate_deg: [0, 90, 0], translate: [1.0, 2.0, -3.0]}]")
    assert main(["cache", str(shot), "--out", str(tmp_path / "c")]) == 0, capsys.readouterr().err
    stage = Usd.Stage.Open(str(tmp_path / "c" / "t.usdc"))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Set/board"))
    q = 2.0 * (corners + [0.0, 0.25, 0.0])
    want = np.stack([q[:, 2] + 1.0, q[:, 1] + 2.0, -q[:, 0] - 3.0], axis=1)
    got = np.array(mesh.GetPointsAttr().Get(), np.float64)
    np.testing.assert_allclose(np.sort(got, 0), np.sort(want, 0), atol=1e-5)
    assert sum(mesh.GetFaceVertexCountsAttr().Get()) == 6                       # the quad as two triangles


def test_collide_false_leaves_a_piece_out_of_the_colliders(tmp_path):
    """colliding_set_pieces: the pieces with collide true (the default), placed, without their
    degenerate triangles (a piece of one good and one zero-area triangle keeps one)."""
    from leafpipe.scene.setpieces import colliding_set_pieces

    write_obj_quad(tmp_path / "near.obj", facing_quad(0.0, 1.0, 0.5))
    write_obj_quad(tmp_path / "far.obj", facing_quad(0.0, 1.0, 0.5, z=-30.0))
    (tmp_path / "sliver.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 4 5\n")
    shot = write_shot(tmp_path / "s.yaml", set_="[{name: near, file: near.obj, translate: [0, 1, 0]}, "
                      "{name: far, file: far.obj, collide: false}, {name: sliver, file: sliver.obj}]")
    loaded = load(shot)
    assert [s.collide for s in loaded.shot.set] == [True, False, True]
    pieces = {name: (v, f) for name, v, f in colliding_set_pieces(loaded)}
    assert sorted(pieces) == ["near", "sliver"]
    v, f = pieces["near"]
    np.testing.assert_allclose(np.sort(v, 0), np.sort(np.array(facing_quad(0.0, 2.0, 0.5)), 0), atol=1e-6)
    assert len(f) == 2 and f.dtype == np.uint32
    v, f = pieces["sliver"]
    assert len(f) == 1 and np.allclose(np.sort(v[f[0]], 0), [[0, 0, 0], [0, 0, 0], [1, 1, 0]])


# ----------------------------------------------------------------------------- bad input
def _files(d):
    from pxr import Usd, UsdGeom

    write_usd_board(d / "board.usda", np.array(facing_quad(0.0, 0.0, 0.5)))
    stage = Usd.Stage.CreateNew(str(d / "nan.usda"))
    m = UsdGeom.Mesh.Define(stage, "/M")
    m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (float("nan"), 1, 0)])
    m.CreateFaceVertexCountsAttr([3])
    m.CreateFaceVertexIndicesAttr([0, 1, 2])
    m = UsdGeom.Mesh.Define(stage, "/Bad")
    m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    m.CreateFaceVertexCountsAttr([3])
    m.CreateFaceVertexIndicesAttr([0, 1, 7])
    stage.GetRootLayer().Save()
    (d / "corrupt.usdc").write_bytes(b"PXR-USDC not really a crate file")
    (d / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 0 1\nf 1 3 2\n")
    (d / "line.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                                "end_header\n0 0 0\n1 0 0\n2 0 0\n3 0 1 2\n")


@pytest.mark.parametrize("piece, key, fragment", [
    ("{name: b, file: missing.usda, prim: /M}", "set[0].file", "missing.usda' not found"),
    ("{name: b, file: corrupt.usdc, prim: /M}", "set[0].file", "cannot read USD stage"),
    ("{name: b, file: board.usda, prim: /Props/None}", "set[0].prim", "no prim /Props/None in board.usda"),
    ("{name: b, file: board.usda, prim: /Props}", "set[0].prim", "prim /Props is a Xform, not a Mesh"),
    ("{name: b, file: board.usda, prim: 'Props'}", "set[0].prim", "a .usda file needs the path of the Mesh prim"),
    ("{name: b, file: board.usda}", "set[0].prim", "(got None, expected a prim path /...)"),
    ("{name: b, file: board.obj, prim: /Props/Board}", "set[0].prim", "a prim path is for USD files only"),
    ("{name: b, file: nan.usda, prim: /M}", "set[0].file", "vertex 2 is not finite"),
    ("{name: b, file: nan.usda, prim: /Bad}", "set[0].prim", "face vertex counts and indices do not match"),
    ("{name: b, file: nan.obj}", "set[0].file", "nan.obj"),
    ("{name: b, file: line.ply}", "set[0].file", "has no face of positive area"),
    ("{name: b, file: board.fbx}", "set[0].file", "set mesh file must be one of .ply, .obj, .usd, .usda, .usdc"),
])
def test_bad_set_piece_is_refused_at_its_line(tmp_path, piece, key, fragment):
    """`leafpipe validate`: exit 2, one line `FILE:LINE: set[0].KEY: message`."""
    _files(tmp_path)
    write_obj_quad(tmp_path / "board.obj", facing_quad(0.0, 0.0, 0.5))
    shot = write_shot(tmp_path / "s.yaml", set_="\n  - " + piece)
    line = next(i for i, t in enumerate(shot.read_text().splitlines(), 1) if "name: b" in t)
    msg = refused("validate", str(shot))
    assert msg.startswith(f"leafpipe: {shot}:{line}: {key}: "), msg
    assert fragment in msg, msg
