"""Set geometry the render, the USD cache and the colliders share: procedural trunks under emitters
and the shot's set meshes (PLY/OBJ loaded through Mitsuba's readers, USD Mesh prims through
:func:`leafpipe.scene.asset.read_mesh`, so all see the same vertices).

A set piece is refused (a located error) when its file is missing or unreadable, when a vertex
coordinate is not finite, or when none of its triangles has an area of at least
:data:`leafpipe.scene.terrain.DEGENERATE_AREA_M2`; smaller (degenerate) triangles are rendered and
cached as they are (they cover nothing) and left out of its collider
(:func:`colliding_set_pieces`). Open meshes are fine: leaves collide with surfaces."""

from __future__ import annotations

import numpy as np

from leafpipe.errors import AssetError

#: Albedo of the procedural trunks (sRGB), in the render and the USD cache.
BARK_SRGB = "#4a3b2e"


def located_error(loaded, key_path: tuple, message: str) -> AssetError:
    file = str(loaded.path) if loaded.path else "<shot>"
    line = loaded.line_of(*key_path)
    where = f"{file}:{line}" if line is not None else file
    key = ""
    for p in key_path:
        key += f"[{p}]" if isinstance(p, int) else (f".{p}" if key else str(p))
    return AssetError(f"{where}: {key}: {message}")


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
    from leafpipe.scene.asset import AssetReadError, emitter_asset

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


def first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return text[-1].strip() if text else type(e).__name__


def set_shape(loaded, i: int, bsdf: dict | None = None):
    """The Mitsuba shape of set piece ``i`` and its linear albedo, checked (module docstring)."""
    import mitsuba as mi

    s = loaded.shot.set[i]
    path = loaded.resolve(s.file)
    if not path.is_file():
        raise located_error(loaded, ("set", i, "file"), f"mesh file {str(path)!r} not found")
    bsdf = bsdf or diffuse_bsdf(linear_rec709(s.colour))
    if path.suffix.lower() not in (".ply", ".obj"):
        v, f = usd_set_arrays(loaded, i)
        shape = mesh_shape(f"set_{s.name}", v, f, bsdf)
    else:
        d = {"type": path.suffix.lower()[1:], "filename": str(path), "to_world": set_to_world(s), "bsdf": bsdf}
        try:
            shape = mi.load_dict(d)
        except Exception as e:  # noqa: BLE001
            raise located_error(loaded, ("set", i, "file"), f"cannot read mesh {str(path)!r}: {first_line(e)}") from None
        v = np.asarray(shape.vertex_positions_buffer(), dtype=np.float32).reshape(-1, 3)
        f = np.asarray(shape.faces_buffer(), dtype=np.int64).reshape(-1, 3)
    check_surface(loaded, ("set", i, "file"), path, v, f)
    return shape, linear_rec709(s.colour)


def usd_set_arrays(loaded, i: int) -> tuple[np.ndarray, np.ndarray]:
    """World-space (vertices (V, 3) float32, triangles (F, 3) uint32) of a USD set piece's Mesh prim."""
    from leafpipe.scene.asset import AssetReadError, read_mesh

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


def mesh_shape(name: str, vertices: np.ndarray, faces: np.ndarray, bsdf: dict, normals: np.ndarray | None = None):
    """A Mitsuba mesh of world-space triangles (face normals, or the given vertex ``normals``)."""
    import mitsuba as mi

    m = mi.Mesh(name, vertex_count=len(vertices), face_count=len(faces), has_vertex_normals=normals is not None)
    p = mi.traverse(m)
    p["vertex_positions"] = mi.Float(np.ascontiguousarray(vertices, np.float32).reshape(-1))
    p["faces"] = mi.UInt32(np.ascontiguousarray(faces, np.uint32).reshape(-1))
    if normals is not None:
        p["vertex_normals"] = mi.Float(np.ascontiguousarray(normals, np.float32).reshape(-1))
    p.update()
    m.set_bsdf(mi.load_dict(bsdf))
    return m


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


def set_to_world(s):
    """A set piece's ``to_world``: scale, then rotate (``rotate_deg``: about world X, then Y, then
    Z, i.e. ``R = Rz @ Ry @ Rx``), then translate: :func:`leafpipe.scene.asset.placement`, the
    matrix the from_mesh assets are placed with, as a Mitsuba transform."""
    import mitsuba as mi

    from leafpipe.scene.asset import placement

    m = placement(float(s.scale), getattr(s, "rotate_deg", (0.0, 0.0, 0.0)), s.translate)
    return mi.ScalarTransform4f(m.tolist())


def diffuse_bsdf(rgb) -> dict:
    """Mitsuba's ``diffuse`` BSDF dict of a linear Rec.709 colour."""
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(rgb)}}


def linear_rec709(colour) -> list[float]:
    """A config colour as linear Rec.709 floats (the scene's working space)."""
    from leafpipe.colour import parse_colour

    return [float(x) for x in parse_colour(colour, "rec709")]


def set_mesh_arrays(loaded, i: int) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """World-space (vertices (V, 3) float32, triangles (F, 3) int32, linear colour) of set mesh ``i``."""
    shape, colour = set_shape(loaded, i)
    v = np.asarray(shape.vertex_positions_buffer(), dtype=np.float32).reshape(-1, 3)
    f = np.asarray(shape.faces_buffer(), dtype=np.int32).reshape(-1, 3)
    return v, f, colour
