"""Tree assets for ``emitters[].from_mesh``: leaf cards (each one leaf) and bark (set geometry).

An asset is read once per process (:func:`read_asset`, cached by file, modification time and
placement) into a :class:`TreeAsset` in world space (metres, Y up):

* PLY / OBJ (through meshio, :func:`read_mesh_file`, which reads the set pieces too): the
  ``quad`` cells are the cards; triangles and other polygons (fan-triangulated) are bark.
* USD (through pxr): ``cards`` names a ``Mesh`` prim whose faces (all quads) are the cards, or a
  ``PointInstancer`` whose points are: each the unit quad ``(-0.5, 0, 0.5) .. (0.5, 0, -0.5)``
  (leafpipe's cache prototype: width along local x, normal +y, stem at z = +0.5, tip at z = -0.5,
  so ``scales = (width, 1, length)``) through the point's
  ``scales``, normalised ``orientations`` and ``positions`` (prototypes and their transforms are
  not read). Every other ``Mesh`` prim outside the named
  prim is bark. Prims are read at their earliest time sample, through their world transforms.

Card corners are in the order stem-left, stem-right, tip-right, tip-left (``leafpipe asset tree``).
A card's leaf frame matches :mod:`leafpipe.sim.quads`: ``Tan`` (width) is the mean of the
stem-left -> stem-right and tip-left -> tip-right edges, ``Lup`` (length, stem -> tip) the mean
of the two side edges made orthogonal to ``Tan``, ``Nor = Tan x Lup`` (the winding normal);
width and length are the edges' extents along ``Tan`` and ``Lup``, the centre the corners' mean.
A rectangular card is reproduced exactly by the leaf quad ``C +- Tan w/2 +- Lup l/2``.

Placement (``scale``, ``rotate_deg``, ``translate``) is applied after the file's own transforms, in
the convention of set pieces (:func:`placement`, :func:`leafpipe.scene.setpieces.set_mesh_arrays`).

:func:`read_mesh` reads plain geometry through the same readers (a ``set[]`` piece or a
``ground.mesh`` from USD, a terrain from any of the formats): every face of a PLY/OBJ file, or
one ``Mesh`` prim of a USD stage, fan-triangulated, placed as above. A vertex coordinate that is
not finite (NaN or infinity) is refused by both readers.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from leafpipe.errors import first_line

UNIT_CARD = np.array([[-0.5, 0.0, 0.5], [0.5, 0.0, 0.5], [0.5, 0.0, -0.5], [-0.5, 0.0, -0.5]])
MIN_CARD_EDGE_M = 1e-6


class AssetReadError(ValueError):
    """An asset that cannot be read or holds no cards; the caller adds the file and the key
    (``key``: the from_mesh field at fault, 'file' or 'cards')."""

    def __init__(self, message: str, key: str = "file"):
        super().__init__(message)
        self.key = key


@dataclass(frozen=True)
class TreeAsset:
    """A placed asset: ``C`` cards and the bark mesh, float64 world space."""

    centres: np.ndarray        # (C, 3) card centres, metres
    frames: np.ndarray         # (C, 3, 3) columns Tan (width), Nor (normal), Lup (stem -> tip)
    sizes: np.ndarray          # (C, 2) width, length, metres
    bark_vertices: np.ndarray  # (V, 3)
    bark_faces: np.ndarray     # (F, 3) int32

    @property
    def card_count(self) -> int:
        return len(self.centres)


# ----------------------------------------------------------------------------- placement
def _axis_rotation(axis: int, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def placement(scale: float, rotate_deg, translate) -> np.ndarray:
    """The 4x4 (column-vector) matrix ``T @ Rz @ Ry @ Rx @ S`` of a set piece's placement."""
    rx, ry, rz = (float(a) for a in rotate_deg)
    m = np.eye(4)
    m[:3, :3] = _axis_rotation(2, rz) @ _axis_rotation(1, ry) @ _axis_rotation(0, rx) * float(scale)
    m[:3, 3] = np.asarray(translate, np.float64)
    return m


def _apply(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ m[:3, :3].T + m[:3, 3]


# ----------------------------------------------------------------------------- cards
def card_frames(corners: np.ndarray):
    """(centres (C, 3), frames (C, 3, 3) columns Tan/Nor/Lup, sizes (C, 2)) of cards (C, 4, 3)."""
    c0, c1, c2, c3 = (corners[:, k] for k in range(4))
    t_raw = 0.5 * ((c1 - c0) + (c2 - c3))
    l_raw = 0.5 * ((c3 - c0) + (c2 - c1))
    width = np.linalg.norm(t_raw, axis=1)
    tan = t_raw / np.maximum(width, 1e-30)[:, None]
    l_orth = l_raw - np.sum(l_raw * tan, axis=1)[:, None] * tan
    length = np.linalg.norm(l_orth, axis=1)
    bad = np.flatnonzero((width < MIN_CARD_EDGE_M) | (length < MIN_CARD_EDGE_M))
    if len(bad):
        raise AssetReadError(f"card {int(bad[0])} is degenerate (width {width[bad[0]]:.3g} m, "
                          f"length {length[bad[0]]:.3g} m)")
    lup = l_orth / length[:, None]
    nor = np.cross(tan, lup)
    return corners.mean(axis=1), np.stack([tan, nor, lup], axis=2), np.stack([width, length], axis=1)


def _fan(polys: np.ndarray) -> np.ndarray:
    """Fan triangles (P (k-2), 3) of polygons (P, k)."""
    k = polys.shape[1]
    return np.concatenate([polys[:, [0, i, i + 1]] for i in range(1, k - 1)]) if k >= 3 else np.zeros((0, 3), int)


# ----------------------------------------------------------------------------- PLY / OBJ
class MeshFileError(ValueError):
    """A PLY/OBJ file that meshio cannot read; the message is the reader's reason, one line."""


def read_mesh_file(path: str | Path) -> tuple[np.ndarray, list[tuple[str, np.ndarray]]]:
    """The points (V, 3) float64 and cells ``[(type, (n, k) int64 indices)]`` (file order) of a PLY
    or OBJ file, through meshio: the one reader of PLY/OBJ meshes, tree assets and set pieces alike.

    Raises:
        MeshFileError: meshio cannot read the file.
    """
    import meshio

    path = Path(path)
    reader = meshio.ply.read if path.suffix.lower() == ".ply" else meshio.obj.read   # (meshio.read exits on errors)
    try:
        mesh = reader(str(path))
    except Exception as e:  # noqa: BLE001 - meshio raises many kinds on a corrupt file
        raise MeshFileError(first_line(e)) from None
    return (np.asarray(mesh.points, np.float64)[:, :3],
            [(c.type, np.asarray(c.data, np.int64)) for c in mesh.cells])


def fan_triangles(cells: list[tuple[str, np.ndarray]], types: tuple[str, ...]) -> np.ndarray:
    """Fan triangles (F, 3) of the cells whose type is one of ``types`` (``"polygon"``: any
    polygon cell), in file order."""
    tris = [_fan(d) for t, d in cells if t in types or ("polygon" in types and t.startswith("polygon"))]
    return np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)


def own_vertices(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertices the triangles ``faces`` use (in file order) and the faces renumbered to them."""
    used, faces = np.unique(faces, return_inverse=True)
    return points[used], faces.reshape(-1, 3)


def _read_meshio(path: Path):
    """(card corners (C, 4, 3), bark vertices (V, 3), bark triangles (F, 3)) of a PLY/OBJ file."""
    try:
        pts, cells = read_mesh_file(path)
    except MeshFileError as e:
        raise AssetReadError(f"cannot read mesh: {e}") from None
    quads = [d for t, d in cells if t == "quad"]
    corners = pts[np.concatenate(quads)] if quads else np.zeros((0, 4, 3))
    verts, faces = own_vertices(pts, fan_triangles(cells, ("triangle", "polygon")))   # the bark's own
    return corners, verts, faces


# ----------------------------------------------------------------------------- USD
def _gf_rows(m) -> np.ndarray:
    """A Gf row-vector matrix as a 4x4 column-vector numpy matrix."""
    return np.array(m, np.float64).T


def _usd_mesh(prim, time):
    """(points (P, 3) world, counts, indices) of a UsdGeom.Mesh prim."""
    from pxr import UsdGeom

    mesh = UsdGeom.Mesh(prim)
    xf = _gf_rows(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))
    pts = np.asarray(mesh.GetPointsAttr().Get(time) or [], np.float64).reshape(-1, 3)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(time) or [], np.int64)
    idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(time) or [], np.int64)
    return _apply(xf, pts), counts, idx


def _usd_triangles(counts: np.ndarray, idx: np.ndarray) -> np.ndarray:
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    out = [_fan(idx[starts[counts == k][:, None] + np.arange(k)]) for k in np.unique(counts) if k >= 3]
    return np.concatenate(out) if out else np.zeros((0, 3), np.int64)


def _instance_transforms(inst, time) -> list:
    """Each point's ``scale * rotate * translate`` (Gf, row vectors), its orientation normalised:
    ``ComputeInstanceTransformsAtTime`` takes half-precision quaternions as they are, whose norm
    is off 1 by up to 2e-4, which would skew the card."""
    from pxr import Gf

    pos = inst.GetPositionsAttr().Get(time) or []
    ori = inst.GetOrientationsAttr().Get(time) or [Gf.Quath(1.0)] * len(pos)
    scl = inst.GetScalesAttr().Get(time) or [Gf.Vec3f(1.0)] * len(pos)
    if not (len(pos) == len(ori) == len(scl)):
        raise AssetReadError(f"prim {inst.GetPath()}: positions, orientations and scales differ in length "
                             f"({len(pos)}, {len(ori)}, {len(scl)})", "cards")
    return [Gf.Matrix4d().SetScale(Gf.Vec3d(s)) * Gf.Matrix4d().SetRotate(Gf.Rotation(Gf.Quatd(q).GetNormalized()))
            * Gf.Matrix4d().SetTranslate(Gf.Vec3d(p)) for p, q, s in zip(pos, ori, scl)]


def _usd_cards(prim, time) -> np.ndarray:
    """Card corners (C, 4, 3) of a Mesh prim (quad faces) or a PointInstancer (its points)."""
    from pxr import UsdGeom

    if prim.IsA(UsdGeom.PointInstancer):
        world = _gf_rows(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))
        mats = np.array([world @ _gf_rows(x) for x in _instance_transforms(UsdGeom.PointInstancer(prim), time)])
        mats = mats.reshape(-1, 4, 4)
        return np.einsum("cij,kj->cki", mats[:, :3, :3], UNIT_CARD) + mats[:, None, :3, 3]
    if not prim.IsA(UsdGeom.Mesh):
        raise AssetReadError(f"prim {prim.GetPath()} is a {prim.GetTypeName() or 'typeless prim'}, "
                             "not a Mesh or PointInstancer", "cards")
    pts, counts, idx = _usd_mesh(prim, time)
    if np.any(counts != 4):
        raise AssetReadError(f"prim {prim.GetPath()}: cards must be quads (a face has "
                             f"{int(counts[counts != 4][0])} vertices)", "cards")
    return pts[idx.reshape(-1, 4)]


def _read_usd(path: Path, cards: str):
    """(card corners, bark vertices, bark triangles) of a USD stage."""
    from pxr import Sdf, Tf, Usd, UsdGeom

    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as e:
        raise AssetReadError(f"cannot read USD stage: {first_line(e)}") from None
    if not Sdf.Path.IsValidPathString(cards):
        raise AssetReadError(f"{cards!r} is not a valid prim path", "cards")
    prim = stage.GetPrimAtPath(cards)
    if not prim.IsValid():
        raise AssetReadError(f"no prim {cards} in {path.name}", "cards")
    time = Usd.TimeCode.EarliestTime()
    corners = _usd_cards(prim, time)
    verts, faces, n = [], [], 0
    for p in stage.Traverse():
        if p.IsA(UsdGeom.Mesh) and not p.GetPath().HasPrefix(prim.GetPath()):
            pts, counts, idx = _usd_mesh(p, time)
            verts.append(pts)
            faces.append(_usd_triangles(counts, idx) + n)
            n += len(pts)
    v = np.concatenate(verts) if verts else np.zeros((0, 3))
    f = np.concatenate(faces) if faces else np.zeros((0, 3), np.int64)
    return corners, v, f


# ----------------------------------------------------------------------------- plain meshes
def _mesh_meshio(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3), triangles (F, 3)) of every face of a PLY/OBJ file (polygons fan-triangulated),
    through :func:`read_mesh_file`, the one PLY/OBJ reader."""
    try:
        pts, cells = read_mesh_file(path)
    except MeshFileError as e:
        raise AssetReadError(f"cannot read mesh: {e}") from None
    if pts.ndim != 2 or not len(pts):
        raise AssetReadError("cannot read mesh: no vertices found")
    return pts, fan_triangles(cells, ("triangle", "quad", "polygon"))


def _mesh_usd(path: Path, prim_path: str | None) -> tuple[np.ndarray, np.ndarray]:
    """(world vertices (V, 3), triangles (F, 3)) of the Mesh prim ``prim_path`` of a USD stage."""
    from pxr import Sdf, Tf, Usd, UsdGeom

    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as e:
        raise AssetReadError(f"cannot read USD stage: {first_line(e)}") from None
    if not prim_path or not Sdf.Path.IsValidPathString(prim_path) or not prim_path.startswith("/"):
        raise AssetReadError(f"{prim_path!r} is not a valid prim path", "prim")
    prim = stage.GetPrimAtPath(prim_path)
    if not prim.IsValid():
        raise AssetReadError(f"no prim {prim_path} in {path.name}", "prim")
    if not prim.IsA(UsdGeom.Mesh):
        raise AssetReadError(f"prim {prim_path} is a {prim.GetTypeName() or 'typeless prim'}, not a Mesh", "prim")
    pts, counts, idx = _usd_mesh(prim, Usd.TimeCode.EarliestTime())
    if counts.sum() != len(idx) or (len(idx) and (idx.min() < 0 or idx.max() >= len(pts))):
        raise AssetReadError(f"prim {prim_path}: face vertex counts and indices do not match its "
                             f"{len(pts)} points", "prim")
    return pts, _usd_triangles(counts, idx)


def read_mesh(path: str | Path, prim: str | None = None, scale: float = 1.0, rotate_deg=(0.0, 0.0, 0.0),
              translate=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The placed triangles of a mesh file (cached per file version, prim and placement).

    Args:
        path: PLY, OBJ (every face) or USD (``.usd``, ``.usda``, ``.usdc``: the Mesh prim ``prim``,
            through its world transform at its earliest time sample).
        prim: USD only: the Mesh prim's path.
        scale, rotate_deg, translate: the placement (module docstring).

    Returns:
        ``(vertices (V, 3) float64, triangles (F, 3) int64)``, read-only, world space.

    Raises:
        AssetReadError: the file is missing, unreadable or holds a non-finite vertex coordinate
            (key 'file'); ``prim`` names no Mesh prim (key 'prim').
    """
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        raise AssetReadError(f"mesh file {str(path)!r} not found") from None
    if not path.is_file():
        raise AssetReadError(f"mesh file {str(path)!r} is not a file")
    return _mesh_cached(str(path.resolve()), st.st_mtime_ns, st.st_size, prim, float(scale),
                        tuple(float(a) for a in rotate_deg), tuple(float(t) for t in translate))


@functools.lru_cache(maxsize=16)
def _mesh_cached(path: str, _mtime: int, _size: int, prim, scale, rotate_deg, translate):
    p = Path(path)
    v, f = _mesh_meshio(p) if p.suffix.lower() in (".ply", ".obj") else _mesh_usd(p, prim)
    _check_finite(v)
    v = _apply(placement(scale, rotate_deg, translate), v)
    f = np.asarray(f, np.int64).reshape(-1, 3)
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise AssetReadError(f"a face names vertex {int(f.max())}, beyond the file's {len(v)} vertices")
    for a in (v, f):
        a.setflags(write=False)
    return v, f


def _check_finite(points: np.ndarray) -> None:
    bad = np.flatnonzero(~np.all(np.isfinite(points), axis=1))
    if len(bad):
        raise AssetReadError(f"vertex {int(bad[0])} is not finite ({', '.join(f'{x:g}' for x in points[bad[0]])}); "
                             f"{len(bad)} such vertices")


# ----------------------------------------------------------------------------- read
def read_asset(path: str | Path, cards: str | None = None, scale: float = 1.0,
               rotate_deg=(0.0, 0.0, 0.0), translate=(0.0, 0.0, 0.0)) -> TreeAsset:
    """The placed cards and bark of an asset file (cached per file version and placement).

    Args:
        path: PLY, OBJ or USD file.
        cards: USD: the Mesh or PointInstancer prim path of the cards; PLY/OBJ: None or 'quads'.
        scale, rotate_deg, translate: the placement (module docstring).

    Raises:
        AssetReadError: the file is missing or unreadable, holds no cards, a degenerate card, or
            ``cards`` names no Mesh/PointInstancer prim.
    """
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        raise AssetReadError(f"asset file {str(path)!r} not found") from None
    if not path.is_file():
        raise AssetReadError(f"asset file {str(path)!r} is not a file")
    return _read_cached(str(path.resolve()), st.st_mtime_ns, st.st_size, cards, float(scale),
                        tuple(float(a) for a in rotate_deg), tuple(float(t) for t in translate))


@functools.lru_cache(maxsize=16)
def _read_cached(path: str, _mtime: int, size: int, cards, scale, rotate_deg, translate) -> TreeAsset:
    p = Path(path)
    if p.suffix.lower() in (".ply", ".obj"):
        corners, verts, faces = _read_meshio(p)
    else:
        corners, verts, faces = _read_usd(p, cards)
    _check_finite(corners.reshape(-1, 3))
    _check_finite(verts)
    if len(corners) == 0:
        if cards is None or cards == "quads":
            raise AssetReadError(f"{p.name} has no leaf cards (quad faces)")
        raise AssetReadError(f"prim {cards} holds no cards", "cards")
    m = placement(scale, rotate_deg, translate)
    corners = _apply(m, corners.reshape(-1, 3)).reshape(-1, 4, 3)
    centres, frames, sizes = card_frames(corners)
    for a in (centres, frames, sizes):
        a.setflags(write=False)
    return TreeAsset(centres, frames, sizes, _apply(m, verts), np.asarray(faces, np.int32))


def emitter_asset(from_mesh, base_dir) -> TreeAsset:
    """:func:`read_asset` of a validated ``emitters[].from_mesh`` (file relative to ``base_dir``)."""
    p = Path(from_mesh.file)
    if not p.is_absolute():
        p = Path(base_dir if base_dir is not None else Path.cwd()) / p
    return read_asset(p, from_mesh.cards, from_mesh.scale, from_mesh.rotate_deg, from_mesh.translate)
