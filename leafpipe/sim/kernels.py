"""Pure simulation kernels over Dr.Jit arrays: ``(drift state, packed constants, params, t) -> state``.

Closed-form primitive motion (Eq. (5)). The records are played at their physical rate from the
record position ``u = (ts - t_s,i) rate + P_i S`` samples (ts = time since release; the paper's
``(t - t_s) / T_i`` would stretch a record over a whole stage, so T_i only sets when stage i switches,
at ``t_release + (T_1 + ... + T_i) fall_time_s``). Every record is stored with its cumulative
integrals ``C(u) = (X, Y, Z, Theta)(u)`` (:func:`.streams.motion_table`, the exact integral of the
linearly interpolated velocity), so a leaf's primitive displacement in stage i is
``fall_scale R(psi) (C(u) - C(u_start,i))`` and its flutter angle ``Theta(u) - Theta(u_start,i)``,
exact at any time: no substeps, no quaternion integration. The stage-start positions and
orientations are derived once per leaf (:func:`build_packed`); the orientation in stage i is
``rot(axis(t), Delta Theta) * q_start,i`` with the flutter axis local z (planar primitives) or, for
TH/PS, the horizontal axis perpendicular to the primitive's horizontal velocity.

Wind (Eqs. (6)-(7)) is the only stepped term: V = V_T + V_W(t, x) W_I d adds a drift D along the
horizontal wind direction d, ``dD/dt = W_I V_W(t, x_T(t) + D)``, integrated with the explicit
midpoint rule on the absolute grid ``t_k = k wind_dt_s``. The drift state per leaf is (D, f) with
f = W_I V_W at the grid point (the wind part of the velocity, and the midpoint's predictor slope).

Ground contact does not depend on the wind (the wind is horizontal), so it is found once per leaf
at set-up (:func:`landing_search`): the first point ``j dt_s`` of the contact grid at which the
lowest quad vertex is at or below the ground; the landing time is interpolated between the grid
points on the lowest-vertex height. A landed leaf keeps its drift and its pose at that grid point,
then turns flat (normal -> +-Y, whichever is closer) at a constant rate, reaching flat at
landing_time + settle_time_s, its lowest vertex kept ``lift`` above the ground; then it stays.

:func:`advance` runs wind steps k0 -> k1 in ONE kernel (a symbolic ``dr.while_loop`` with k0/k1
opaque) and builds the output :class:`LeafState` at k1 in the same kernel (its :class:`KernelOut`
part; the angular velocity's zero y component and ``landed`` stay lazy), so the state at grid
point k is bit-identical however the interval was chunked and a new frame never recompiles.
:func:`partial_step` does one step of length ``h < wind_dt_s`` for sub-frame times (opaque t: one
kernel for every offset). Both are ``dr.freeze``-recorded, so a frame replays its kernel without
re-tracing.

CPU layout (LLVM): leaves are sorted by release time and a leaf still on the tree takes its own
branch (``dr.if_stmt``, whole SIMD packets skip the rest): its drift state stays zero and it reads
only its tree constants; a released leaf reads its in-air constants and stage packet. The
constants are interleaved per group and packet-gathered inside the branch that reads them (arrays
used directly are loaded for every leaf), and every buffer a kernel gathers from is made by a
kernel (:func:`upload`): arrays made from numpy memory get per-lane gathers instead of packet loads.
Every simulation kernel is compiled at 16 lanes (:data:`SIM_WIDTH`, :class:`.backend.llvm_packet_width`):
Dr.Jit writes kernel outputs with non-temporal stores, and at 8 lanes (half a cache line) the frame
kernel's 17 output streams overflow the write-combining buffers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from leafpipe import backend
from leafpipe.sim.streams import N_STAGES, SWAY_HZ, SWAY_VERTICAL, LeafState

# Eq. (6) constants, as printed.
W_A = (0.6, 2.4, 0.2, 0.4, 0.35)     # 0.6 F cos(2.4 + 0.2 t + x) sin(0.4 + 0.35 t + x)
W_B = (0.7, 0.3, 0.1, 1.2, 0.35)     # 0.7 F cos(0.3 + 0.1 t + x) sin(1.2 + 0.35 x)
GUST_FREQ = (1.0, 1.618, 2.618)      # gust harmonics: frequency multipliers of frequency_hz
GUST_WAVE = (1.0, 0.618, 0.382)      # wavelength multipliers of wavelength_m
GUST_WEIGHT = (0.6, 0.3, 0.1)        # amplitude shares (sum 1: |gust| <= amplitude)
AXIS_EPS = 1e-6                      # |v_h| below which a helical stage uses the local z axis
SEARCH_BITS = 20                     # landing search horizon: 2^20 contact steps after release
SCAN_MAX = 1 << 14                   # contact steps scanned past the bounding-height crossing
SIM_WIDTH = 16                       # LLVM packet width of the frame kernels (backend.llvm_packet_width)

# Per-leaf constants, grouped by who reads them. The release time is its own array (every leaf
# reads it: it picks the branch); the rest is interleaved per leaf and packet-gathered inside the
# branch that needs it, so a leaf on the tree never touches the in-air constants and vice versa
# (inputs used outside a branch are loaded for every leaf).
AIR_FLOATS = 16    # 0 t_detect 1 W_I 2 fall_scale 3 lift 4-7 stage ends 1..4 8 cos psi 9 sin psi
#                    10-11 size 12 landing time 13-15 -
TREE_FLOATS = 8    # 0-2 anchor 3 sway phase 4 sway amplitude 5-6 along-wind primitive coordinate and
#                    rate at the release 7 -; and the tree orientation q0 (4 floats, its own buffer)
STAGE_VECS = 3     # per stage: 0 (B_x, B_y, B_z, Theta_start) 1 q_start (xyzw) 2 (u0, record base, helical, 0)
STAGE_ROW = 3      # stage-major (plane s holds every leaf's stage s), so a frame streams one 48-byte row
#                    per leaf rather than touching all five (padding rows to 64 bytes cost 80 MB at 1M)
TABLE_FLOATS = 16  # per table entry: v_n, v_(n+1) - v_n, C(n) = (X, Y, Z, Theta)(n), C(S)


@dataclass(frozen=True)
class SimParams:
    """Shot-wide constants baked into the kernels as literals (same shot -> same kernel)."""

    dt: float                            # contact grid step (simulation.dt_s)
    fall_time: float
    rate_hz: float
    n_samples: int
    wind_dir: tuple[float, float]        # horizontal unit (x, z)
    wind_strength: float                 # F_W
    wind_base: float                     # Eq. (6) constant (0.5 in the paper)
    gust_amp: float
    gust_omega: tuple[float, ...] = field(default=())   # rad/s per harmonic
    gust_k: tuple[float, ...] = field(default=())       # rad/m per harmonic
    gust_phase: tuple[float, ...] = field(default=())   # rad per harmonic (from the shot seed)
    ground: float = 0.0
    settle_time: float = 0.35
    wind_dt: float = 1.0 / 24.0          # wind-drift grid step (simulation.wind_dt_s)

    @staticmethod
    def from_shot(shot, dataset, gust_phases=(0.0, 0.0, 0.0)) -> "SimParams":
        w = shot.wind
        dx, dz = float(w.direction[0]), float(w.direction[2])
        norm = math.hypot(dx, dz)
        g = w.gust
        return SimParams(
            dt=float(shot.simulation.dt_s), fall_time=float(shot.simulation.fall_time_s),
            rate_hz=float(dataset.rate_hz), n_samples=int(dataset.samples.shape[2]),
            wind_dir=(dx / norm, dz / norm), wind_strength=float(w.strength),
            wind_base=float(w.base_speed_mps), gust_amp=float(g.amplitude),
            gust_omega=tuple(2 * math.pi * g.frequency_hz * f for f in GUST_FREQ),
            gust_k=tuple(2 * math.pi / (g.wavelength_m * f) for f in GUST_WAVE),
            gust_phase=tuple(float(p) for p in gust_phases),
            ground=float(shot.ground.height), settle_time=float(shot.ground.settle_time_s),
            wind_dt=float(shot.simulation.wind_dt_s))


@dataclass
class PackedStreams:
    """The per-frame kernel's inputs, interleaved so each group is one vector load per leaf."""

    t_rel: Any    # Float release time (N)
    air: Any      # Float, AIR_FLOATS per leaf
    stage: Any    # Float, N_STAGES planes of N rows of 4 * STAGE_ROW floats
    tree: Any     # Float, TREE_FLOATS per leaf
    q0: Any       # Float, 4 per leaf: orientation on the tree (stage 0's q_start)
    table: Any    # Float, (6, V, S + 1, TABLE_FLOATS) kernel motion table (:func:`kernel_table`)


@dataclass
class DriftState:
    """Wind drift of N leaves at a grid point: D (m along the wind), f = W_I V_W (m/s) there, and
    the primitive motion's along-wind coordinate and rate there (for the next step's midpoint).
    Zero for a leaf still on the tree (its step of release derives its start values)."""

    drift: Any
    slope: Any
    prim_x: Any
    prim_rate: Any


@dataclass
class KernelOut:
    """What the frame kernels write per leaf: the :class:`LeafState` minus its derived fields. The
    angular velocity's y component is zero in every regime (the flutter axis is horizontal) and
    ``landed`` is exactly ``landing_time < inf`` (a leaf gets a finite landing time in the branch
    that lands it, and only there), so neither is a kernel output: :func:`to_state` makes them
    lazy expressions, evaluated only by a consumer that reads them."""

    position: Any
    orientation: Any
    velocity: Any
    omega_xz: Any      # angular velocity (x, z)
    landing_time: Any


def to_state(o: KernelOut) -> LeafState:
    """The :class:`LeafState` of a kernel output (no kernel: the derived fields stay lazy)."""
    import drjit as dr

    m = backend.current().module
    n = dr.width(o.landing_time)
    return LeafState(position=o.position, orientation=o.orientation, velocity=o.velocity,
                     angular_velocity=m.Array3f(o.omega_xz[0], dr.zeros(m.Float, n), o.omega_xz[1]),
                     landed=o.landing_time < math.inf, landing_time=o.landing_time)


# ----------------------------------------------------------------------------- building blocks
def quat_mul(a, b):
    """Hamilton product of Array4f quaternions stored (x, y, z, w)."""
    m = backend.current().module
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return m.Array4f(aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz)


def half_extent_y(q, size):
    """Height of the quad's centre above its lowest vertex: |Tan.y| sx/2 + |Lup.y| sy/2."""
    import drjit as dr

    x, y, z, w = q
    tan_y = 2.0 * (x * y + w * z)
    lup_y = 2.0 * (w * x - y * z)
    return 0.5 * (dr.abs(tan_y) * size[0] + dr.abs(lup_y) * size[1])


# sin on [-pi/2, pi/2]: r + r^3 P(r^2), an iteratively reweighted least-squares (near-minimax) fit;
# float32 error <= 1e-7 absolute after the reduction below (checked for |x| <= 200 rad, the wind's
# arguments are tens of rad); pi split in two float32 parts (Cody-Waite).
SIN_POLY = (-0.16666656732559204, 0.008333009667694569, -0.00019806131604127586, 2.599123035906814e-06)
PI_HI, PI_LO = 3.1415927410125732, -8.742277657347586e-08


def sin_wind(x):
    """sin(x) for the wind terms: one odd polynomial after reducing by the nearest multiple of pi
    (about a third of the operations of ``dr.sin``, which evaluates both the sine and the cosine
    polynomial and selects; its 1e-7 error is far below the wind model's)."""
    import drjit as dr

    m = backend.current().module
    k = dr.round(x * (1.0 / math.pi))
    r = dr.fma(k, -PI_HI, x)
    r = dr.fma(k, -PI_LO, r)
    r2 = r * r
    c0, c1, c2, c3 = SIN_POLY
    poly = dr.fma(dr.fma(dr.fma(c3, r2, c2), r2, c1), r2, c0)
    sv = dr.fma(r * r2, poly, r)
    return dr.select((m.Int32(k) & 1) != 0, -sv, sv)


def wind_speed(p: SimParams, t, xw):
    """Eq. (6) (+ optional gust noise) at time t and coordinate xw along the wind direction."""
    import drjit as dr

    fw = p.wind_strength
    a0, a1, a2, a3, a4 = W_A
    b0, b1, b2, b3, b4 = W_B
    # Product to sum, cos A sin B = (sin(A + B) - sin(A - B)) / 2: three sines per leaf instead of
    # two sines and two cosines; the fourth, sin(A - B) of the first product, depends on t only
    # (hoisted out of the per-leaf loop where t is the step's grid time).
    v = (p.wind_base
         + (0.5 * a0 * fw) * (sin_wind(dr.fma(a2 + a4, t, a1 + a3) + 2.0 * xw) - sin_wind(dr.fma(a2 - a4, t, a1 - a3)))
         + (0.5 * b0 * fw) * (sin_wind(dr.fma(b2, t, b1 + b3) + (1.0 + b4) * xw)
                              - sin_wind(dr.fma(b2, t, b1 - b3) + (1.0 - b4) * xw)))
    if p.gust_amp > 0.0:
        for wgt, om, k, ph in zip(GUST_WEIGHT, p.gust_omega, p.gust_k, p.gust_phase):
            v = v + (p.gust_amp * wgt) * sin_wind(om * t - k * xw + ph)
    return v


def kernel_table(table_np):
    """The motion table as the kernels read it: float32 (6, V, S + 1, TABLE_FLOATS), one 64-byte
    entry (one cache line, one packet gather) per sample: ``(v_n, v_(n+1) - v_n, C(n), C(S))``.

    The difference is formed in float32 from the stored float32 values (the same rounding as a
    subtraction in the kernel); the whole-loop integral C(S) of the record is repeated in every entry.
    """
    import numpy as np

    t = np.asarray(table_np, dtype=np.float32)
    v, c = t[..., :4], t[..., 4:]
    dv = np.zeros_like(v)
    dv[:, :, :-1] = v[:, :, 1:] - v[:, :, :-1]
    c_loop = np.broadcast_to(c[:, :, -1:], c.shape)
    return np.ascontiguousarray(np.concatenate([v, dv, c, c_loop], axis=3), dtype=np.float32)


def upload(m, a):
    """A host float32 array as a flat Float made by a kernel (a scatter): unlike an array made from
    numpy memory, it gets packet (vector) gathers on the LLVM backend."""
    import drjit as dr
    import numpy as np

    flat = np.ascontiguousarray(a, dtype=np.float32).ravel()
    out = dr.zeros(m.Float, flat.size)
    dr.scatter(out, m.Float(flat), dr.arange(m.UInt32, flat.size))
    dr.eval(out)
    return out


def table_eval(table, base, u, p: SimParams):
    """Record values and cumulative integrals at record position u >= 0 (samples, unbounded).

    Returns (v, C), Array4f each: v linearly interpolated, C = k C(S) + C(i0) + the exact integral
    of the interpolated v from i0 to u (u = k S + i0 + frac). One packet gather of the 64-byte entry
    i0 (:func:`kernel_table`).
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
    return v, c


def _to_world(ch, sh, fs, x, y, z):
    """Local primitive frame -> world: fall-speed scale, then the heading rotation about +Y."""
    lx, ly, lz = fs * x, fs * y, fs * z
    return ch * lx + sh * lz, ly, ch * lz - sh * lx


def _flutter_axis(ch, sh, fs, v, helical):
    """World flutter axis: local z, or (TH/PS) horizontal, perpendicular to the primitive's velocity."""
    import drjit as dr

    rx, rz = v[0] * fs, v[2] * fs
    vh2 = rx * rx + rz * rz
    use_perp = helical & (vh2 > AXIS_EPS * AXIS_EPS)
    inv = dr.rsqrt(dr.select(use_perp, vh2, 1.0))
    ax_l = dr.select(use_perp, -rz * inv, 0.0)
    az_l = dr.select(use_perp, rx * inv, 1.0)
    return ch * ax_l + sh * az_l, ch * az_l - sh * ax_l


def _axis_angle(ax, az, angle):
    """Quaternion of a rotation by angle about the horizontal unit axis (ax, 0, az)."""
    import drjit as dr

    m = backend.current().module
    s, c = dr.sincos(0.5 * angle)
    return m.Array4f(ax * s, 0.0, az * s, c)


# ----------------------------------------------------------------------------- per-leaf loads
class _Leaf:
    """The per-leaf constants of the leaves ``idx``; each group is gathered (one packet per leaf)
    where it is used, so that the gather stays inside the branch that needs it (not cached: a load
    traced inside a symbolic branch or loop must not escape it; repeated gathers are merged)."""

    def __init__(self, pk: PackedStreams, idx):
        import drjit as dr

        self.pk, self.idx, self.n = pk, idx, dr.width(idx)
        self.t_rel = pk.t_rel

    def _air(self):
        import drjit as dr

        m = backend.current().module
        return dr.gather(m.ArrayXf, self.pk.air, self.idx, shape=(AIR_FLOATS, self.n))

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
        m = backend.current().module
        return m.Array2f(self.g[2], self.g[3])

    def stage_of(self, ts):
        """Stage index 0..4: the number of stage ends at or before ts."""
        import drjit as dr

        m = backend.current().module
        s = m.UInt32(0)
        for i in range(N_STAGES - 1):
            s = s + dr.select(ts >= self.ends[i], m.UInt32(1), m.UInt32(0))
        return s


def primitive_pose(lf: _Leaf, p: SimParams, t, full: bool = True):
    """Eq. (5) in closed form at time t (in the air, without the wind drift).

    Returns (position, primitive velocity) as (x, y, z) tuples if not ``full``, else (position,
    orientation Array4f, primitive velocity, angular velocity (x, y, z)).
    """
    import drjit as dr

    m = backend.current().module
    ts = t - lf.t_rel
    s = lf.stage_of(ts)
    sv = (s * lf.n + lf.idx) * STAGE_ROW
    b = dr.gather(m.Array4f, lf.pk.stage, sv)
    rec = dr.gather(m.Array4f, lf.pk.stage, sv + 2)
    v, c = table_eval(lf.pk.table, m.UInt32(rec[1]), dr.fma(ts, p.rate_hz, rec[0]), p)
    fs, ch, sh = lf.a[3], lf.g[0], lf.g[1]
    wx, wy, wz = _to_world(ch, sh, fs, c[0], c[1], c[2])
    pos = (b[0] + wx, b[1] + wy, b[2] + wz)
    vel = _to_world(ch, sh, fs, v[0], v[1], v[2])
    if not full:
        return pos, vel
    q_start = dr.gather(m.Array4f, lf.pk.stage, sv + 1)
    ax, az = _flutter_axis(ch, sh, fs, v, rec[2] > 0.5)
    q = quat_mul(_axis_angle(ax, az, c[3] - b[3]), q_start)
    omega = (ax * v[3], dr.zeros(m.Float, dr.width(v[3])), az * v[3])
    return pos, q, vel, omega


def stage_record(pk: PackedStreams, p: SimParams, n: int, ts):
    """Eq. (5) lookup alone: the record value (v_x, v_y, v_z, w) of each leaf's stage at ts seconds
    after its release (stage i from ts >= the end of stage i-1), linearly interpolated."""
    import drjit as dr

    m = backend.current().module
    lf = _leaf(pk, n)
    sv = (lf.stage_of(ts) * lf.n + lf.idx) * STAGE_ROW
    rec = dr.gather(m.Array4f, pk.stage, sv + 2)
    return table_eval(pk.table, m.UInt32(rec[1]), dr.fma(ts, p.rate_hz, rec[0]), p)[0]


def _hang_pose(lf: _Leaf, p: SimParams, t):
    """A leaf still on the tree: anchor + smooth periodic sway (horizontal along the wind, vertical
    bob at twice the frequency); its velocity the sway's derivative."""
    import drjit as dr

    m = backend.current().module
    dx, dz = p.wind_dir
    ws = 2.0 * math.pi * SWAY_HZ
    a = lf.tree()
    s_sw, c_sw = dr.sincos(ws * t + a[3])
    amp = a[4]
    pos = m.Array3f(a[0] + amp * s_sw * dx, a[1] + (amp * SWAY_VERTICAL) * (2.0 * s_sw * c_sw),
                    a[2] + amp * s_sw * dz)
    vel = m.Array3f(amp * ws * c_sw * dx, (amp * SWAY_VERTICAL * 2.0 * ws) * (c_sw * c_sw - s_sw * s_sw),
                    amp * ws * c_sw * dz)
    return pos, vel


def _xw(p: SimParams, pos):
    dx, dz = p.wind_dir
    return pos[0] * dx + pos[2] * dz


# ----------------------------------------------------------------------------- wind step + output
def _air_step(lf: _Leaf, p: SimParams, t_k, t_end, st: DriftState, full: bool):
    """Eqs. (6)-(7) for a leaf released before t_end: drift state from grid time t_k to t_end, by
    the explicit midpoint rule over the part [t0, t1] of the step the leaf spends in the air
    (t0 = max(t_k, release), t1 = min(t_end, detection)); the slope at t_end is W_I V_W there.

    The along-wind primitive coordinate at the midpoint is the cubic Hermite interpolation of its
    values and rates at t0 and t1 (error h^4 |x^(4)| / 384: micrometres at 1/24 s; a leaf on the
    tree carries its values at the release). Returns (DriftState at t_end, primitive pose at t1).
    """
    import drjit as dr

    m = backend.current().module
    t_rel, t_det, wi = lf.a[0], lf.a[1], lf.a[2]

    def f_first(s):
        # Released in this step: a leaf on the tree carries a zero drift state (:func:`_hang_step`);
        # the step starts from the wind slope at the hanging position at t_k and the primitive's
        # coordinate and rate at the release.
        tr = lf.tree()
        f0 = wi * wind_speed(p, t_k, _xw(p, _hang_pose(lf, p, t_k)[0]))
        return DriftState(drift=m.Float(s.drift), slope=f0, prim_x=m.Float(tr[5]), prim_rate=m.Float(tr[6]))

    def f_keep(s):
        return s

    st = dr_if(t_rel >= t_k, f_first, f_keep, st, "first_air")
    t0 = dr.maximum(t_k, t_rel)
    t1 = dr.minimum(t_end, t_det)
    h = t1 - t0
    air = h > 0.0
    pose = primitive_pose(lf, p, t1, full=full)
    pos, vel = (pose[0], pose[2]) if full else pose
    x1, u1 = _xw(p, pos), _xw(p, vel)
    xm = dr.fma(0.125 * h, st.prim_rate - u1, 0.5 * (st.prim_x + x1))
    tm = dr.fma(0.5, h, t0)
    fm = wi * wind_speed(p, tm, xm + dr.fma(0.5 * h, st.slope, st.drift))
    d1 = dr.select(air, dr.fma(h, fm, st.drift), st.drift)
    f1 = wi * wind_speed(p, t_end, x1 + d1)
    return DriftState(drift=d1, slope=dr.select(t_end >= t_det, 0.0, f1), prim_x=x1, prim_rate=u1), pose


def _hang_step(lf: _Leaf, p: SimParams, t_end, st: DriftState) -> DriftState:
    """The drift state at t_end of a leaf still on the tree then: unchanged (zero). The step in which
    the leaf is released starts from the values a hanging leaf has at its grid point (the wind
    slope at the hanging position, the primitive's coordinate and rate at the release), so
    nothing is evaluated for a leaf on the tree."""
    return st


def drift_step(lf: _Leaf, p: SimParams, t_k, t_end, st: DriftState) -> DriftState:
    """Eqs. (6)-(7): the drift state from grid time t_k to t_end (``t_end - t_k <= wind_dt``).

    Leaves still on the tree at t_end take :func:`_hang_step` under ``dr.if_stmt``: the leaves are
    sorted by release time, so whole SIMD packets skip the primitive pose and the midpoint wind.
    Either branch gives the values the other would compute for that leaf (bit for bit).
    """
    return dr_if(lf.t_rel >= t_end, lambda s: _hang_step(lf, p, t_end, s),
                 lambda s: _air_step(lf, p, t_k, t_end, s, full=False)[0], st, "hang_step")


def step_state(lf: _Leaf, p: SimParams, t_k, t_end, st: DriftState):
    """(DriftState, KernelOut) at t_end from the drift state at grid time t_k: one step and the
    output state, with the leaves still on the tree at t_end on their own (cheap) branch."""
    def f_hang(s):
        return _hang_step(lf, p, t_end, s), tree_state(lf, p, t_end)

    def f_air(s):
        out, pose = _air_step(lf, p, t_k, t_end, s, full=True)
        return out, leaf_state(lf, p, t_end, out, pose)

    return dr_if(lf.t_rel >= t_end, f_hang, f_air, st, "hang_state")


def dr_if(cond, f_true, f_false, arg, label: str):
    """``dr.if_stmt`` on one PyTree argument."""
    import drjit as dr

    return dr.if_stmt((arg,), cond, f_true, f_false, label=label)


def tree_state(lf: _Leaf, p: SimParams, t) -> KernelOut:
    """The output state of a leaf still on the tree at t: hanging pose, initial orientation."""
    import drjit as dr

    m = backend.current().module
    h_pos, h_vel = _hang_pose(lf, p, t)
    q0 = dr.gather(m.Array4f, lf.pk.q0, lf.idx)
    zero2 = m.Array2f(dr.zeros(m.Float, lf.n))
    return KernelOut(position=h_pos, orientation=q0, velocity=h_vel, omega_xz=zero2,
                     landing_time=dr.full(m.Float, math.inf, lf.n))


def leaf_state(lf: _Leaf, p: SimParams, t, st: DriftState, pose) -> KernelOut:
    """The output state at time t of a leaf released before t (:func:`tree_state` otherwise) from
    the drift state and the primitive pose at min(t, detection)."""
    import drjit as dr

    m = backend.current().module
    dx, dz = p.wind_dir
    t_rel, t_det = lf.a[0], lf.a[1]
    released = t - t_rel > 0.0
    landed = t >= t_det
    (px, py, pz), q, vel, om = pose
    size = lf.size

    def f_settle(q):
        # Landed: turn flat at a constant rate (a slerp), flat from t_land + settle_time on.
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
        q_set = quat_mul(_axis_angle(-sgn * nz * inv_s, sgn * nx * inv_s, theta * frac), q)
        return q_set * dr.rsqrt(dr.squared_norm(q_set))

    def f_keep(q):
        return m.Array4f(q)

    q = dr.if_stmt((q,), landed, f_settle, f_keep, label="settle")
    # Ground: lowest vertex kept lift above the ground once landed; between contact grid points
    # (sub-frame times) a leaf that reaches the ground is landed there.
    ext = half_extent_y(q, size)
    hit = landed | (released & (py - ext <= p.ground))
    zero3, zero2 = m.Array3f(0.0), m.Array2f(0.0)
    air = KernelOut(position=m.Array3f(dr.fma(st.drift, dx, px), py, dr.fma(st.drift, dz, pz)), orientation=q,
                    velocity=m.Array3f(dr.fma(st.slope, dx, vel[0]), vel[1], dr.fma(st.slope, dz, vel[2])),
                    omega_xz=m.Array2f(om[0], om[2]),
                    landing_time=dr.full(m.Float, math.inf, dr.width(t_rel)))

    def f_ground(s):
        r = lf.r
        return KernelOut(position=m.Array3f(s.position[0], p.ground + ext + r[0], s.position[2]),
                         orientation=s.orientation, velocity=zero3, omega_xz=zero2,
                         landing_time=dr.minimum(r[1], t))

    def f_keep_state(s):
        return s

    return dr.if_stmt((air,), hit, f_ground, f_keep_state, label="ground")


# ----------------------------------------------------------------------------- drivers
def _leaf(pk: PackedStreams, n: int):
    import drjit as dr

    m = backend.current().module
    return _Leaf(pk, dr.arange(m.UInt32, n))


_FROZEN: dict = {}


def _frozen(fn):
    """``dr.freeze(fn)``, made on first use (not at import): a frame replays the recorded kernel
    launch instead of re-tracing ~2000 operations in Python (milliseconds per frame). The step
    indices and times are passed as opaque arrays, so every frame replays the same recording."""
    import drjit as dr

    f = _FROZEN.get(fn.__name__)
    if f is None:
        f = _FROZEN[fn.__name__] = dr.freeze(fn, warn_after=1000)
    return f


def _advance(st: DriftState, pk: PackedStreams, p: SimParams, n: int, k, k_last):
    import drjit as dr

    m = backend.current().module
    lf = _leaf(pk, n)

    def cond(k, s):
        return k < k_last

    def body(k, s):
        t_k = m.Float(k) * p.wind_dt
        k = k + 1
        return k, drift_step(lf, p, t_k, m.Float(k) * p.wind_dt, s)

    k, st = dr.while_loop((k, st), cond, body, labels=("k", "drift"), label="leafpipe.sim.advance")
    t_end = m.Float(k + 1) * p.wind_dt
    out, state = step_state(lf, p, m.Float(k) * p.wind_dt, t_end, st)
    dr.eval(out, state)
    return out, state


def advance(st: DriftState, pk: PackedStreams, p: SimParams, n: int, k0: int, k1: int):
    """Wind steps k0 -> k1 (t_k = k wind_dt) and the output state at k1, in one kernel (evaluated).
    The last step is outside the loop so that its primitive pose is also the output's."""
    import drjit as dr

    m = backend.current().module
    with backend.llvm_packet_width(SIM_WIDTH):
        out, o = _frozen(_advance)(st, pk, p, n, dr.opaque(m.UInt32, k0), dr.opaque(m.UInt32, k1 - 1))
    return out, to_state(o)


def _partial(st: DriftState, pk: PackedStreams, p: SimParams, n: int, k, t):
    import drjit as dr

    m = backend.current().module
    out = step_state(_leaf(pk, n), p, m.Float(k) * p.wind_dt, t, st)[1]
    dr.eval(out)
    return out


def partial_step(st: DriftState, pk: PackedStreams, p: SimParams, n: int, k: int, t: float) -> LeafState:
    """The output state at t (between grid points k and k + 1) from the drift state at k; evaluated."""
    import drjit as dr

    m = backend.current().module
    with backend.llvm_packet_width(SIM_WIDTH):
        return to_state(_frozen(_partial)(st, pk, p, n, dr.opaque(m.UInt32, k), dr.opaque(m.Float, t)))


def initial(pk: PackedStreams, p: SimParams, n: int):
    """(DriftState, LeafState) at t = 0 (grid point 0): every leaf hanging (or just released)."""
    import drjit as dr

    m = backend.current().module
    with backend.llvm_packet_width(SIM_WIDTH):
        lf = _leaf(pk, n)
        t0 = dr.opaque(m.Float, 0.0)
        zero = dr.zeros(m.Float, n)
        s, out = step_state(lf, p, t0, t0, DriftState(drift=zero, slope=zero, prim_x=zero, prim_rate=zero))
        dr.make_opaque(s)
        dr.eval(s, out)
    return s, to_state(out)


# ----------------------------------------------------------------------------- set-up
def _scatter_vecs(m, buf, idx, stride_vecs, offset_vec, vec):
    import drjit as dr

    for j in range(4):
        dr.scatter(buf, vec[j], (idx * stride_vecs + offset_vec) * 4 + j)


def build_packed(cons, traj, geo, q0, table_np, p: SimParams, n: int) -> PackedStreams:
    """:func:`_build_packed` at the frame kernels' packet width (every simulation kernel runs at one
    width: LLVM picks other instructions for some operations at another width)."""
    with backend.llvm_packet_width(SIM_WIDTH):
        return _build_packed(cons, traj, geo, q0, table_np, p, n)


def _build_packed(cons, traj, geo, q0, table_np, p: SimParams, n: int) -> PackedStreams:
    """Interleave the per-leaf constants and derive the stage-start positions and orientations.

    Stage i starts at the end of stage i-1 (position and orientation continuous): B_i is chosen so
    that ``B_i + fall_scale R(psi) C(u)`` is the leaf's position in stage i.
    """
    import drjit as dr

    from leafpipe.sim.streams import N_STAGES as NS

    m = backend.current().module
    idx = dr.arange(m.UInt32, n)
    table = upload(m, kernel_table(table_np))
    n_var = int(table_np.shape[1])
    fs, ch, sh = cons.fall_scale, cons.heading[0], cons.heading[1]
    rel = cons.release_time
    # Position at release: the hanging position then.
    dx, dz = p.wind_dir
    ws = 2.0 * math.pi * SWAY_HZ
    s_sw, c_sw = dr.sincos(ws * rel + cons.sway_phase)
    amp = cons.sway_amp
    a = cons.anchor
    pos = (a[0] + amp * s_sw * dx, a[1] + (amp * SWAY_VERTICAL) * (2.0 * s_sw * c_sw), a[2] + amp * s_sw * dz)
    q = m.Array4f(q0)
    q_tree = q
    stage = dr.zeros(m.Float, n * NS * STAGE_ROW * 4)
    for i in range(NS):
        base = (traj.labels[i] * n_var + traj.variants[i]) * (p.n_samples + 1)
        u_off = traj.rec_offset[i]
        ts0 = m.Float(0.0) if i == 0 else traj.stage_end[i - 1]
        _, c0 = table_eval(table, base, dr.fma(ts0, p.rate_hz, u_off), p)
        w0 = _to_world(ch, sh, fs, c0[0], c0[1], c0[2])
        b = m.Array4f(pos[0] - w0[0], pos[1] - w0[1], pos[2] - w0[2], c0[3])
        hel = m.Float(dr.select(((traj.helical >> i) & 1) != 0, 1.0, 0.0))
        sv = i * n + idx
        _scatter_vecs(m, stage, sv, STAGE_ROW, 0, b)
        _scatter_vecs(m, stage, sv, STAGE_ROW, 1, q)
        _scatter_vecs(m, stage, sv, STAGE_ROW, 2, m.Array4f(u_off, m.Float(base), hel, 0.0))
        if i < NS - 1:
            v1, c1 = table_eval(table, base, dr.fma(traj.stage_end[i], p.rate_hz, u_off), p)
            w1 = _to_world(ch, sh, fs, c1[0], c1[1], c1[2])
            pos = (b[0] + w1[0], b[1] + w1[1], b[2] + w1[2])
            ax, az = _flutter_axis(ch, sh, fs, v1, hel > 0.5)
            q = quat_mul(_axis_angle(ax, az, c1[3] - b[3]), q)
            q = q * dr.rsqrt(dr.squared_norm(q))
        dr.eval(stage, pos, q)
    ends = traj.stage_end
    inf = dr.full(m.Float, math.inf, n)

    def interleave(w, cols):
        buf = dr.zeros(m.Float, n * w)
        for j, c in enumerate(cols):
            if c is not None:
                dr.scatter(buf, c, idx * w + j)
        dr.eval(buf)
        return buf

    rel = m.Float(rel)
    dr.eval(rel)
    air = interleave(AIR_FLOATS, [inf, cons.wind_i, fs, cons.lift, ends[0], ends[1], ends[2], ends[3],
                                  ch, sh, geo.size[0], geo.size[1], inf, None, None, None])
    tree = interleave(TREE_FLOATS, [a[0], a[1], a[2], cons.sway_phase, amp, None, None, None])
    q_tree = interleave(4, list(q_tree))
    pk = PackedStreams(t_rel=rel, air=air, stage=stage, tree=tree, table=table, q0=q_tree)
    t_det, t_land = landing_search(pk, p, n)
    dr.scatter(air, t_det, idx * AIR_FLOATS + 0)
    dr.scatter(air, t_land, idx * AIR_FLOATS + 12)
    dr.eval(air)
    # The primitive's along-wind coordinate and rate at the release (the same traced code as in the
    # frame kernels, so the same bits): the first air step of a leaf starts from them.
    r_pos, r_vel = primitive_pose(_leaf(pk, n), p, rel, full=False)
    dr.scatter(tree, _xw(p, r_pos), idx * TREE_FLOATS + 5)
    dr.scatter(tree, _xw(p, r_vel), idx * TREE_FLOATS + 6)
    dr.eval(tree)
    return pk


def _low(lf: _Leaf, p: SimParams, t):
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
    lf = _leaf(pk, n)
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
