"""Procedural trees: a trunk and branches as curved, tapered closed tubes, with leaf cards at the twig tips.

A small recursive branching model (an L-system with stochastic angles): the trunk rises to
``trunk_height``; ``children`` limbs leave each limb from its upper part, each turned by
``spread_deg`` from its parent around a golden-angle azimuth (plus jitter), ``length_ratio`` and
``radius_ratio`` times the parent, pulled towards the light by ``tropism`` (towards +Y); the first
child is a leader that continues its parent (turned less), so no limb ends in a flat cut. Each limb
is a chain of rings along a curve (it leaves along its parent's direction blended with its own,
then bends by about ``bend_deg``), tapering to ``radius_ratio`` of its base radius and flared by
``flare`` where it forks, so forks blend instead of meeting at a shoulder; every limb is a closed
tube (base cap, rounded tip) wound outwards: positive signed volume, normals out, so a one-sided
material shades its outside. After ``depth`` generations the twig tips carry ``leaves_per_tip``
leaf cards each. Every random draw comes, in a fixed order, from one
``numpy.random.Generator(PCG64(seed))``: the same species and seed give the same tree, vertex for
vertex (and the same file, byte for byte).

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
_UP = np.array([0.0, 1.0, 0.0])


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
    bend_deg: float = 25.0               # how far a limb's own curve turns it, end to end
    flare: float = 0.6                   # extra radius of a limb where it leaves its parent (fraction)


TREES = {
    "maple": TreeSpecies(2.6, 0.16, 5, 3, 40.0, 0.70, 0.62, 0.20, 20, (0.13, 0.13)),
    "oak": TreeSpecies(2.2, 0.20, 5, 3, 55.0, 0.74, 0.60, 0.08, 20, (0.09, 0.14)),
    "birch": TreeSpecies(3.6, 0.10, 6, 2, 28.0, 0.74, 0.66, 0.40, 24, (0.065, 0.09)),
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
    """One limb: its centre line ``points`` (R, 3) with unit ``tangents`` and ``radii`` (R,) at its rings."""

    points: np.ndarray
    tangents: np.ndarray
    radii: np.ndarray
    length: float
    generation: int

    @property
    def base(self) -> np.ndarray:
        return self.points[0]

    @property
    def direction(self) -> np.ndarray:
        return self.tangents[-1]

    @property
    def radius(self) -> float:
        return float(self.radii[0])

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(point, unit tangent, radius) at the fraction ``s`` of the limb's length."""
        x = s * (len(self.points) - 1)
        k = min(int(x), len(self.points) - 2)
        f = x - k
        p = (1 - f) * self.points[k] + f * self.points[k + 1]
        return p, _unit((1 - f) * self.tangents[k] + f * self.tangents[k + 1]), \
            float((1 - f) * self.radii[k] + f * self.radii[k + 1])


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _frame(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``d`` and to each other."""
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    u = _unit(np.cross(d, a))
    return u, np.cross(d, u)


def _rings(generation: int) -> int:
    """Rings along a limb: more on the trunk, whose curve the camera sees."""
    return max(2, 8 - 2 * generation)


def _limb(base, start_dir, target_dir, length: float, r0: float, generation: int, sp: TreeSpecies,
          rng: np.random.Generator) -> _Branch:
    """A curved, tapered limb from ``base``: it leaves along ``start_dir`` (its parent's direction
    blended with its own, so a fork grows out of the parent instead of standing on it), turns to
    ``target_dir`` over its first third, and bends by about ``bend_deg`` round a random axis, pulled
    up by ``tropism``; its radius tapers from ``r0`` to ``r0 * radius_ratio``, flared near a fork."""
    n = _rings(generation)
    bend_axis = _unit(np.cross(target_dir, rng.normal(0.0, 1.0, 3)))
    bend = math.radians(sp.bend_deg) * rng.uniform(0.5, 1.0) / n
    s = np.linspace(0.0, 1.0, n + 1)
    pts, tans = [np.asarray(base, np.float64)], []
    d_target = np.asarray(target_dir, np.float64)
    for k in range(n + 1):
        blend = max(0.0, 1.0 - 3.0 * s[k]) ** 2
        d = _unit(d_target + blend * (np.asarray(start_dir) - d_target) + sp.tropism * s[k] * _UP)
        d_target = _unit(d_target + bend * np.cross(bend_axis, d_target))     # the limb's own curve
        tans.append(d)
        if k < n:
            pts.append(pts[-1] + length / n * d)
    taper = 1.0 - (1.0 - sp.radius_ratio) * s
    flare = 1.0 + (sp.flare * (1.0 - s) ** 6 if generation else 0.0)
    return _Branch(np.asarray(pts), np.asarray(tans), r0 * taper * flare, length, generation)


def _children(b: _Branch, sp: TreeSpecies, rng: np.random.Generator) -> list[_Branch]:
    """The limbs that leave ``b`` from its upper part, turned away round golden-angle azimuths; the
    first continues the parent (a leader, turned less), so a limb never ends in a cut."""
    out = []
    az0 = rng.uniform(0.0, 2.0 * math.pi)
    for k in range(sp.children):
        s = 0.97 if k == 0 else (rng.uniform(0.55, 0.95) if b.generation else rng.uniform(0.6, 0.95))
        p, t, r_parent = b.at(s)
        u, w = _frame(t)
        az = az0 + k * _GOLDEN * 2.0 + rng.normal(0.0, 0.3)
        tilt = math.radians(sp.spread_deg * rng.uniform(0.75, 1.25) * (0.45 if k == 0 else 1.0))
        side = math.cos(az) * u + math.sin(az) * w
        d = _unit(math.cos(tilt) * t + math.sin(tilt) * side + sp.tropism * _UP)
        length = b.length * sp.length_ratio * rng.uniform(0.85, 1.15)
        r0 = min(b.radius * sp.radius_ratio, 0.9 * r_parent)
        out.append(_limb(p, _unit(t + d), d, length, r0, b.generation + 1, sp, rng))
    return out


def _tube(b: _Branch, segments: int, v0: int) -> tuple[np.ndarray, np.ndarray]:
    """The closed surface of a limb: its rings (frames carried along the curve without twist), a
    cap at the base and a rounded tip, faces wound outwards (positive signed volume).
    Returns vertices (R*S + 2, 3) and triangles offset by ``v0``."""
    u, _ = _frame(b.tangents[0])
    a = 2.0 * np.pi * np.arange(segments) / segments
    rings = []
    for p, t, r in zip(b.points, b.tangents, b.radii, strict=True):
        u = _unit(u - np.dot(u, t) * t)                  # parallel transport: no twist along the limb
        w = np.cross(t, u)                               # (u, w, t) right-handed: rings turn about t
        rings.append(p + r * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * w))
    n_rings = len(rings)
    tip = b.points[-1] + 1.5 * b.radii[-1] * b.tangents[-1]
    verts = np.concatenate([*rings, b.points[:1], tip[None]])
    base_c, tip_c = n_rings * segments, n_rings * segments + 1
    i = np.arange(segments)
    j = (i + 1) % segments
    tris = [np.stack([k * segments + i, k * segments + j, (k + 1) * segments + i], 1) for k in range(n_rings - 1)]
    tris += [np.stack([k * segments + j, (k + 1) * segments + j, (k + 1) * segments + i], 1)
             for k in range(n_rings - 1)]
    tris.append(np.stack([np.full(segments, base_c), j, i], 1))                       # base cap, facing back
    last = (n_rings - 1) * segments
    tris.append(np.stack([last + i, last + j, np.full(segments, tip_c)], 1))          # the tip
    return verts, np.concatenate(tris) + v0


def _cards(twig: _Branch, sp: TreeSpecies, rng: np.random.Generator) -> np.ndarray:
    """``leaves_per_tip`` leaf cards (C, 4, 3) along the outer 60 % of a twig and round its tip,
    stems on the twig, blades outwards."""
    quads = []
    out_dir = twig.direction
    for _ in range(sp.leaves_per_tip):
        at = rng.uniform(0.4, 1.05)
        along = twig.at(min(at, 1.0))[0] + max(at - 1.0, 0.0) * twig.length * twig.direction
        stem = along + rng.normal(0.0, 1.2 * sp.leaf_size[1], 3)     # a cluster round the twig, not a tuft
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
    trunk = _limb(np.zeros(3), _UP, _unit(_UP + rng.normal(0.0, 0.08, 3) * [1, 0, 1]), sp.trunk_height,
                  sp.trunk_radius, 0, sp, rng)
    verts, tris, cards = [], [], []
    n_verts = 0
    todo = [trunk]
    while todo:
        b = todo.pop(0)                                   # breadth first: a fixed order of draws
        v, t = _tube(b, max(4, 12 - 2 * b.generation), n_verts)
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
