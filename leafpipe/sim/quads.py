"""Geometry reconstruction (Fig. 8): one quad per leaf, as the flat buffers a Mitsuba mesh takes.

Leaf frame: Tan = orientation * (1, 0, 0) (width, size x), Nor = orientation * (0, 1, 0),
Lup = Nor x Tan (length, size y, stem -> tip). Vertices, counter-clockwise seen from +Nor::

    3 (-Tan, +Lup, tip)  --- 2 (+Tan, +Lup, tip)
    |                         |
    0 (-Tan, -Lup, stem) --- 1 (+Tan, -Lup, stem)

``P = C +- Tan sx/2 +- Lup sy/2``; triangles (0, 1, 2), (0, 2, 3), whose winding normal is +Nor.
UVs: species s (0 maple, 1 oak, 2 birch) covers u in [s/3, (s+1)/3] of the atlas (u = s/3 at -Tan),
v = 0 at the stem and 1 at the tip.

Everything is Dr.Jit arithmetic over the 4N-vertex domain with one scatter per output buffer (no
host round trip, no Python loop over leaves); faces and texcoords depend only on N and the species
and are built once per simulation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from leafpipe import backend
from leafpipe.sim.streams import N_SPECIES_ATLAS

_SIGN_T = (-1.0, 1.0, 1.0, -1.0)   # corner -> sign of Tan
_SIGN_L = (-1.0, -1.0, 1.0, 1.0)   # corner -> sign of Lup


@dataclass
class QuadBuffers:
    """Flat mesh buffers of N leaf quads (4N vertices, 2N triangles)."""

    vertex_positions: Any        # Float 12N: x0 y0 z0 x1 ...
    faces: Any                   # UInt32 6N
    vertex_texcoords: Any        # Float 8N
    vertex_normals: Any = None   # Float 12N or None

    @property
    def leaf_count(self) -> int:
        import drjit as dr

        return dr.width(self.faces) // 6


def leaf_frame(q):
    """(Tan, Nor, Lup) world vectors of unit quaternions q (x, y, z, w)."""
    m = backend.current().module
    x, y, z, w = q
    tan = m.Array3f(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y))
    nor = m.Array3f(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x))
    lup = m.Array3f(-2.0 * (x * z + w * y), -2.0 * (y * z - w * x), -(1.0 - 2.0 * (x * x + y * y)))
    return tan, nor, lup


def _corner_signs(m, corner):
    import drjit as dr

    st = dr.select(corner == 0, _SIGN_T[0], dr.select(corner == 1, _SIGN_T[1],
                   dr.select(corner == 2, _SIGN_T[2], _SIGN_T[3])))
    sl = dr.select(corner < 2, -1.0, 1.0)
    return m.Float(st), m.Float(sl)


def static_buffers(species, n: int):
    """(faces UInt32 6N, vertex_texcoords Float 8N) for N quads of the given species (UInt32)."""
    import drjit as dr

    m = backend.current().module
    e = dr.arange(m.UInt32, 6 * n)
    quad, r = e // 6, e % 6
    local = dr.select(r == 0, 0, dr.select((r == 1), 1, dr.select((r == 2) | (r == 4), 2,
                      dr.select(r == 3, 0, 3))))
    faces = quad * 4 + m.UInt32(local)

    j = dr.arange(m.UInt32, 4 * n)
    leaf, corner = j >> 2, j & 3
    s = m.Float(dr.gather(m.UInt32, species, leaf))
    st, sl = _corner_signs(m, corner)
    uv = m.Array2f((s + 0.5 + 0.5 * st) * (1.0 / N_SPECIES_ATLAS), 0.5 + 0.5 * sl)
    tex = dr.empty(m.Float, 8 * n)
    dr.scatter(tex, uv, j)
    dr.eval(faces, tex)
    return faces, tex


def vertex_buffers(position, orientation, size, normals: bool = True):
    """(vertex_positions Float 12N, vertex_normals Float 12N or None) of the quads."""
    import drjit as dr

    m = backend.current().module
    n = dr.width(position)
    j = dr.arange(m.UInt32, 4 * n)
    leaf, corner = j >> 2, j & 3
    c = dr.gather(m.Array3f, position, leaf)
    q = dr.gather(m.Array4f, orientation, leaf)
    sz = dr.gather(m.Array2f, size, leaf)
    tan, nor, lup = leaf_frame(q)
    st, sl = _corner_signs(m, corner)
    p = c + tan * (0.5 * st * sz[0]) + lup * (0.5 * sl * sz[1])
    pos = dr.empty(m.Float, 12 * n)
    dr.scatter(pos, p, j)
    nrm = None
    if normals:
        nrm = dr.empty(m.Float, 12 * n)
        dr.scatter(nrm, nor, j)
    dr.eval(pos, nrm) if nrm is not None else dr.eval(pos)
    return pos, nrm


def build_quads(state, size, species, static=None, normals: bool = True) -> QuadBuffers:
    """QuadBuffers of a LeafState (``static`` = cached (faces, texcoords) from :func:`static_buffers`)."""
    import drjit as dr

    n = dr.width(state.position)
    faces, tex = static if static is not None else static_buffers(species, n)
    pos, nrm = vertex_buffers(state.position, state.orientation, size, normals)
    return QuadBuffers(vertex_positions=pos, faces=faces, vertex_texcoords=tex, vertex_normals=nrm)
