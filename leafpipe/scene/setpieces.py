"""Set geometry the render and the USD cache share, as plain arrays in world space: procedural
trunks under emitters, the shot's PLY/OBJ set meshes and the from_mesh assets' bark.

A set mesh is read by :func:`leafpipe.scene.asset.read_mesh_file` (meshio), the reader of the
PLY/OBJ tree assets, for ``validate``, the render and the USD cache alike: every polygon
fan-triangulated, the faces' own vertices kept in file order, placed by
:func:`leafpipe.scene.asset.placement` (scale, then rotate, then translate) in float64 and stored
as float32. The files' normals and texture coordinates are not read (a set piece is one colour;
the render shades it with the vertex normals Mitsuba computes from its triangles). A USD set piece
(``.usd``, ``.usda``, ``.usdc``) is the Mesh prim ``set[].prim``, read by
:func:`leafpipe.scene.asset.read_mesh` through its world transform, then placed the same way.

A set piece is refused (a located error) when its file is missing or unreadable, when a vertex
coordinate is not finite, or when none of its triangles has an area of at least
:data:`leafpipe.scene.terrain.DEGENERATE_AREA_M2`; smaller (degenerate) triangles are rendered and
cached as they are (they cover nothing) and left out of its collider
(:func:`colliding_set_pieces`). Open meshes are fine: leaves collide with surfaces.
"""

from __future__ import annotations

import numpy as np

from leafpipe.colour import linear_rec709
from leafpipe.errors import located_error
from leafpipe.scene.asset import (MAX_COORD_M, AssetReadError, MeshFileError, emitter_asset, fan_triangles,
                                  own_vertices, placement, placement_key, read_mesh, read_mesh_file)


def trunk_mesh_arrays(base, top, r0: float, r1: float, segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A tapered open cylinder from ``base`` (radius r0) to ``top`` (radius r1): (vertices (2S, 3), faces (2S, 3))."""
    a = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(a), np.zeros_like(a), np.sin(a)], axis=1)
    v = np.concatenate([np.asarray(base) + r0 * ring, np.asarray(top) + r1 * ring]).astype(np.float32)
    i = np.arange(segments, dtype=np.uint32)
    j = (i + 1) % segments
    f = np.concatenate([np.stack([i, i + segments, j], 1), np.stack([j, i + segments, j + segments], 1)])
    return v, f.astype(np.uint32)


def trunks(shot, floor: float | None = None) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The procedural trunks under emitters with ``trunk: true``: ``(name, vertices, faces)``,
    each from ``floor`` (default ``ground.height``; with a terrain its lowest point,
    :func:`leafpipe.scene.terrain.ground_floor`, so that no trunk floats) up to its canopy's centre.

    Shared by the render and the USD cache, so both show the same set."""
    floor = float(shot.ground.height if floor is None else floor)
    out = []
    for e in shot.emitters:
        if e.from_mesh is not None:          # the asset's own bark instead (bark_meshes)
            continue
        top = np.array(e.center, np.float64)
        height = top[1] - floor
        if not e.trunk or height <= 0.05:
            continue
        r0 = float(np.clip(0.035 * height + 0.04 * min(e.radii[0], e.radii[2]), 0.06, 0.5))
        verts, faces = trunk_mesh_arrays([top[0], floor, top[2]], top, r0, 0.45 * r0)
        out.append((f"{e.name}_trunk", verts, faces))
    return out


def emitter_assets(loaded) -> dict:
    """``{emitter index: TreeAsset}`` of the shot's from_mesh emitters, read (and cached).

    Raises:
        AssetError: a file is missing or unreadable, holds no cards, or names an unknown prim
            (``FILE:LINE: emitters[i].from_mesh.KEY: message``).
    """
    out = {}
    for i, e in enumerate(loaded.shot.emitters):
        if e.from_mesh is None:
            continue
        try:
            out[i] = emitter_asset(e.from_mesh, loaded.base_dir)
        except AssetReadError as exc:
            raise located_error(loaded, ("emitters", i, "from_mesh", exc.key), str(exc)) from None
    return out


def bark_meshes(loaded) -> list[tuple[str, np.ndarray, np.ndarray, list[float]]]:
    """The non-card geometry of the ``from_mesh`` emitters' assets (:mod:`.asset`), world space:
    ``(name '<emitter>_bark', vertices (V, 3) float32, triangles (F, 3) uint32, linear colour)``
    of each asset with any. Shared by the render and the USD cache."""
    out = []
    for i, a in emitter_assets(loaded).items():
        e = loaded.shot.emitters[i]
        if len(a.bark_faces):
            out.append((f"{e.name}_bark", a.bark_vertices.astype(np.float32), a.bark_faces.astype(np.uint32),
                        linear_rec709(e.from_mesh.colour)))
    return out


def set_mesh_arrays(loaded, i: int) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """World-space (vertices (V, 3) float32, triangles (F, 3) int32, linear Rec.709 colour) of set
    mesh ``i`` (module docstring).

    Raises:
        AssetError: the file is missing, unreadable or holds no faces
            (``FILE:LINE: set[i].file: message``).
    """
    s = loaded.shot.set[i]
    path = loaded.resolve(s.file)
    if not path.is_file():
        raise located_error(loaded, ("set", i, "file"), f"mesh file {str(path)!r} not found")
    if path.suffix.lower() in (".usd", ".usda", ".usdc"):
        verts, faces = usd_set_arrays(loaded, i)
    else:
        try:
            points, cells = read_mesh_file(path)
        except MeshFileError as e:
            raise located_error(loaded, ("set", i, "file"), f"cannot read mesh {str(path)!r}: {e}") from None
        verts, faces = own_vertices(points, fan_triangles(cells, ("triangle", "quad", "polygon")))
        if not len(faces):
            raise located_error(loaded, ("set", i, "file"), f"mesh {str(path)!r} holds no faces")
        m = placement(float(s.scale), s.rotate_deg, s.translate)
        verts = (verts @ m[:3, :3].T + m[:3, 3]).astype(np.float32)
    check_surface(loaded, ("set", i, "file"), path, verts, faces)
    _refuse_far(loaded, i, verts)
    return verts.astype(np.float32), faces.astype(np.int32), linear_rec709(s.colour)


def _refuse_far(loaded, i: int, verts: np.ndarray) -> None:
    """A set piece placed beyond :data:`leafpipe.scene.asset.MAX_COORD_M`, located at the key to
    blame (:func:`leafpipe.scene.asset.placement_key`)."""
    bad = np.flatnonzero(~(np.abs(verts) <= MAX_COORD_M).all(axis=1))
    if len(bad):
        s = loaded.shot.set[i]
        key = placement_key(float(np.abs(verts - np.asarray(s.translate)).max()), float(s.scale))
        value = ", ".join(f"{float(x):g}" for x in verts[bad[0]])
        raise located_error(loaded, ("set", i, key), f"{s.file}: a vertex lies beyond {MAX_COORD_M:.0e} m once "
                            f"placed (scale {s.scale:g}, translate {list(s.translate)}): ({value})")


def usd_set_arrays(loaded, i: int) -> tuple[np.ndarray, np.ndarray]:
    """World-space (vertices (V, 3) float32, triangles (F, 3) uint32) of a USD set piece's Mesh prim."""
    s = loaded.shot.set[i]
    try:
        v, f = read_mesh(loaded.resolve(s.file), s.prim, s.scale, s.rotate_deg, s.translate)
    except AssetReadError as exc:
        raise located_error(loaded, ("set", i, exc.key), str(exc)) from None
    return v.astype(np.float32), f.astype(np.uint32)


def check_surface(loaded, key_path: tuple, path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Refuse a mesh with a non-finite vertex or without a triangle of positive area (module docstring)."""
    from leafpipe.scene.terrain import drop_degenerate

    bad = np.flatnonzero(~np.all(np.isfinite(vertices), axis=1))
    if len(bad):
        raise located_error(loaded, key_path, f"mesh {str(path)!r}: vertex {int(bad[0])} is not finite "
                            f"({len(bad)} such vertices)")
    if not len(drop_degenerate(vertices, faces)):
        raise located_error(loaded, key_path, f"mesh {str(path)!r} has no face of positive area "
                            f"({len(faces)} faces)")


def colliding_set_pieces(loaded) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The set pieces leaves collide with (``collide: true``, the default): ``(name, vertices (V, 3)
    float32, triangles (F, 3) uint32)``, world space, without degenerate triangles (module docstring)."""
    from leafpipe.scene.terrain import drop_degenerate

    out = []
    for i, s in enumerate(loaded.shot.set):
        if s.collide:
            v, f, _ = set_mesh_arrays(loaded, i)
            out.append((s.name, v, drop_degenerate(v, f).astype(np.uint32)))
    return out


def closed_surface(faces: np.ndarray) -> bool:
    """Every edge of the triangles ``faces`` (F, 3) is shared by exactly two of them (a closed surface)."""
    f = np.asarray(faces, np.int64)
    if not len(f):
        return False
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool(np.all(counts == 2))


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """The volume a closed triangle mesh encloses, m^3 (divergence theorem): positive when its faces
    wind counter-clockwise seen from outside (normals out), negative when they point inwards."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)


def inward_mesh_warnings(loaded) -> list[str]:
    """One located line for each closed set mesh or asset bark whose faces point inwards (negative
    signed volume): it renders (both sides are shaded) but its normals are backwards for any
    one-sided renderer and for the USD cache, so the file wants its winding reversed."""
    out = []
    meshes = [(("set", i, "file"), *set_mesh_arrays(loaded, i)[:2]) for i in range(len(loaded.shot.set))]
    by_name = {f"{e.name}_bark": j for j, e in enumerate(loaded.shot.emitters)}
    meshes += [(("emitters", by_name[name], "from_mesh", "file"), v, f) for name, v, f, _ in bark_meshes(loaded)]
    for key, v, f in meshes:
        if closed_surface(f):
            vol = signed_volume(v, f)
            if vol < 0.0:
                out.append(str(located_error(loaded, key, f"closed mesh wound inwards (signed volume {vol:.3g} m^3, "
                                             "faces point inside): reverse its winding")))
    return out
