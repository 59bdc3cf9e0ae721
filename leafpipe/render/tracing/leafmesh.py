"""The leaf mesh's layout: ``N`` quads of 4 vertices (stem-left, stem-right, tip-right, tip-left),
2 triangles each, in one flat ``(12N,)`` vertex buffer, and the rigid motion of its corners.

Plain numpy, except the Dr.Jit twins of the per-frame steps (:func:`gather_quads`,
:func:`rigid_displacement`), which keep the buffers on the device.
"""

from __future__ import annotations

import numpy as np

from leafpipe.scene.atlas import SPECIES, species_uv_rect


def default_texcoords(species: np.ndarray) -> np.ndarray:
    """Quad texcoords (N*4*2,) for the vertex order (stem-left, stem-right, tip-right, tip-left):
    species s covers u in [s/3, (s+1)/3]; v is 0 at the stem and 1 at the tip."""

    rects = np.array([species_uv_rect(i) for i in range(len(SPECIES))], np.float32)
    s = np.asarray(species, np.int64)
    u0, u1 = rects[s, 0:1], rects[s, 1:2]
    z, o = np.zeros_like(u0), np.ones_like(u0)
    return np.concatenate([u0, z, u1, z, u1, o, u0, o], axis=1).astype(np.float32).reshape(-1)


def default_faces(n: int) -> np.ndarray:
    """Two triangles (0, 1, 2), (0, 2, 3) per quad: (N*6,) uint32."""
    base = 4 * np.arange(n, dtype=np.uint32)[:, None]
    return (base + np.array([0, 1, 2, 0, 2, 3], np.uint32)[None]).reshape(-1)


def quad_coordinates(order: np.ndarray):
    """The indices (mi.UInt32, 12 per quad) of the coordinates of the quads ``order`` in a flat
    (12N,) vertex buffer (:func:`gather_quads`)."""
    import mitsuba as mi

    return mi.UInt32((12 * np.asarray(order, np.uint32)[:, None] + np.arange(12, dtype=np.uint32)[None]).reshape(-1))


def gather_quads(vertex_positions, coords):
    """The coordinates ``coords`` (:func:`quad_coordinates`; None: all of them) of a flat (12N,)
    numpy or Dr.Jit buffer, as an mi.Float."""
    import drjit as dr
    import mitsuba as mi

    v = vertex_positions if isinstance(vertex_positions, mi.Float) else \
        mi.Float(np.ascontiguousarray(vertex_positions, np.float32).reshape(-1))
    return v if coords is None else dr.gather(mi.Float, v, coords)


def rigid_vertex_displacement(vertex_positions, centre, velocity, angular_velocity, dt: float) -> np.ndarray:
    """Per-vertex displacement over ``dt`` of rigidly moving quads: ``(v + omega x (p - c)) dt``.

    Args:
        vertex_positions: (N*4*3,) or (N, 4, 3) quad corners.
        centre, velocity, angular_velocity: (N, 3) leaf centre (m), velocity (m/s), angular
            velocity (rad/s, world frame).
        dt: seconds (one frame: ``1 / fps``).

    Returns:
        float32 (N*4*3,) displacement in metres.
    """
    p = np.asarray(vertex_positions, np.float64).reshape(-1, 4, 3)
    c = np.asarray(centre, np.float64).reshape(-1, 1, 3)
    v = np.asarray(velocity, np.float64).reshape(-1, 1, 3)
    w = np.asarray(angular_velocity, np.float64).reshape(-1, 1, 3)
    return ((v + np.cross(w, p - c)) * dt).astype(np.float32).reshape(-1)


def rigid_displacement(positions, centre, velocity, angular_velocity, dt: float):
    """``(v + omega x (p - c)) dt`` per quad corner, in Dr.Jit (float64 inside, as the numpy
    :func:`rigid_vertex_displacement`, with the cross product written out so no fused
    multiply-add changes its rounding).

    Args:
        positions: flat Dr.Jit Float (12N,) quad corners (4 per leaf).
        centre, velocity, angular_velocity: Dr.Jit 3-vectors of N leaves (m, m/s, rad/s).
        dt: seconds.

    Returns:
        flat Dr.Jit Float (12N,) displacement in metres.
    """
    import drjit as dr
    import mitsuba as mi

    idx = dr.arange(mi.UInt32, dr.width(positions) // 3)
    leaf = idx // 4
    f64 = dr.float64_array_t(mi.Vector3f)
    p = f64(dr.gather(mi.Vector3f, positions, idx))
    c, v, w = (f64(dr.gather(type(a), a, leaf)) for a in (centre, velocity, angular_velocity))
    r = p - c
    cross = f64(w.y * r.z - w.z * r.y, w.z * r.x - w.x * r.z, w.x * r.y - w.y * r.x)
    d = mi.Vector3f((v + cross) * dt)
    out = dr.empty(mi.Float, 3 * dr.width(idx))
    for k in range(3):
        dr.scatter(out, d[k], 3 * idx + k)
    return out
