"""The set geometry leaves collide with, as plain data (numpy, no Mitsuba): :class:`Colliders`.

Every ``set[]`` piece with ``collide: true`` (the default) and a terrain ground (``ground.mesh`` or
``ground.heightmap``: leaves may come to rest on them), the bark of the ``from_mesh`` trees and the
procedural trunks (leaves brush past them but never come to rest there) are world-space triangle
meshes (:class:`ColliderMesh`), read by the same functions the render and the USD cache use
(:mod:`.setpieces`, :mod:`.terrain`), so the leaves collide with what both show. The simulation
(:mod:`leafpipe.sim.collide`) merges them into one mesh and traces it with Mitsuba.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True, eq=False)
class ColliderMesh:
    """One collider: world-space triangles.

    Attributes:
        name: the object's name (``set`` piece name, ``<emitter>_bark``, ``<emitter>_trunk``).
        vertices: (V, 3) float32, metres, world space.
        faces: (F, 3) uint32 vertex indices.
        rest: True: a leaf landing on a part flatter than ``collision.rest_slope_deg`` comes to rest
            on it (set pieces); False: deflect only, leaves brush past and never rest (bark, trunks).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    rest: bool

    @property
    def triangle_count(self) -> int:
        return int(len(self.faces))


@dataclass(frozen=True, eq=False)
class Colliders:
    """Every collider of a shot (:func:`shot_colliders`); empty ``meshes``: nothing to collide with."""

    meshes: tuple[ColliderMesh, ...] = ()

    @property
    def triangle_count(self) -> int:
        return sum(m.triangle_count for m in self.meshes)

    def __bool__(self) -> bool:
        return self.triangle_count > 0

    def merged(self) -> tuple[np.ndarray, np.ndarray, int]:
        """(vertices (V, 3) float32, faces (F, 3) uint32, R): every mesh in one, the rest meshes'
        triangles first (faces ``[0, R)`` are rest surfaces, ``[R, F)`` deflect only)."""
        order = [m for m in self.meshes if m.rest] + [m for m in self.meshes if not m.rest]
        verts, faces, base = [], [], 0
        for m in order:
            verts.append(np.asarray(m.vertices, np.float32).reshape(-1, 3))
            faces.append(np.asarray(m.faces, np.int64).reshape(-1, 3) + base)
            base += len(verts[-1])
        if not verts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32), 0
        rest = sum(m.triangle_count for m in self.meshes if m.rest)
        return np.concatenate(verts), np.concatenate(faces).astype(np.uint32), rest


class _ShotOnly:
    """What :mod:`.setpieces` reads of a loaded shot, for a bare shot: paths relative to
    ``base_dir``, no file or line to locate errors at."""

    path = None

    def __init__(self, shot, base_dir):
        self.shot = shot
        self.base_dir = Path(base_dir) if base_dir is not None else Path.cwd()

    def line_of(self, *key):
        return None

    def resolve(self, rel: str) -> Path:
        p = Path(rel)
        return p if p.is_absolute() else self.base_dir / p


def shot_colliders(loaded_or_shot, base_dir=None) -> Colliders:
    """The colliders of a shot: the ``set[]`` pieces with ``collide: true`` and a terrain ground
    (rest surfaces, without degenerate triangles), the bark of the ``from_mesh`` emitters and the
    procedural trunks, standing on the ground's lowest point (deflect only).

    Args:
        loaded_or_shot: a :class:`leafpipe.config.LoadedShot` (errors name its file and line) or a
            validated :class:`leafpipe.config.Shot`.
        base_dir: the directory relative paths are resolved against, for a bare shot (default: the
            current directory); a loaded shot uses its own.

    Raises:
        AssetError: a set mesh or tree asset is missing or unreadable (located, as the render's).
        TerrainError: the terrain's file is missing, unreadable or unusable.
    """
    from leafpipe.scene.setpieces import bark_meshes, colliding_set_pieces, trunks
    from leafpipe.scene.terrain import ground_collider, ground_floor

    loaded = loaded_or_shot if hasattr(loaded_or_shot, "shot") else _ShotOnly(loaded_or_shot, base_dir)
    shot = loaded.shot
    out = [ColliderMesh(name, v, f, rest=True) for name, v, f in colliding_set_pieces(loaded)]
    ground = ground_collider(shot, loaded.base_dir)
    if ground is not None:
        out.append(ColliderMesh(ground[0], ground[1], ground[2], rest=True))
    for name, v, f, _ in bark_meshes(loaded):
        out.append(ColliderMesh(name, v, f, rest=False))
    for name, v, f in trunks(shot, ground_floor(shot, loaded.base_dir)):
        out.append(ColliderMesh(name, v, f, rest=False))
    return Colliders(meshes=tuple(m for m in out if m.triangle_count))
