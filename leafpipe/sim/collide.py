"""Collisions with the set (issue 22): swept ray tests of each leaf against the colliders, stepped
on the wind grid.

The colliders (:class:`leafpipe.scene.colliders.Colliders`: set pieces, bark, trunks) are merged
into one Mitsuba mesh in a collider-only scene, built once per simulation (:func:`build`), whose
rest-surface triangles come first (a hit's ``prim_index`` below :attr:`CollideParams.rest_faces` is
a rest surface). Its face normals are a buffer beside it; a coarse occupancy grid of bits
(:func:`occupancy_grid`: cells within a leaf's radius plus one step's travel of a triangle) is
gathered at each leaf's centre first, so leaves far from every collider cast no ray.

Per wind step k -> k+1 (and per partial step to a sub-frame time), a released leaf that is not
resting (:func:`air_step`):

* its centre c1 = primitive + drift + push (:class:`ContactState` ``push``); near a collider it
  traces the segment from c0 (its centre at the step's start) to c1, and the four rays from c1 to
  its quad's corners (each CLEAR_M longer);
* a hit on a rest surface flatter than ``collision.rest_slope_deg`` whose point below the leaf's
  centre is supported (a ray down the surface normal finds a rest surface) is a **rest**: the leaf
  stops there at the interpolated time (``t_rest``), its rest point and normal recorded; it turns
  flat onto the surface over ``ground.settle_time_s`` (:func:`settle_to`) and sleeps (no more rays);
* any other hit **deflects**: the push gains the correction that puts the centre and each corner
  CLEAR_M in front of the surface it passed (one plane after the other), and loses ``friction`` of
  the step's motion along the surface; the motion model goes on underneath, so the leaf slides down
  or glances off. The push also has a rate (the correction over the step, at most the step's own
  speed) that decays with the drag time constant ``wind.response_time_s`` once the contact ends:
  a leaf a branch held regains its motion model's velocity over that time, as a real one
  accelerates back to its fall, instead of in one frame (:func:`decay`);
* the ground: a leaf never pushed vertically lands as without colliders (the analytic landing of
  :mod:`.contact`); one whose push has a vertical component lands by a per-step test of its lowest
  vertex. A landing near a collider becomes a rest record too, and every rest is checked once in
  its settled pose: corners that would end behind another surface move the rest point off it.

The state at grid k is a function of the steps before it only, so any chunking gives the same bits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from leafpipe import backend
from leafpipe.sim.layout import STAGE_ROW, KernelOut, PackedLeaf
from leafpipe.sim.pose import primitive_pose, quat_mul, sincos

CLEAR_M = 0.002            # a deflected centre or corner ends this far in front of the surface
CELL_M = 0.25              # occupancy grid cell (grown where the colliders span a large volume)
MAX_CELLS = 1 << 26        # at most 8 MB of grid bits
SLACK_M = 0.01             # added to the grid's dilation
FLAT_DOT = 0.9962          # settled corners: a surface within 5 degrees of the rest plane (the rest surface itself) is ignored
RELEASE_GRACE_S = 0.3      # a leaf just released from a card: its corners ignore the bark it hangs in for this long
CUSHION_S = 0.1            # a leaf nears a deflecting surface no faster than its gap over this time


@dataclass(frozen=True)
class CollideParams:
    """Shot-wide constants of the collision kernels (literals, part of :class:`.params.SimParams`)."""

    rest_cos: float                      # cos(collision.rest_slope_deg): n_y at or above it is flat
    friction: float                      # collision.friction
    rest_faces: int                      # faces [0, rest_faces) of the collider mesh are rest surfaces
    origin: tuple[float, float, float]   # occupancy grid: lower corner, metres
    inv_cell: float                      # 1 / cell size
    dims: tuple[int, int, int]           # cells along x, y, z
    triangles: int                       # collider triangles (reports)


@dataclass
class ColliderData:
    """The Dr.Jit side of the colliders: the Mitsuba scene, face normals (3 floats per face) and
    the occupancy bits (UInt32 words)."""

    scene: Any
    normals: Any
    grid: Any


@dataclass
class ContactState:
    """Per leaf: the push (m, added to the position) and its rate (m/s, ``vel_*``: decays with the
    drag time constant, so a leaf a contact held regains its motion model's velocity smoothly), and
    the rest record: ``t_rest`` (+inf while not resting), the rest point on the surface and its
    normal (x, z; its y is sqrt(1 - x^2 - z^2) > 0, rest surfaces face up). 12 floats."""

    push_x: Any
    push_y: Any
    push_z: Any
    vel_x: Any
    vel_y: Any
    vel_z: Any
    t_rest: Any
    rest_x: Any
    rest_y: Any
    rest_z: Any
    rest_nx: Any
    rest_nz: Any


CONTACT_FLOATS = 12


def initial_contact(n: int) -> ContactState:
    """Nothing pushed, nothing resting."""
    import drjit as dr

    m = backend.current().module
    z = dr.zeros(m.Float, n)
    return ContactState(push_x=z, push_y=z, push_z=z, vel_x=z, vel_y=z, vel_z=z, t_rest=dr.full(m.Float, math.inf, n),
                        rest_x=z, rest_y=z, rest_z=z, rest_nx=z, rest_nz=z)


# ----------------------------------------------------------------------------- set-up (numpy)
CHUNK = 1 << 20           # faces per numpy pass (a large terrain in bounded memory)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit normals (F, 3) float32, keep (F,) bool): degenerate faces (no area) are not kept."""
    out, keep = np.zeros((len(faces), 3), np.float32), np.zeros(len(faces), bool)
    v = vertices.astype(np.float64)
    for i in range(0, len(faces), CHUNK):
        tri = v[faces[i:i + CHUNK].astype(np.int64)]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(n, axis=1)
        keep[i:i + CHUNK] = ok = length > 1e-12
        out[i:i + CHUNK] = n / np.where(ok, length, 1.0)[:, None]
    return out, keep


def _split_long(tri: np.ndarray, cell: float) -> np.ndarray:
    """Triangles (F, 3, 3) bisected at their longest edge until no edge is longer than ``cell``."""
    out = []
    while len(tri):
        e = np.stack([np.linalg.norm(tri[:, (i + 1) % 3] - tri[:, i], axis=1) for i in range(3)], 1)
        long = e.max(1) > cell
        out.append(tri[~long])
        tri = tri[long]
        if not len(tri):
            break
        j = e[long].argmax(1)
        a = tri[np.arange(len(tri)), j]
        b = tri[np.arange(len(tri)), (j + 1) % 3]
        c = tri[np.arange(len(tri)), (j + 2) % 3]
        mid = 0.5 * (a + b)
        tri = np.concatenate([np.stack([a, mid, c], 1), np.stack([mid, b, c], 1)])
    return np.concatenate(out) if out else np.zeros((0, 3, 3))


def occupancy_grid(vertices: np.ndarray, faces: np.ndarray, margin: float, cell: float = CELL_M):
    """Occupancy bits of the triangles: a cell is set where some triangle comes within ``margin`` of
    it (conservatively: the cells each piece of a triangle, split to at most one cell long, touches,
    dilated by ceil(margin / cell) cells along each axis).

    Returns:
        (origin (3,), cell, dims (3,) int, words (ceil(cells / 32),) uint32): cell (i, j, k) is
        bit ``idx & 31`` of word ``idx >> 5``, ``idx = (k dims_y + j) dims_x + i``.
    """
    from scipy.ndimage import binary_dilation

    v = vertices.astype(np.float64)
    lo = v.min(0) - margin - cell
    size = v.max(0) + margin + cell - lo
    cell = max(cell, float(np.prod(size) / MAX_CELLS) ** (1.0 / 3.0))
    dims = np.maximum(np.ceil(size / cell).astype(np.int64), 1)
    occ = np.zeros(tuple(dims[::-1]), bool)                    # (z, y, x)
    for i in range(0, len(faces), 1 << 16):
        part = _split_long(v[faces[i:i + (1 << 16)].astype(np.int64)], cell)
        a = np.floor((part.min(1) - lo) / cell).astype(np.int64)
        b = np.floor((part.max(1) - lo) / cell).astype(np.int64)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    c = np.minimum(a + (dx, dy, dz), b)
                    occ[c[:, 2], c[:, 1], c[:, 0]] = True
    k = int(math.ceil(margin / cell))
    if k:
        occ = binary_dilation(occ, structure=np.ones((3, 3, 3), bool), iterations=k)
    bits = np.packbits(occ.ravel(), bitorder="little")
    bits = np.concatenate([bits, np.zeros((-len(bits)) % 4, np.uint8)])
    return lo, cell, dims, bits.view(np.uint32).copy()


def speed_bound(pk, p, fall_scale_max: float, wind_i_max: float, record_speed_max: float, n: int) -> float:
    """An upper bound of a released leaf's speed (m/s): the fastest record times the largest fall
    scale, plus the largest switch-blend jump (the blend weight is at most 1), plus the fastest
    drift (the largest wind target: W_I V_W, V_W at most 1.8 times the keyed base speed)."""
    import drjit as dr

    m = backend.current().module
    if n:
        j = dr.arange(m.UInt32, 5 * n)
        dv = dr.gather(m.Array4f, pk.stage, j * STAGE_ROW + 3)
        jump = float(dr.max(dr.norm(m.Array3f(dv[0], dv[1], dv[2])))[0])
    else:
        jump = 0.0
    keys = max([k[1] for k in p.wind_keys], default=1.0)
    wind = wind_i_max * max(p.wind_base, 0.0) * max(keys, 1.0) * 1.8
    return record_speed_max * fall_scale_max + jump + wind


def _scene_of(verts: np.ndarray, faces: np.ndarray):
    """A Mitsuba scene of one triangle mesh, for tracing rays against it."""
    import mitsuba as mi

    mesh = mi.Mesh("colliders", len(verts), len(faces), has_vertex_normals=False, has_vertex_texcoords=False)
    prm = mi.traverse(mesh)
    prm["vertex_positions"] = mi.Float(np.ascontiguousarray(verts, np.float32).ravel())
    prm["faces"] = mi.UInt32(np.ascontiguousarray(faces, np.uint32).ravel())
    prm.update()
    return mi.load_dict({"type": "scene", "colliders": mesh})


def heights_below(terrain, floor: float):
    """A function (x, z) -> the height of the terrain's topmost surface there (Dr.Jit Floats; a
    ray cast straight down from above it), ``floor`` where no triangle lies below."""
    import drjit as dr
    import mitsuba as mi

    verts, faces = terrain
    scene = _scene_of(verts, faces)
    top = float(np.max(verts[:, 1])) + 1.0

    def at(x, z):
        dr.eval(x, z)                                # at the caller's width; rays at the CPU's own
        with backend.llvm_packet_width(backend.native_llvm_width() or 16):
            ray = mi.Ray3f(mi.Point3f(x, top, z), mi.Vector3f(0.0, -1.0, 0.0))
            pi = scene.ray_intersect_preliminary(ray, coherent=False)
            h = dr.select(pi.is_valid(), top - pi.t, floor)
            dr.eval(h)
        return h

    return at


def build(colliders, rest_slope_deg: float, friction: float, margin: float):
    """(CollideParams, ColliderData) of the shot's colliders: one merged Mitsuba mesh (rest
    surfaces first, degenerate faces dropped) in a collider-only scene, built once."""
    import drjit as dr

    m = backend.current().module
    verts, faces, rest = colliders.merged()
    normals, keep = face_normals(verts, faces)
    rest = int(keep[:rest].sum())
    faces, normals = faces[keep], normals[keep]
    scene = _scene_of(verts, faces)
    lo, cell, dims, words = occupancy_grid(verts, faces, margin)
    cp = CollideParams(rest_cos=math.cos(math.radians(rest_slope_deg)), friction=float(friction), rest_faces=rest,
                       origin=tuple(float(x) for x in lo), inv_cell=1.0 / cell,
                       dims=tuple(int(x) for x in dims), triangles=int(len(faces)))
    nrm = m.Float(np.ascontiguousarray(normals, np.float32).ravel())
    grid = m.UInt32(words)
    dr.eval(nrm, grid)
    return cp, ColliderData(scene=scene, normals=nrm, grid=grid)


# ----------------------------------------------------------------------------- kernels
def near(cp: CollideParams, col: ColliderData, pos, active):
    """Whether the occupancy cell of ``pos`` is set (outside the grid: free)."""
    import drjit as dr

    m = backend.current().module
    f = [(pos[i] - cp.origin[i]) * cp.inv_cell for i in range(3)]
    inside = active
    for i in range(3):
        inside = inside & (f[i] >= 0.0) & (f[i] < float(cp.dims[i]))
    ix, iy, iz = (m.UInt32(dr.select(inside, f[i], 0.0)) for i in range(3))
    idx = (iz * cp.dims[1] + iy) * cp.dims[0] + ix
    word = dr.gather(m.UInt32, col.grid, idx >> 5, inside)
    return inside & (((word >> (idx & 31)) & 1) != 0)


@dataclass
class Hit:
    """One traced ray: ``valid``, distance ``t``, the face normal turned towards the ray's origin
    ``n``, whether the face is a flat rest surface (``rest``) and whether it is deflect-only
    (``thin``: bark, trunks)."""

    valid: Any
    t: Any
    n: Any
    rest: Any
    thin: Any


def trace(cp: CollideParams, col: ColliderData, o, d, maxt, active, grace=None) -> Hit:
    """The first collider hit of the ray o + s d, 0 <= s <= maxt (d unit), where ``active``; where
    ``grace``, a first hit on a deflect-only face (bark, trunks) does not count."""
    import drjit as dr
    import mitsuba as mi

    m = backend.current().module
    ray = mi.Ray3f(mi.Point3f(o[0], o[1], o[2]), mi.Vector3f(d[0], d[1], d[2]))
    ray.maxt = maxt
    pi = col.scene.ray_intersect_preliminary(ray, coherent=False, active=active)
    valid = active & pi.is_valid()
    if grace is not None:
        valid = valid & ~(grace & (pi.prim_index >= cp.rest_faces))
    prim = dr.select(valid, pi.prim_index, 0)
    n = dr.gather(m.Array3f, col.normals, prim, valid)
    n = dr.select(dr.dot(n, m.Array3f(d[0], d[1], d[2])) > 0.0, -n, n)
    rest = valid & (prim < cp.rest_faces) & (n[1] >= cp.rest_cos)
    return Hit(valid=valid, t=dr.select(valid, pi.t, 0.0), n=n, rest=rest, thin=valid & (prim >= cp.rest_faces))


def half_extent(q, size, n):
    """Half the extent of the quad (orientation q, size (w, l)) along the unit vector n."""
    import drjit as dr

    from leafpipe.sim.quads import leaf_frame

    tan, _, lup = leaf_frame(q)
    return 0.5 * (dr.abs(dr.dot(tan, n)) * size[0] + dr.abs(dr.dot(lup, n)) * size[1])


def corners(c, q, size):
    """The quad's four corners (Array3f each) at centre c, orientation q (:mod:`.quads` order)."""
    from leafpipe.sim.quads import leaf_frame

    tan, _, lup = leaf_frame(q)
    ht, hl = tan * (0.5 * size[0]), lup * (0.5 * size[1])
    return (c - ht - hl, c + ht - hl, c + ht + hl, c - ht + hl)


def settle_to(q, n, frac):
    """q turned by ``frac`` of the way (constant rate) so that its normal (local +Y) lies along +-n,
    whichever is nearer: :func:`.contact.settle` towards any surface normal."""
    import drjit as dr

    m = backend.current().module
    x, y, z, w = q
    nor = m.Array3f(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x))
    c = dr.dot(nor, n)
    target = dr.select(c >= 0.0, n, -n)
    axis = dr.cross(nor, target)
    sin_t = dr.norm(axis)
    theta = dr.atan2(sin_t, dr.abs(c))
    ok = sin_t > 1e-12
    axis = axis * dr.select(ok, 1.0 / dr.select(ok, sin_t, 1.0), 0.0)
    s, co = sincos(0.5 * theta * frac)
    q_set = quat_mul(m.Array4f(axis[0] * s, axis[1] * s, axis[2] * s, co), q)
    return q_set * dr.rsqrt(dr.squared_norm(q_set))


def rest_normal(cs: ContactState):
    import drjit as dr

    m = backend.current().module
    ny = dr.sqrt(dr.maximum(1.0 - cs.rest_nx * cs.rest_nx - cs.rest_nz * cs.rest_nz, 0.0))
    return m.Array3f(cs.rest_nx, ny, cs.rest_nz)


def rest_out(lf: PackedLeaf, p, t, cs: ContactState, q_rest) -> KernelOut:
    """The output of a leaf at rest since ``t_rest``: turning flat onto the rest normal from its
    orientation then (``q_rest``), its centre above the rest point by its half extent along the
    normal plus its lift (never below the ground plane), still."""
    import drjit as dr

    from leafpipe.sim.contact import half_extent_y

    m = backend.current().module
    n = rest_normal(cs)
    size = lf.size
    span = p.settle_time
    q = settle_to(q_rest, n, dr.clip((t - cs.t_rest) * (1.0 / span), 0.0, 1.0))
    lift = lf.r[0]
    pos = m.Array3f(cs.rest_x, cs.rest_y, cs.rest_z) + n * (half_extent(q, size, n) + lift)
    pos[1] = dr.maximum(pos[1], p.ground + half_extent_y(q, size) + lift)
    zero3 = m.Array3f(0.0)
    return KernelOut(position=pos, orientation=q, velocity=zero3, omega=zero3, landing_time=m.Float(cs.t_rest))


def _project(delta, hits, depths):
    """Sequential plane corrections: for each hit plane (normal n, depth d), add n times what of
    d the correction so far has not covered (parallel planes: the deepest; orthogonal: the sum)."""
    import drjit as dr

    for h, d in zip(hits, depths, strict=True):
        r = d - dr.dot(delta, h.n)
        delta = delta + h.n * dr.select(h.valid & (r > 0.0), r, 0.0)
    return delta


def _slowing(h):
    """1 - e^(-h / CUSHION_S): the share of its gap to a deflecting surface ahead that a leaf may
    close in a step of duration h (:func:`_cushion`), at least 1e-3."""
    import drjit as dr

    return dr.maximum(1.0 - dr.exp(h * (-1.0 / CUSHION_S)), 1e-3)


def reach_steps(h: float) -> float:
    """How many steps' travel ahead of a leaf the contact tests look (one step, and the cushion's
    reach, :func:`_cushion`), for steps of ``h`` seconds: the occupancy grid's dilation."""
    return 1.0 + 1.0 / max(-math.expm1(-h / CUSHION_S), 1e-3)


def _cushion(sg: Segment, hc: Hit):
    """(active, excess): the air between a leaf and a deflecting surface ahead of it (bark, walls,
    steep faces; not a rest surface it will land on) slows its approach: over a step of duration h
    it comes at most gap (1 - e^(-h / CUSHION_S)) nearer, gap = the distance from its nearest point
    to the surface's plane, so its speed towards the surface decays to zero over CUSHION_S instead
    of stopping in one frame at the impact. ``excess`` is how far the step came nearer than that."""
    import drjit as dr

    cos = dr.abs(dr.dot(sg.step, hc.n)) / dr.maximum(sg.length, 1e-9)
    gap = hc.t * cos - half_extent(sg.q1, sg.size, hc.n) - CLEAR_M
    approach = -dr.dot(sg.step, hc.n)
    allowed = dr.maximum(gap, 0.0) * _slowing(sg.t1 - sg.t0)
    excess = approach - allowed
    return hc.valid & ~hc.rest & (excess > 0.0), excess


def _settled_shift(cp, col, lf, point, n, q_rest, active):
    """The rest point moved so that no corner of the settled leaf (flat on n) is behind another
    surface: each such surface pushes the point along itself, within the rest plane."""
    import drjit as dr

    m = backend.current().module
    q_f = settle_to(q_rest, n, 1.0)
    c = point + n * (half_extent(q_f, lf.size, n) + lf.r[0])
    shift = m.Array3f(0.0)
    for pc in corners(c, q_f, lf.size):
        v = pc - c
        length = dr.norm(v)
        h = trace(cp, col, c, v / dr.maximum(length, 1e-9), length + CLEAR_M, active & (length > 1e-7))
        depth = CLEAR_M - dr.dot(pc + shift - (c + v * (h.t / dr.maximum(length, 1e-9))), h.n)
        tang = h.n - n * dr.dot(h.n, n)
        t2 = dr.squared_norm(tang)
        ok = h.valid & (depth > 0.0) & (dr.abs(dr.dot(h.n, n)) < FLAT_DOT)
        shift = shift + tang * dr.select(ok, depth / dr.select(ok, t2, 1.0), 0.0)
    return point + shift


@dataclass
class Segment:
    """What one leaf does in one step: centres c0 (at t0) and c1 (at t1), the move between them
    (``step``, its ``length``), the orientation q1 at t1, the quad's size and half diagonal, and
    whether it is near a collider (``close``) or just released (``grace``)."""

    c0: Any
    c1: Any
    step: Any
    length: Any
    t0: Any
    t1: Any
    q1: Any
    size: Any
    radius: Any
    close: Any
    grace: Any


def _probe(cp: CollideParams, col: ColliderData, sg: Segment):
    """The centre's path and the four corner rays (module docstring): the hits, each plane's depth
    (how far what passed it is behind it, plus CLEAR_M), and the earliest rest candidate
    (whether any, its fraction of the step, its normal)."""
    import drjit as dr

    moving = sg.close & (sg.length > 1e-7)
    d = sg.step / dr.select(moving, sg.length, 1.0)
    # the centre's ray reaches as far ahead as the cushion starts to slow a leaf at this speed
    reach = sg.length * (1.0 + 1.0 / _slowing(sg.t1 - sg.t0)) + sg.radius + CLEAR_M
    hc = trace(cp, col, sg.c0, d, reach, moving)
    depth_c = CLEAR_M - dr.dot(sg.c1 - (sg.c0 + d * hc.t), hc.n)
    cand = hc.rest & (depth_c > 0.0)
    hits, depths = [hc], [depth_c]
    alpha_r = dr.select(cand, dr.clip(hc.t / dr.select(moving, sg.length, 1.0), 0.0, 1.0), 2.0)
    n_r, rest_hit = hc.n, cand
    # The corners are traced from the centre put back in front of the surface its path crossed
    # (from behind a surface the rays would see its inside).
    back = hc.n * dr.select(hc.valid & (depth_c > 0.0), depth_c, 0.0)
    c1b = sg.c1 + back
    for pc in corners(c1b, sg.q1, sg.size):
        v = pc - c1b
        lv = dr.norm(v)
        u = v / dr.maximum(lv, 1e-9)
        h = trace(cp, col, c1b, u, lv + CLEAR_M, sg.close, sg.grace)
        h1 = dr.dot(pc - back - (c1b + u * h.t), h.n)    # the corner's height over the hit plane at t1
        h0 = h1 - dr.dot(sg.step, h.n)                   # ... and at t0 (same orientation)
        drop = h0 - h1
        a = dr.select(drop > 1e-9, dr.clip(h0 / dr.select(drop > 1e-9, drop, 1.0), 0.0, 1.0), 1.0)
        cand = h.rest & (CLEAR_M - h1 > 0.0)
        better = cand & (a < alpha_r)
        alpha_r, n_r = dr.select(better, a, alpha_r), dr.select(better, h.n, n_r)
        rest_hit = rest_hit | cand
        hits.append(h)
        depths.append(CLEAR_M - h1)
    return hits, depths, rest_hit, alpha_r, n_r


def _support(cp: CollideParams, col: ColliderData, sg: Segment, rest_hit, alpha_r, n_r):
    """(supported, rest point, its normal): the flat rest surface below the leaf's centre at the
    contact, along the candidate's normal (a leaf whose centre is past an edge is not supported)."""
    import drjit as dr

    c_a = dr.fma(sg.step, dr.minimum(alpha_r, 1.0), sg.c0)
    origin = c_a + n_r * sg.radius
    hs = trace(cp, col, origin, -n_r, 2.0 * sg.radius + CLEAR_M, rest_hit)
    return hs.rest, origin - n_r * hs.t, hs.n


def _ground(lf: PackedLeaf, p, sg: Segment, free_y, t_end):
    """(lands, fraction of the step, analytic): a leaf never pushed vertically lands at its analytic
    landing (in this step when t_det <= t_end; it is then recorded only near a collider), a pushed
    one where its lowest vertex at t1 is at or below the ground (interpolated on its height)."""
    import drjit as dr

    from leafpipe.sim.contact import half_extent_y

    ext_y = half_extent_y(sg.q1, sg.size)
    analytic = free_y & (lf.a[1] <= t_end)
    low1, low0 = sg.c1[1] - ext_y, sg.c0[1] - ext_y
    fall = low0 - low1
    a_pushed = dr.select(fall > 1e-9, dr.clip((low0 - p.ground) / dr.select(fall > 1e-9, fall, 1.0), 0.0, 1.0), 1.0)
    span = sg.t1 - sg.t0
    a_ana = dr.clip((lf.r[1] - sg.t0) / dr.select(span > 0.0, span, 1.0), 0.0, 1.0)
    lands = (analytic & sg.close) | (~free_y & (low1 <= p.ground))
    return lands, dr.select(analytic, a_ana, a_pushed), analytic


def _deflection(cp: CollideParams, sg: Segment, hits, depths):
    """(push correction along the planes, friction's correction, normal of the deepest plane, its
    depth): every hit plane puts what passed it CLEAR_M in front; bark and trunks undo at most the
    step's own motion into them (inelastic: a twig met between the centre and a corner stops the
    leaf rather than throwing it back); friction takes its share of the step's motion along the
    deepest plane."""
    import drjit as dr

    m = backend.current().module
    depths = [dr.select(h.thin, dr.minimum(dp, dr.maximum(-dr.dot(sg.step, h.n), 0.0) + CLEAR_M), dp)
              for h, dp in zip(hits, depths, strict=True)]
    delta = _project(m.Array3f(0.0), hits, depths)
    deep, n_f = m.Float(0.0), m.Array3f(0.0)
    for h, dp in zip(hits, depths, strict=True):
        take = h.valid & (dp > deep)
        deep, n_f = dr.select(take, dp, deep), dr.select(take, h.n, n_f)
    tangential = sg.step - n_f * dr.dot(sg.step, n_f)
    return delta, tangential * -cp.friction, n_f, deep


def _contact(lf: PackedLeaf, p, col: ColliderData, sg: Segment, cs: ContactState, free_y, t_end, q_out):
    """The contact state after the step of a leaf near a collider or pushed towards the ground:
    (state, normal of a deflection (zero if none), orientation at a rest found now, rested now)."""
    import drjit as dr

    m = backend.current().module
    cp = p.collide
    hits, depths, rest_hit, alpha_r, n_r = _probe(cp, col, sg)
    supported, point_s, n_s = _support(cp, col, sg, rest_hit, alpha_r, n_r)
    lands, a_g, analytic = _ground(lf, p, sg, free_y, t_end)
    on_ground = lands & ~(supported & (alpha_r <= a_g))
    event = supported | lands
    alpha = dr.select(on_ground, a_g, alpha_r)
    t_r = dr.select(on_ground & analytic, lf.r[1], dr.fma(alpha, sg.t1 - sg.t0, sg.t0))
    c_g = dr.fma(sg.step, a_g, sg.c0)
    point = dr.select(on_ground, m.Array3f(c_g[0], p.ground, c_g[2]), point_s)
    n_rest = dr.select(on_ground, m.Array3f(0.0, 1.0, 0.0), n_s)

    def f_rest(point):
        q_r = primitive_pose(lf, p, t_r, full=True)[1]
        return _settled_shift(cp, col, lf, point, n_rest, q_r, event & sg.close), q_r

    def f_none(point):
        return m.Array3f(point), m.Array4f(q_out)

    point, q_r = dr.if_stmt((point,), event, f_rest, f_none, label="collide_rest")
    delta, fric, n_f, deep = _deflection(cp, sg, hits, depths)
    touched = (deep > 0.0) & ~event
    slowed, excess = _cushion(sg, hits[0])
    delta = _project(dr.select(touched, delta, 0.0), [replace(hits[0], valid=slowed)], [excess])
    moved = (touched | slowed) & ~event
    push = m.Array3f(cs.push_x, cs.push_y, cs.push_z)
    push = dr.select(moved, push + delta + dr.select(touched, fric, 0.0), push)
    # the push's rate gains the planes' correction (not friction's: it would compound from step to
    # step and stop a sliding leaf), at most the step's own speed (a corner turned into a twig is
    # put back, not thrown off)
    span = sg.t1 - sg.t0
    rate = dr.minimum(1.0, sg.length / dr.maximum(dr.norm(delta), 1e-9)) / dr.select(span > 0.0, span, 1.0)
    vel = m.Array3f(cs.vel_x, cs.vel_y, cs.vel_z)
    vel = dr.select(moved, dr.fma(delta, rate, vel), dr.select(event, 0.0, vel))
    out = ContactState(push_x=push[0], push_y=push[1], push_z=push[2], vel_x=vel[0], vel_y=vel[1], vel_z=vel[2],
                       t_rest=dr.select(event, t_r, cs.t_rest),
                       rest_x=dr.select(event, point[0], cs.rest_x), rest_y=dr.select(event, point[1], cs.rest_y),
                       rest_z=dr.select(event, point[2], cs.rest_z),
                       rest_nx=dr.select(event, n_rest[0], cs.rest_nx), rest_nz=dr.select(event, n_rest[2], cs.rest_nz))
    return out, dr.select(touched, n_f, m.Array3f(0.0)), q_r, event


def decay(p, cs: ContactState, h) -> ContactState:
    """The push after ``h`` seconds of its rate decaying with the drag time constant tau
    (``wind.response_time_s``): push += vel tau (1 - e^(-h/tau)), vel *= e^(-h/tau)."""
    import drjit as dr

    e = dr.exp(h * (-1.0 / p.response_time))
    g = (1.0 - e) * p.response_time
    return replace(cs, push_x=dr.fma(cs.vel_x, g, cs.push_x), push_y=dr.fma(cs.vel_y, g, cs.push_y),
                   push_z=dr.fma(cs.vel_z, g, cs.push_z), vel_x=cs.vel_x * e, vel_y=cs.vel_y * e, vel_z=cs.vel_z * e)


def air_step(lf: PackedLeaf, p, col: ColliderData, t_k, t_end, st, full: bool):
    """One step of a released leaf with colliders: :func:`.wind.air_step` (its drift stops where
    the leaf rests, and runs past the analytic landing where a push changed the leaf's height), then
    the contact tests (module docstring), only for leaves near a collider or pushed towards the
    ground.

    Returns:
        (DriftState with the new contact state, primitive pose at t1, (contact normal of a
        deflection (zero if none), orientation at the rest time, rested in this step)).
    """
    import drjit as dr

    from leafpipe.sim.wind import air_step as wind_air_step, drift_xz

    m = backend.current().module
    lf = lf.in_air()
    cs = st.contact
    t_rel, t_det = lf.a[0], lf.a[1]
    resting = cs.t_rest < math.inf
    free_y = cs.push_y == 0.0
    t_stop = dr.select(resting, cs.t_rest, dr.select(free_y, t_det, math.inf))
    new, pose = wind_air_step(lf, p, t_k, t_end, st, full, t_stop=t_stop)
    t0 = dr.maximum(t_k, t_rel)
    t1 = dr.minimum(t_end, t_stop)
    (d_x, d_z), _ = drift_xz(p, new)
    push = m.Array3f(cs.push_x, cs.push_y, cs.push_z)
    active = ~resting & (t1 > t0)
    cs = decay(p, cs, dr.select(active, t1 - t0, 0.0))
    c1 = m.Array3f(pose[0][0] + d_x, pose[0][1], pose[0][2] + d_z) + m.Array3f(cs.push_x, cs.push_y, cs.push_z)
    size = lf.size
    radius = 0.5 * dr.sqrt(dr.fma(size[0], size[0], size[1] * size[1]))
    close = near(p.collide, col, c1, active)
    ground_check = active & ~free_y & (c1[1] - radius <= p.ground)

    def f_contact(cs, q_out):
        q1 = pose[1] if full else primitive_pose(lf, p, t1, full=True)[1]
        (b_x, b_z), _ = drift_xz(p, st)
        p0 = primitive_pose(lf, p, t0, full=False)[0]
        c0 = m.Array3f(p0[0] + b_x, p0[1], p0[2] + b_z) + push
        step = c1 - c0
        sg = Segment(c0=c0, c1=c1, step=step, length=dr.norm(step), t0=t0, t1=t1, q1=q1, size=size,
                     radius=radius, close=close, grace=t1 - t_rel < RELEASE_GRACE_S)
        return _contact(lf, p, col, sg, cs, free_y, t_end, q_out)

    def f_keep(cs, q_out):
        return cs, m.Array3f(0.0), m.Array4f(q_out), dr.zeros(m.Bool, dr.width(t_rel))

    q_default = pose[1] if full else m.Array4f(0.0, 0.0, 0.0, 1.0)
    cs_new, n_touch, q_rest, rested = dr.if_stmt((cs, q_default), close | ground_check, f_contact, f_keep,
                                                 label="collide")
    return replace(new, contact=cs_new), pose, (n_touch, q_rest, rested)


def output(lf: PackedLeaf, p, t, st, pose, extra, air_out) -> KernelOut:
    """The output with colliders: at rest (:func:`rest_out`, from the orientation at the rest time:
    the pose at t1 = t_rest, or the one found in this step), else ``air_out`` (the leaf's state
    without colliders at its pushed position) moving at its velocity plus the push's rate, less
    any velocity into a surface it touched in this step."""
    import drjit as dr

    m = backend.current().module
    cs = st.contact
    n_touch, q_rest, rested = extra
    q_r = dr.select(rested, q_rest, pose[1])

    def f_rest(o):
        return rest_out(lf, p, t, cs, q_r)

    def f_air(o):
        rate = m.Array3f(cs.vel_x, cs.vel_y, cs.vel_z)
        v = o.velocity + dr.select(o.landing_time < math.inf, 0.0, rate)      # a grounded leaf is still
        v = v - n_touch * dr.minimum(dr.dot(v, n_touch), 0.0)
        return KernelOut(position=o.position, orientation=o.orientation, velocity=v, omega=o.omega,
                         landing_time=o.landing_time)

    return dr.if_stmt((air_out,), cs.t_rest < math.inf, f_rest, f_air, label="collide_out")
