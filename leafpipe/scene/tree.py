"""Procedural trees: a trunk and branches as tapered cylinders, with leaf cards at the twig tips.

A small recursive branching model (an L-system with stochastic angles): the trunk rises to
``trunk_height``; ``children`` branches leave each branch from its upper part, each turned by
``spread_deg`` from its parent around a golden-angle azimuth (plus jitter), ``length_ratio`` and
``radius_ratio`` times the parent, pulled towards the light by ``tropism`` (towards +Y); after
``depth`` generations the twig tips carry ``leaves_per_tip`` leaf cards each. Every random draw comes,
in a fixed order, from one ``numpy.random.Generator(PCG64(seed))``: the same species and seed give
the same tree, vertex for vertex.

The result is plain data, :class:`TreeMesh`: float32 vertices (metres, Y up, the tree stands at
the origin), bark triangles and leaf-card quads (corner order stem-left, stem-right, tip-right,
tip-left, so a card's first edge is its stem end). :func:`write_tree` writes it as PLY or OBJ
through meshio (bark as ``triangle`` cells, cards as ``quad`` cells), the form
``emitters[].from_mesh`` reads back.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_GOLDEN = math.pi * (3.0 - math.sqrt(5.0))


@dataclass(frozen=True)
class TreeSpecies:
    """Shape parameters of one species' tree (lengths in metres)."""

    trunk_height: float
    trunk_radius: float
    depth: int
    children: int
    spread_deg: float
    length_ratio: float
    radius_ratio: float
    tropism: float
    leaves_per_tip: int
    leaf_size: tuple[float, float]       # card width, length


TREES = {
    "maple": TreeSpecies(2.6, 0.16, 5, 3, 40.0, 0.70, 0.62, 0.20, 20, (0.10, 0.10)),
    "oak": TreeSpecies(2.2, 0.20, 5, 3, 55.0, 0.74, 0.60, 0.08, 20, (0.07, 0.11)),
    "birch": TreeSpecies(3.6, 0.10, 6, 2, 28.0, 0.74, 0.66, 0.40, 24, (0.05, 0.07)),
}


# The most leaf cards a tree may have: twigs (children ^ depth) x leaves_per_tip. Growing takes
# about 140 us a card here (48 600 cards in 7.7 s, 146 k in 20 s), so 2e5 cards are about 30 s;
# depth 8 with 1000 leaves a tip would be 6.6 M cards, a quarter of an hour.
MAX_CARDS = 200_000


def card_count(species: str, depth: int | None = None, leaves_per_tip: int | None = None) -> int:
    """Leaf cards of :func:`grow_tree` with these arguments: one ``leaves_per_tip`` per twig, and
    ``children ** depth`` twigs."""
    sp = TREES[species]
    d = sp.depth if depth is None else int(depth)
    return sp.children ** d * (sp.leaves_per_tip if leaves_per_tip is None else int(leaves_per_tip))


@dataclass
class TreeMesh:
    """A tree as arrays: ``vertices`` (V, 3) float32, ``bark`` (T, 3) and ``cards`` (C, 4) int32."""

    vertices: np.ndarray
    bark: np.ndarray
    cards: np.ndarray


@dataclass(frozen=True)
class _Branch:
    base: np.ndarray
    direction: np.ndarray
    length: float
    radius: float
    generation: int


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _frame(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``d`` and to each other."""
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    u = _unit(np.cross(d, a))
    return u, np.cross(d, u)


def _children(b: _Branch, sp: TreeSpecies, rng: np.random.Generator) -> list[_Branch]:
    """The branches that leave ``b`` from its upper half, turned away around golden-angle azimuths."""
    u, w = _frame(b.direction)
    out = []
    az0 = rng.uniform(0.0, 2.0 * math.pi)
    for k in range(sp.children):
        az = az0 + k * _GOLDEN * 2.0 + rng.normal(0.0, 0.3)
        tilt = math.radians(sp.spread_deg * rng.uniform(0.75, 1.25))
        side = math.cos(az) * u + math.sin(az) * w
        d = _unit(math.cos(tilt) * b.direction + math.sin(tilt) * side + sp.tropism * np.array([0.0, 1.0, 0.0]))
        at = rng.uniform(0.55, 1.0) if b.generation else rng.uniform(0.6, 1.0)
        out.append(_Branch(b.base + at * b.length * b.direction, d, b.length * sp.length_ratio * rng.uniform(0.85, 1.15),
                           b.radius * sp.radius_ratio, b.generation + 1))
    return out


def _cylinder(b: _Branch, sp: TreeSpecies, segments: int, v0: int) -> tuple[np.ndarray, np.ndarray]:
    """A tapered open cylinder along ``b``: ring vertices (2S, 3) and triangles (2S, 3) offset by ``v0``."""
    u, w = _frame(b.direction)
    a = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.cos(a)[:, None] * u + np.sin(a)[:, None] * w
    top = b.base + b.length * b.direction
    verts = np.concatenate([b.base + b.radius * ring, top + b.radius * sp.radius_ratio * ring])
    i = np.arange(segments)
    j = (i + 1) % segments
    tris = np.concatenate([np.stack([i, i + segments, j], 1), np.stack([j, i + segments, j + segments], 1)]) + v0
    return verts, tris


def _cards(twig: _Branch, sp: TreeSpecies, rng: np.random.Generator) -> np.ndarray:
    """``leaves_per_tip`` leaf cards (C, 4, 3) along the outer half of a twig and round its tip,
    stems on the twig, blades outwards."""
    quads = []
    out_dir = twig.direction
    for _ in range(sp.leaves_per_tip):
        along = twig.base + twig.length * rng.uniform(0.5, 1.05) * twig.direction
        stem = along + rng.normal(0.0, 0.5 * sp.leaf_size[1], 3)
        blade = _unit(out_dir + rng.normal(0.0, 0.6, 3))
        side = _unit(np.cross(blade, rng.normal(0.0, 1.0, 3)))
        scale = rng.uniform(0.85, 1.15)
        half_w, length = 0.5 * sp.leaf_size[0] * scale, sp.leaf_size[1] * scale
        quads.append([stem - half_w * side, stem + half_w * side,
                      stem + half_w * side + length * blade, stem - half_w * side + length * blade])
    return np.asarray(quads)


def grow_tree(species: str, seed: int, *, depth: int | None = None, leaves_per_tip: int | None = None) -> TreeMesh:
    """The tree of ``species`` (:data:`TREES`) grown from ``seed``; ``depth`` (branch generations)
    and ``leaves_per_tip`` replace the species' own when given."""
    sp = TREES[species]
    sp = dataclasses.replace(sp, depth=sp.depth if depth is None else int(depth),
                             leaves_per_tip=sp.leaves_per_tip if leaves_per_tip is None else int(leaves_per_tip))
    rng = np.random.Generator(np.random.PCG64(int(seed)))
    trunk = _Branch(np.zeros(3), np.array([0.0, 1.0, 0.0]), sp.trunk_height, sp.trunk_radius, 0)
    verts, tris, cards = [], [], []
    n_verts = 0
    todo = [trunk]
    while todo:
        b = todo.pop(0)                                   # breadth first: a fixed order of draws
        v, t = _cylinder(b, sp, max(4, 10 - 2 * b.generation), n_verts)
        verts.append(v)
        tris.append(t)
        n_verts += len(v)
        if b.generation < sp.depth:
            todo.extend(_children(b, sp, rng))
        else:
            cards.append(_cards(b, sp, rng))
    card_verts = np.concatenate(cards).reshape(-1, 3)
    card_idx = (n_verts + np.arange(len(card_verts))).reshape(-1, 4)
    return TreeMesh(np.concatenate([*verts, card_verts]).astype(np.float32),
                    np.concatenate(tris).astype(np.int32), card_idx.astype(np.int32))


def write_tree(tree: TreeMesh, path: str | Path) -> Path:
    """Write ``tree`` as PLY (binary) or OBJ by the suffix, atomically, through meshio."""
    import meshio

    from leafpipe.atomic import atomic_output
    from leafpipe.errors import InputError

    path = Path(path)
    fmt = {".ply": "ply", ".obj": "obj"}.get(path.suffix.lower())
    if fmt is None:
        raise InputError(f"-o: unknown tree format {path.suffix!r} (expected one of: .ply, .obj)")
    mesh = meshio.Mesh(tree.vertices, [("triangle", tree.bark), ("quad", tree.cards)])
    with atomic_output(path) as tmp:
        meshio.write(tmp, mesh, file_format=fmt, **({"binary": True} if fmt == "ply" else {}))
        _drop_timestamp(Path(tmp))
    return path


def _drop_timestamp(path: Path) -> None:
    """meshio stamps the time into its header comment ("Created by meshio vX, <date>"); without it
    the same tree writes the same bytes (assets are hashed into the shot's config hash)."""
    data = path.read_bytes()
    head, sep, rest = data.partition(b"\n")
    if sep and head.startswith(b"# ") and b"Created by meshio" in head:                 # OBJ
        path.write_bytes(b"# Created by leafpipe asset tree (meshio)\n" + rest)
        return
    start = data.find(b"comment Created by meshio")                                   # PLY header
    if 0 <= start < data.find(b"end_header"):
        end = data.index(b"\n", start)
        path.write_bytes(data[:start] + b"comment Created by leafpipe asset tree (meshio)" + data[end:])
