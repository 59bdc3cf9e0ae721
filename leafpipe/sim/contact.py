"""Ground contact and settling.

Ground contact does not depend on the wind (the wind is horizontal), so it is found once per leaf
at set-up (:func:`landing_search`): the first point ``j dt_s`` of the contact grid at which the
lowest quad vertex is at or below the ground; the landing time is interpolated between the grid
points on the lowest-vertex height. A landed leaf keeps its drift and its pose at that grid point,
then turns flat (normal -> +-Y, whichever is closer) at a constant rate, reaching flat at
landing_time + settle_time_s (:func:`settle`), its lowest vertex kept ``lift`` above the ground
(:func:`ground`); then it stays.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from leafpipe import backend
from leafpipe.sim.layout import KernelOut, PackedLeaf, PackedStreams, packed_leaf
from leafpipe.sim.pose import axis_angle, primitive_pose, quat_mul

if TYPE_CHECKING:
    from leafpipe.sim.params import SimParams

SEARCH_BITS = 20                     # landing search horizon: 2^20 contact steps after release
SCAN_MAX = 1 << 14                   # contact steps scanned past the bounding-height crossing


def half_extent_y(q, size):
    """Height of the quad's centre above its lowest vertex: |Tan.y| sx/2 + |Lup.y| sy/2."""
    import drjit as dr

    x, y, z, w = q
    tan_y = 2.0 * (x * y + w * z)
    lup_y = 2.0 * (w * x - y * z)
    return 0.5 * (dr.abs(tan_y) * size[0] + dr.abs(lup_y) * size[1])


def settle(lf: PackedLeaf, p: SimParams, t, q, landed):
    """The orientation at t of a leaf whose in-air orientation (at min(t, detection)) is q: a
    landed leaf turns flat at a constant rate (a slerp), flat from t_land + settle_time on."""
    import drjit as dr

    m = backend.current().module
    t_det = lf.a[1]

    def f_settle(q):
        qx, qy, qz, qw = q
        nx = 2.0 * (qx * qy - qw * qz)
        ny = 1.0 - 2.0 * (qx * qx + qz * qz)
        nz = 2.0 * (qy * qz + qw * qx)
        sgn = dr.select(ny >= 0.0, 1.0, -1.0)
        sin_t = dr.sqrt(dr.fma(nx, nx, nz * nz))
        theta = dr.atan2(sin_t, dr.abs(ny))
        span = lf.r[1] + p.settle_time - t_det
        frac = dr.select(span > 0.0, dr.clip((t - t_det) / dr.select(span > 0.0, span, 1.0), 0.0, 1.0), 1.0)
        ok = sin_t > 1e-12
        inv_s = dr.select(ok, 1.0 / dr.select(ok, sin_t, 1.0), 0.0)
        q_set = quat_mul(axis_angle(-sgn * nz * inv_s, sgn * nx * inv_s, theta * frac), q)
        return q_set * dr.rsqrt(dr.squared_norm(q_set))

    def f_keep(q):
        return m.Array4f(q)

    return dr.if_stmt((q,), landed, f_settle, f_keep, label="settle")


def ground(lf: PackedLeaf, p: SimParams, t, air: KernelOut, ext, hit) -> KernelOut:
    """The output ``air`` of a leaf in the air, or where ``hit`` (landed, or reaching the ground
    between contact grid points) at rest: its lowest vertex, ``ext`` below its centre, kept lift
    above the ground, landed at min(landing time, t)."""
    import drjit as dr

    m = backend.current().module
    zero3 = m.Array3f(0.0)

    def f_ground(s):
        r = lf.r
        return KernelOut(position=m.Array3f(s.position[0], p.ground + ext + r[0], s.position[2]),
                         orientation=s.orientation, velocity=zero3, omega=zero3,
                         landing_time=dr.minimum(r[1], t))

    def f_keep_state(s):
        return s

    return dr.if_stmt((air,), hit, f_ground, f_keep_state, label="ground")


def _low(lf: PackedLeaf, p: SimParams, t):
    """Lowest quad vertex height of the leaf in the air at t (no drift needed: the wind is horizontal)."""
    (_, py, _), q, _, _ = primitive_pose(lf, p, t)
    return py - half_extent_y(q, lf.size)


def landing_search(pk: PackedStreams, p: SimParams, n: int):
    """(t_detect, t_land) per leaf: the first contact grid time j dt > t_release at which the lowest
    vertex is at or below the ground, and the landing time interpolated on the lowest-vertex height
    between the previous point (or the release) and it; +inf if the leaf does not land within
    2^SEARCH_BITS steps. The centre height falls monotonically after release (every record has
    v_y < 0), so a bisection on the bound ``y - (sx + sy)/2 <= ground`` gives where to start the scan."""
    import drjit as dr

    m = backend.current().module
    lf = packed_leaf(pk, n)
    dt = p.dt
    t_rel = lf.a[0]
    j_rel = m.UInt32(dr.floor(t_rel * (1.0 / dt))) + 1
    j_rel = dr.select(m.Float(j_rel) * dt - t_rel > 0.0, j_rel, j_rel + 1)
    bound = 0.5 * (lf.g[2] + lf.g[3])

    def below(j):
        return primitive_pose(lf, p, m.Float(j) * dt, full=False)[0][1] - bound <= p.ground

    # Bisection: pos stays before the first j with below(j) (pos = j_rel - 1 is taken as "above").
    pos = j_rel - 1
    for b in reversed(range(SEARCH_BITS)):
        cand = pos + (1 << b)
        pos = dr.select(below(cand), pos, cand)
    j0 = dr.maximum(pos, j_rel + 1) - 1        # one step of slack for rounding
    dr.eval(j0)

    def cond(j, it):
        return (it < SCAN_MAX) & (_low(lf, p, m.Float(j) * dt) > p.ground)

    def body(j, it):
        return j + 1, it + 1

    j, it = dr.while_loop((j0, dr.zeros(m.UInt32, n)), cond, body, labels=("j", "it"),
                          label="leafpipe.sim.landing_search")
    t_det = m.Float(j) * dt
    t_prev = dr.maximum(m.Float(j - 1) * dt, t_rel)
    low1, low0 = _low(lf, p, t_det), _low(lf, p, t_prev)
    drop = low0 - low1
    alpha = dr.select(drop > 0.0, (low0 - p.ground) / dr.select(drop > 0.0, drop, 1.0), 1.0)
    t_land = t_prev + dr.clip(alpha, 0.0, 1.0) * (t_det - t_prev)
    never = it >= SCAN_MAX
    t_det = dr.select(never, math.inf, t_det)
    t_land = dr.select(never, math.inf, t_land)
    dr.eval(t_det, t_land)
    return t_det, t_land
