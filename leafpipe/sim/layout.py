"""The packed per-leaf tables the frame kernels read, and their readers.

Per-leaf constants are grouped by who reads them. The release time is its own array (every leaf
reads it: it picks the branch); the rest is interleaved per leaf and packet-gathered inside the
branch that needs it, so a leaf on the tree never touches the in-air constants and vice versa
(inputs used outside a branch are loaded for every leaf). :class:`PackedLeaf` does those gathers;
:func:`table_eval` reads the kernel motion table (:func:`.packing.kernel_table`). The tables are
built by :func:`.packing.pack_streams`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from leafpipe import backend
from leafpipe.sim.streams import N_STAGES

if TYPE_CHECKING:
    from leafpipe.sim.params import SimParams

AIR_FLOATS = 16    # 0 t_detect 1 W_I 2 fall_scale 3 lift 4-7 stage ends 1..4 8 cos psi 9 sin psi
#                    10-11 size 12 landing time 13-15 -
TREE_FLOATS = 8    # 0-2 anchor 3 sway phase 4 sway amplitude 5 gust coordinate at the release 6-7 -; and the tree orientation q0 (4 floats, its own buffer)
STAGE_VECS = 4     # per stage: 0 (B_x, B_y, B_z, dw_y) 1 q_body = Q(start)^-1 q_start (xyzw) 2 (u0, record base,
#                    Omega_h (0: planar), dw_z) 3 (dv_x, dv_y, dv_z, dw_x): the velocity / angular velocity jump the switch blend absorbs
STAGE_ROW = 4      # stage-major (plane s holds every leaf's stage s), so a frame streams one 64-byte row
#                    (one cache line) per leaf rather than touching all five
TABLE_FLOATS = 16  # per table entry: v_n, v_(n+1) - v_n, C(n) = (X, Y, Z, Theta)(n), C(S)


@dataclass
class PackedStreams:
    """The per-frame kernel's inputs, interleaved so each group is one vector load per leaf."""

    t_rel: Any    # Float release time (N)
    air: Any      # Float, AIR_FLOATS per leaf
    stage: Any    # Float, N_STAGES planes of N rows of 4 * STAGE_ROW floats
    tree: Any     # Float, TREE_FLOATS per leaf
    q0: Any       # Float, 4 per leaf: orientation on the tree (stage 0's q_start)
    table: Any    # Float, (6, V, S + 1, TABLE_FLOATS) kernel motion table (:func:`.packing.kernel_table`)


@dataclass
class KernelOut:
    """What the frame kernels write per leaf: the :class:`LeafState` minus ``landed``, which is
    exactly ``landing_time < inf`` (a leaf gets a finite landing time in the branch that lands it,
    and only there), so it is not a kernel output: :func:`.kernels.to_state` makes it a lazy
    expression, evaluated only by a consumer that reads it."""

    position: Any
    orientation: Any
    velocity: Any
    omega: Any         # angular velocity (x, y, z), world
    landing_time: Any


class PackedLeaf:
    """The per-leaf constants of the leaves ``idx``; each group is gathered (one packet per leaf)
    where it is used, so that the gather stays inside the branch that needs it (not cached: a load
    traced inside a symbolic branch or loop must not escape it; repeated gathers are merged)."""

    def __init__(self, pk: PackedStreams, idx):
        import drjit as dr

        self.pk, self.idx, self.n = pk, idx, dr.width(idx)
        self.t_rel = pk.t_rel
        self._air_rows = None

    def in_air(self) -> "PackedLeaf":
        """A view of these leaves whose in-air constants are gathered once, here: made at the top
        of the branch of the released leaves, so the branches nested in it (first step, settling,
        ground) reuse the loads instead of gathering the row again (Dr.Jit merges repeated gathers
        only within one branch)."""
        if self._air_rows is not None:
            return self
        out = PackedLeaf(self.pk, self.idx)
        out._air_rows = self._air()
        return out

    def _air(self):
        import drjit as dr

        if self._air_rows is not None:
            return self._air_rows
        m = backend.current().module
        return dr.gather(m.ArrayXf, self.pk.air, self.idx, shape=(AIR_FLOATS, self.n))

    def stage_row(self, s):
        """The 4 x float4 stage row of stage s (per leaf), as one packet gather of its 64 bytes:
        (B, dw_y), q_body, (u0, record base, Omega_h, dw_z), (dv, dw_x) (:data:`STAGE_VECS`)."""
        import drjit as dr

        m = backend.current().module
        g = dr.gather(m.ArrayXf, self.pk.stage, s * self.n + self.idx, shape=(4 * STAGE_ROW, self.n))
        return tuple(m.Array4f(g[4 * j], g[4 * j + 1], g[4 * j + 2], g[4 * j + 3]) for j in range(STAGE_ROW))

    def tree(self):
        """(anchor x, y, z, sway phase, sway amplitude, release coordinate, release rate, -)."""
        import drjit as dr

        m = backend.current().module
        return dr.gather(m.ArrayXf, self.pk.tree, self.idx, shape=(TREE_FLOATS, self.n))

    @property
    def a(self):
        """(t_release, t_detect, W_I, fall_scale)."""
        g = self._air()
        return (self.t_rel, g[0], g[1], g[2])

    @property
    def ends(self):
        """Seconds after the release at which stages 1..4 end."""
        g = self._air()
        return (g[4], g[5], g[6], g[7])

    @property
    def g(self):
        """(cos psi, sin psi, size x, size y)."""
        g = self._air()
        return (g[8], g[9], g[10], g[11])

    @property
    def r(self):
        """(lift, landing time)."""
        g = self._air()
        return (g[3], g[12])

    @property
    def size(self):
        """(width, length) Array2f, metres."""
        m = backend.current().module
        return m.Array2f(self.g[2], self.g[3])

    def stage_start(self, s):
        """Seconds after the release at which stage s (0..4) starts."""
        import drjit as dr

        e = self.ends
        return dr.select(s == 0, 0.0, dr.select(s == 1, e[0], dr.select(s == 2, e[1], dr.select(s == 3, e[2], e[3]))))

    def stage_of(self, ts):
        """Stage index 0..4: the number of stage ends at or before ts."""
        import drjit as dr

        m = backend.current().module
        s = m.UInt32(0)
        for i in range(N_STAGES - 1):
            s = s + dr.select(ts >= self.ends[i], m.UInt32(1), m.UInt32(0))
        return s


def packed_leaf(pk: PackedStreams, n: int) -> PackedLeaf:
    """The loads of leaves 0..n-1 of ``pk``."""
    import drjit as dr

    m = backend.current().module
    return PackedLeaf(pk, dr.arange(m.UInt32, n))


def table_eval(table, base, u, p: SimParams, accel: bool = False):
    """Record values and cumulative integrals at record position u >= 0 (samples, unbounded).

    Returns (v, C), Array4f each: v linearly interpolated, C = k C(S) + C(i0) + the exact integral
    of the interpolated v from i0 to u (u = k S + i0 + frac). One packet gather of the 64-byte entry
    i0 (:func:`.packing.kernel_table`). With ``accel``, also the rate of change of v (per second).
    """
    import drjit as dr

    m = backend.current().module
    n_s = float(p.n_samples)
    k = dr.floor(u * (1.0 / n_s))
    rem = u - k * n_s
    i0 = dr.minimum(m.UInt32(dr.maximum(rem, 0.0)), p.n_samples - 1)
    frac = rem - m.Float(i0)
    g = dr.gather(m.ArrayXf, table, base + i0, shape=(TABLE_FLOATS, dr.width(u)))
    v0 = m.Array4f(g[0], g[1], g[2], g[3])
    dv = m.Array4f(g[4], g[5], g[6], g[7])
    c0 = m.Array4f(g[8], g[9], g[10], g[11])
    c_loop = m.Array4f(g[12], g[13], g[14], g[15])
    v = dr.fma(m.Array4f(frac), dv, v0)
    c = dr.fma(m.Array4f(k), c_loop, c0) + (frac * (1.0 / p.rate_hz)) * dr.fma(m.Array4f(0.5 * frac), dv, v0)
    if accel:
        return v, c, dv * p.rate_hz
    return v, c

