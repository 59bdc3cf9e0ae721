"""The ground as geometry: a mesh (``ground.mesh``) or a height field (``ground.heightmap``) that
the render, the USD cache and the colliders share (plain numpy; the flat plane at
``ground.height`` stays the default and is not a mesh here: :func:`terrain_mesh` is None).

**Height field.** A ``W x H`` image (16-bit or 8-bit greyscale PNG, value / 65535 or / 255; or an
EXR, channel ``Y``, else ``R``, else the first in the file, value as it is) is a regular grid of
``W x H`` vertices covering the ``size_m`` square centred at the origin: pixel (row ``r``, column
``c``) is the vertex

    x = -size_m / 2 + c size_m / (W - 1),   z = -size_m / 2 + r size_m / (H - 1),
    y = ground.height + value(r, c) height_m,

so the image's top row lies at ``z = -size_m / 2`` (a map seen from above with -Z up and +X to
the right) and a non-square image is stretched over the square. Each cell is two triangles
``(k, k + W, k + 1)``, ``(k + 1, k + W, k + W + 1)`` (``k = r W + c``), wound counter-clockwise
seen from above, so their normals point up. Between 2 x 2 and :data:`MAX_HEIGHTMAP_SIDE` pixels a
side; every value finite.

**Mesh.** Every face of a PLY/OBJ file or one USD ``Mesh`` prim (``prim``), read by
:func:`leafpipe.scene.asset.read_mesh`, placed by its ``scale``, ``rotate_deg`` and ``translate``
(as ``set[]`` pieces) and raised by ``ground.height``. It may be open (leaves collide with
surfaces, not volumes: a terrain is a sheet). Triangles of area below :data:`DEGENERATE_AREA_M2`
are dropped from the collider (their normal is undefined) and rendered as they are (they cover
nothing); a mesh with no other triangle is refused.

**The analytic plane.** The simulation's flat-plane landing must never lie above the terrain:
it uses :func:`ground_floor`, the terrain's lowest vertex height (``ground.height`` without a
terrain; at or above it for a height field of non-negative values), and the terrain's collider
(:func:`ground_collider`) catches the leaves above it.

Normals: :func:`vertex_normals` (area-weighted face normals, normalised) give the terrain smooth
shading in the render and the cache's ``normals``.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

MAX_HEIGHTMAP_SIDE = 4096          # pixels a side: 16.8M vertices, ~2 GB rendered (config.resources)
DEGENERATE_AREA_M2 = 1e-12         # triangles smaller than (1 um)^2 / 2 have no usable normal
HEIGHTMAP_SUFFIXES = (".png", ".exr")


class TerrainError(ValueError):
    """A terrain file that cannot be used; ``key`` is the field at fault under ``ground``
    (``('heightmap', 'file')``, ``('mesh', 'prim')``, ...)."""

    def __init__(self, message: str, key: tuple):
        super().__init__(message)
        self.key = key


# ----------------------------------------------------------------------------- height field
def read_heightmap(path: str | Path) -> np.ndarray:
    """A height map's values ``(H, W)`` float64: PNG grey / 65535 (16-bit) or / 255 (8-bit), EXR
    channel Y, R or the first, as stored. Row 0 is the image's top row.

    Raises:
        TerrainError: missing, unreadable, not greyscale, fewer than 2 or more than
            :data:`MAX_HEIGHTMAP_SIDE` pixels a side, or a value that is not finite.
    """
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        raise _bad(f"height map {str(path)!r} not found") from None
    if not path.is_file():
        raise _bad(f"height map {str(path)!r} is not a file")
    return _heightmap_cached(str(path.resolve()), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4)
def _heightmap_cached(path: str, _mtime: int, _size: int) -> np.ndarray:
    p = Path(path)
    if p.suffix.lower() not in HEIGHTMAP_SUFFIXES:
        raise _bad(f"unsupported height map {p.name!r}: expected a .png or .exr file")
    h = _read_png(p) if p.suffix.lower() == ".png" else _read_exr(p)
    bad = np.argwhere(~np.isfinite(h))
    if len(bad):
        r, c = (int(x) for x in bad[0])
        raise _bad(f"height map {p.name!r}: pixel (row {r}, column {c}) is {h[r, c]} ({len(bad)} "
                   "non-finite values)")
    h.setflags(write=False)
    return h


def _bad(message: str) -> TerrainError:
    return TerrainError(message, ("heightmap", "file"))


def _check_size(name: str, w: int, h: int) -> None:
    if min(w, h) < 2 or max(w, h) > MAX_HEIGHTMAP_SIDE:
        raise _bad(f"height map {name!r} is {w} x {h} pixels: expected 2 to {MAX_HEIGHTMAP_SIDE} a side")


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as im:
            _check_size(path.name, *im.size)        # from the header, before decoding
            mode = im.mode
            if mode not in ("L", "I;16", "I;16B", "I"):
                raise _bad(f"height map {path.name!r} has PNG mode {mode}: expected 16-bit or 8-bit greyscale")
            im.load()
            a = np.asarray(im).astype(np.float64)
    except TerrainError:
        raise
    except Exception as e:  # noqa: BLE001 - Pillow raises OSError / ValueError / SyntaxError
        raise _bad(f"cannot read height map {path.name!r}: {_first_line(e)}") from None
    return a / (255.0 if mode == "L" else 65535.0)


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    try:
        f = OpenEXR.File(str(path), header_only=True)
        (x0, y0), (x1, y1) = f.header()["dataWindow"]
        _check_size(path.name, int(x1) - int(x0) + 1, int(y1) - int(y0) + 1)
        chans = OpenEXR.File(str(path), separate_channels=True).channels()
    except TerrainError:
        raise
    except Exception as e:  # noqa: BLE001 - OpenEXR raises RuntimeError / OSError
        raise _bad(f"cannot read height map {path.name!r}: {_first_line(e)}") from None
    name = next((c for c in ("Y", "R") if c in chans), sorted(chans)[0] if chans else None)
    if name is None:
        raise _bad(f"height map {path.name!r} has no channels")
    return np.asarray(chans[name].pixels, np.float64).reshape(int(y1) - int(y0) + 1, int(x1) - int(x0) + 1)


def heightmap_grid(values: np.ndarray, size_m: float, height_m: float,
                   base_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The triangle grid of a height field (module docstring): ``(vertices (H W, 3) float32,
    triangles (2 (H-1) (W-1), 3) uint32)``."""
    values = np.asarray(values, np.float64)
    rows, cols = values.shape
    verts = np.empty((rows, cols, 3), np.float32)       # row r is z[r], column c is x[c]
    verts[..., 0] = (-0.5 * size_m + size_m * np.arange(cols) / (cols - 1))[None, :]
    verts[..., 1] = base_m + height_m * values
    verts[..., 2] = (-0.5 * size_m + size_m * np.arange(rows) / (rows - 1))[:, None]
    k = (np.arange(rows - 1, dtype=np.uint32)[:, None] * cols + np.arange(cols - 1, dtype=np.uint32)[None]).reshape(-1)
    faces = np.empty((2, len(k), 3), np.uint32)
    faces[0, :, 0], faces[0, :, 1], faces[0, :, 2] = k, k + cols, k + 1
    faces[1, :, 0], faces[1, :, 1], faces[1, :, 2] = k + 1, k + cols, k + cols + 1
    return verts.reshape(-1, 3), faces.reshape(-1, 3)


@functools.lru_cache(maxsize=2)
def _grid_cached(path: str, mtime: int, size: int, size_m: float, height_m: float, base_m: float):
    v, f = heightmap_grid(_heightmap_cached(path, mtime, size), size_m, height_m, base_m)
    for a in (v, f):
        a.setflags(write=False)
    return v, f


# ----------------------------------------------------------------------------- geometry
CHUNK_FACES = 1 << 20               # faces per step of the normal and area sums (bounds their memory)


def _face_cross(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3) float64 cross products of the triangles' edges (twice the area, along the normal)."""
    a = v[f[:, 0]].astype(np.float64)
    return np.cross(v[f[:, 1]] - a, v[f[:, 2]] - a)


def _chunks(faces: np.ndarray):
    f = np.asarray(faces).reshape(-1, 3)
    for k in range(0, len(f), CHUNK_FACES):
        yield f[k:k + CHUNK_FACES].astype(np.int64)


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Areas (F,) float64 of the triangles."""
    v = np.asarray(vertices)
    parts = [0.5 * np.linalg.norm(_face_cross(v, f), axis=1) for f in _chunks(faces)]
    return np.concatenate(parts) if parts else np.zeros(0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smooth normals (V, 3) float32: each vertex's area-weighted sum of its faces' normals,
    normalised (+Y where a vertex has no face of positive area)."""
    v = np.asarray(vertices)
    acc = np.zeros((len(v), 3))
    for f in _chunks(faces):
        n = _face_cross(v, f)
        for k in range(3):
            acc[:, k] += np.bincount(f.reshape(-1), np.repeat(n[:, k], 3), minlength=len(v))
    length = np.linalg.norm(acc, axis=1)
    ok = length > 0
    acc[ok] /= length[ok, None]
    acc[~ok] = (0.0, 1.0, 0.0)
    return acc.astype(np.float32)


def drop_degenerate(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The triangles of area at least :data:`DEGENERATE_AREA_M2` (the colliders' rule)."""
    faces = np.asarray(faces)
    return faces[triangle_areas(vertices, faces) >= DEGENERATE_AREA_M2]


# ----------------------------------------------------------------------------- the shot
def terrain_mesh(shot, base_dir) -> tuple[np.ndarray, np.ndarray] | None:
    """The shot's terrain as ``(vertices (V, 3) float32, triangles (F, 3) uint32)`` in world
    space, or None for the flat plane (neither ``ground.mesh`` nor ``ground.heightmap``).

    Raises:
        TerrainError: a file is missing, unreadable or unusable (module docstring).
    """
    g = shot.ground
    if getattr(g, "heightmap", None) is not None:
        hm = g.heightmap
        path = _resolve(hm.file, base_dir)
        read_heightmap(path)                               # checked (and cached) first
        st = path.stat()
        return _grid_cached(str(path.resolve()), st.st_mtime_ns, st.st_size, float(hm.size_m),
                            float(hm.height_m), float(g.height))
    if getattr(g, "mesh", None) is not None:
        from leafpipe.scene.asset import AssetReadError, read_mesh

        m = g.mesh
        try:
            v, f = read_mesh(_resolve(m.file, base_dir), m.prim, m.scale, m.rotate_deg,
                             np.add(m.translate, (0.0, g.height, 0.0)))
        except AssetReadError as e:
            raise TerrainError(str(e), ("mesh", e.key)) from None
        if not len(drop_degenerate(v, f)):
            raise TerrainError(f"mesh {Path(m.file).name!r} has no face of positive area "
                               f"({len(f)} faces)", ("mesh", "file"))
        return v.astype(np.float32), f.astype(np.uint32)
    return None


def ground_floor(shot, base_dir) -> float:
    """The height of the simulation's flat-plane landing: the terrain's lowest vertex, or
    ``ground.height`` without a terrain (module docstring)."""
    return floor_of(shot, terrain_mesh(shot, base_dir))


def floor_of(shot, terrain) -> float:
    """:func:`ground_floor` of a terrain already read (:func:`terrain_mesh`'s result, or None)."""
    return float(shot.ground.height) if terrain is None else float(terrain[0][:, 1].min())


def ground_collider(shot, base_dir) -> tuple[str, np.ndarray, np.ndarray] | None:
    """The terrain as a resting collider: ``('ground', vertices (V, 3) float32, triangles (F, 3)
    uint32)`` without degenerate triangles (leaves settle on it), or None for the flat plane (the
    simulation's analytic plane is the ground then)."""
    t = terrain_mesh(shot, base_dir)
    if t is None:
        return None
    v, f = t
    return "ground", v, drop_degenerate(v, f).astype(np.uint32)


def terrain_vertex_count(shot, base_dir) -> int:
    """Vertices of the shot's height field, from its header alone (0 for a mesh or the flat
    plane, or an unreadable file: the checks report it). For the memory estimate."""
    hm = getattr(shot.ground, "heightmap", None)
    if hm is None:
        return 0
    path = _resolve(hm.file, base_dir)
    try:
        if path.suffix.lower() == ".exr":
            import OpenEXR

            (x0, y0), (x1, y1) = OpenEXR.File(str(path), header_only=True).header()["dataWindow"]
            return (int(x1) - int(x0) + 1) * (int(y1) - int(y0) + 1)
        from PIL import Image

        with Image.open(path) as im:
            return int(im.size[0]) * int(im.size[1])
    except Exception:  # noqa: BLE001 - unreadable files are reported by the terrain checks
        return 0


def shot_terrain(loaded) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`terrain_mesh` of a loaded shot, its errors located
    (``FILE:LINE: ground.heightmap.file: message``, an :class:`~leafpipe.errors.AssetError`)."""
    from leafpipe.errors import located_error

    try:
        return terrain_mesh(loaded.shot, loaded.base_dir)
    except TerrainError as e:
        raise located_error(loaded, ("ground", *e.key), str(e)) from None


def _resolve(file: str, base_dir) -> Path:
    p = Path(file)
    return p if p.is_absolute() else Path(base_dir if base_dir is not None else Path.cwd()) / p


def _first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return text[-1].strip() if text else type(e).__name__
