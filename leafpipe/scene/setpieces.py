"""Set geometry the render and the USD cache share: procedural trunks under emitters and the shot's
PLY/OBJ set meshes (loaded through Mitsuba's readers, so both see the same vertices)."""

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


def trunks(shot) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """The procedural trunks under emitters with ``trunk: true``: ``(name, vertices, faces)``.

    Shared by the render and the USD cache, so both show the same set."""
    out = []
    for e in shot.emitters:
        if e.from_mesh is not None:          # the asset's own bark instead (bark_meshes)
            continue
        top = np.array(e.center, np.float64)
        height = top[1] - shot.ground.height
        if not e.trunk or height <= 0.05:
            continue
        r0 = float(np.clip(0.035 * height + 0.04 * min(e.radii[0], e.radii[2]), 0.06, 0.5))
        verts, faces = trunk_mesh_arrays([top[0], shot.ground.height, top[2]], top, r0, 0.45 * r0)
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
    import mitsuba as mi

    s = loaded.shot.set[i]
    path = loaded.resolve(s.file)
    if not path.is_file():
        raise located_error(loaded, ("set", i, "file"), f"mesh file {str(path)!r} not found")
    kind = "ply" if path.suffix.lower() == ".ply" else "obj"
    d = {"type": kind, "filename": str(path), "to_world": set_to_world(s),
         "bsdf": bsdf or diffuse_bsdf(linear_rec709(s.colour))}
    try:
        shape = mi.load_dict(d)
    except Exception as e:  # noqa: BLE001
        raise located_error(loaded, ("set", i, "file"), f"cannot read mesh {str(path)!r}: {first_line(e)}") from None
    _refuse_far(loaded, i, np.asarray(shape.vertex_positions_buffer()).reshape(-1, 3))
    return shape, linear_rec709(s.colour)


def _refuse_far(loaded, i: int, verts: np.ndarray) -> None:
    """A set piece placed beyond :data:`leafpipe.scene.asset.MAX_COORD_M` (Mitsuba refuses a
    non-finite vertex itself), located at its scale or translate."""
    from leafpipe.scene.asset import MAX_COORD_M, placement_key

    with np.errstate(invalid="ignore"):
        bad = np.flatnonzero(~(np.abs(verts) <= MAX_COORD_M).all(axis=1))
    if len(bad):
        s = loaded.shot.set[i]
        key = placement_key(float(np.abs(verts - np.asarray(s.translate)).max()), float(s.scale))
        value = ", ".join(f"{float(x):g}" for x in verts[bad[0]])
        raise located_error(loaded, ("set", i, key), f"{s.file}: a vertex lies beyond {MAX_COORD_M:.0e} m once "
                            f"placed (scale {s.scale:g}, translate {list(s.translate)}): ({value})")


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
