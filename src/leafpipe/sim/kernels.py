"""Pure simulation kernels over Dr.Jit arrays: ``(state, constants, params, t) -> state``.

One step from ``t_new - h`` to ``t_new`` (the paper's Sec. 5 compute shader, per leaf):

1. Eq. (5): stage i from the time since release ``ts``; sample primitive L_i (variant v_i) at record
   position ``u = (ts - t_s,i) / R + P_i`` (R = the record's duration, periodic, linear
   interpolation), giving V_T and the scalar rate w.
2. Eq. (6)/(7): add the wind ``V_W(t, x) W_I`` along the horizontal wind direction.
3. Integrate: velocity first (at the new time, old position), then position with it (semi-implicit
   Euler); orientation by the exact axis-angle increment of Omega over the step.
4. Ground: a leaf whose lowest quad vertex reaches the ground lands (landing time interpolated in
   the step), stops, settles flat over ``settle_time_s`` and stays.

Reading of Eq. (5): the paper divides ``t - t_s`` by T_i, which would stretch a record over the
whole stage (and make a 1-3 Hz flutter slower for longer stages). The records loop seamlessly, so we
play them at their physical rate: ``u = (t - t_s) / R + P_i`` with R = S / rate_hz; T_i only sets
when the stage switches (at ``t_release + (T_1 + ... + T_i) * fall_time_s``).

Time is an absolute grid ``t_k = k * dt_s`` from the shot start: :func:`advance` runs steps
k0 -> k1 in ONE kernel (a symbolic ``dr.while_loop`` whose body is the same compiled code for
every step, with k0/k1 opaque), so the state at grid point k is bit-identical however the
interval was chunked, and a new frame never recompiles. :func:`partial_step` does one step of
length ``h < dt`` for sub-frame times (opaque t and h: one kernel for every offset).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .. import backend
from .streams import SWAY_HZ, SWAY_VERTICAL, LeafState

# Eq. (6) constants, as printed.
W_A = (0.6, 2.4, 0.2, 0.4, 0.35)     # 0.6 F cos(2.4 + 0.2 t + x) sin(0.4 + 0.35 t + x)
W_B = (0.7, 0.3, 0.1, 1.2, 0.35)     # 0.7 F cos(0.3 + 0.1 t + x) sin(1.2 + 0.35 x)
GUST_FREQ = (1.0, 1.618, 2.618)      # gust harmonics: frequency multipliers of frequency_hz
GUST_WAVE = (1.0, 0.618, 0.382)      # wavelength multipliers of wavelength_m
GUST_WEIGHT = (0.6, 0.3, 0.1)        # amplitude shares (sum 1: |gust| <= amplitude)
AXIS_EPS = 1e-6                      # |v_h| below which a helical stage uses the local z axis


@dataclass(frozen=True)
class SimParams:
    """Shot-wide constants baked into the kernels as literals (same shot -> same kernel)."""

    dt: float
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
            ground=float(shot.ground.height), settle_time=float(shot.ground.settle_time_s))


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


def wind_speed(p: SimParams, t, xw):
    """Eq. (6) (+ optional gust noise) at time t and coordinate xw along the wind direction."""
    import drjit as dr

    fw = p.wind_strength
    a0, a1, a2, a3, a4 = W_A
    b0, b1, b2, b3, b4 = W_B
    v = (p.wind_base
         + (a0 * fw) * dr.cos(a1 + a2 * t + xw) * dr.sin(a3 + a4 * t + xw)
         + (b0 * fw) * dr.cos(b1 + b2 * t + xw) * dr.sin(b3 + b4 * xw))
    if p.gust_amp > 0.0:
        for wgt, om, k, ph in zip(GUST_WEIGHT, p.gust_omega, p.gust_k, p.gust_phase):
            v = v + (p.gust_amp * wgt) * dr.sin(om * t - k * xw + ph)
    return v


# ----------------------------------------------------------------------------- one step
def _record(c, traj, data, p: SimParams, ts):
    """Eq. (5): (record value (vx, vy, vz, w) at the leaf's stage and position, helical flag)."""
    import drjit as dr

    m = backend.current().module
    # Stage i switches at t_release + (T_1 + ... + T_i) fall_time; after stage 5 ends it stays.
    base, off, hel = traj.rec_base[0], traj.rec_offset[0], traj.helical & 1
    for i in range(1, 5):
        later = ts >= traj.stage_end[i - 1]
        base = dr.select(later, traj.rec_base[i], base)
        off = dr.select(later, traj.rec_offset[i], off)
        hel = dr.select(later, (traj.helical >> i) & 1, hel)
    # Record position u = (ts - t_s,i) rate + P_i S samples (periodic), linear interpolation.
    n_s = float(p.n_samples)
    u = dr.fma(ts, p.rate_hz, off)
    u = u - n_s * dr.floor(u * (1.0 / n_s))
    i0 = dr.minimum(m.UInt32(u), p.n_samples - 1)
    frac = u - m.Float(i0)
    i1 = dr.select(i0 + 1 >= p.n_samples, m.UInt32(0), i0 + 1)
    r0 = dr.gather(m.Array4f, data, base + i0)
    r1 = dr.gather(m.Array4f, data, base + i1)
    return dr.fma(m.Array4f(frac), r1 - r0, r0), hel


def _move(st: LeafState, c, traj, size, data, p: SimParams, t_new, ts, h_eff) -> LeafState:
    """A leaf in the air: Eqs. (5)-(7), semi-implicit Euler, exact rotation, ground contact."""
    import drjit as dr

    m = backend.current().module
    dx, dz = p.wind_dir
    rec, hel = _record(c, traj, data, p, ts)

    # Heading rotation about +Y and fall-speed scale: V_T. Flutter axis: local z (planar
    # primitives), or for TH/PS the horizontal axis perpendicular to the primitive's horizontal
    # velocity (local z if that velocity vanishes).
    ch, sh = c.heading[0], c.heading[1]
    rx, ry, rz = rec[0] * c.fall_scale, rec[1] * c.fall_scale, rec[2] * c.fall_scale
    vh2 = rx * rx + rz * rz
    use_perp = (hel != 0) & (vh2 > AXIS_EPS * AXIS_EPS)
    inv = dr.rsqrt(dr.select(use_perp, vh2, 1.0))
    ax_l = dr.select(use_perp, -rz * inv, 0.0)
    az_l = dr.select(use_perp, rx * inv, 1.0)

    # Eqs. (6)-(7): V = V_T + V_W W_I along the wind (evaluated at the new time, old position);
    # Omega = w * flutter axis.
    pos = st.position
    vw = wind_speed(p, t_new, pos[0] * dx + pos[2] * dz) * c.wind_i
    v = m.Array3f(ch * rx + sh * rz + vw * dx, ry, ch * rz - sh * rx + vw * dz)
    axis = m.Array3f(ch * ax_l + sh * az_l, 0.0, ch * az_l - sh * ax_l)
    w = rec[3]

    # Orientation: exact axis-angle increment over the moving part of the step.
    q = st.orientation
    s_half, c_half = dr.sincos((0.5 * h_eff) * w)
    q_new = quat_mul(m.Array4f(axis[0] * s_half, 0.0, axis[2] * s_half, c_half), q)
    q_new = q_new * dr.rsqrt(dr.squared_norm(q_new))
    p_new = dr.fma(m.Array3f(h_eff), v, pos)

    # Ground: the lowest vertex reached the ground -> land (time interpolated on the lowest
    # vertex height), rest with that vertex just above the ground, stop.
    ext_new = half_extent_y(q_new, size)
    low_new = p_new[1] - ext_new
    hit = low_new <= p.ground
    low_old = pos[1] - half_extent_y(q, size)
    drop = low_old - low_new
    alpha = dr.select(drop > 0.0, (low_old - p.ground) / dr.select(drop > 0.0, drop, 1.0), 1.0)
    alpha = dr.minimum(dr.maximum(alpha, 0.0), 1.0)
    t_hit = (t_new - h_eff) + alpha * h_eff
    p_new = m.Array3f(p_new[0], dr.select(hit, p.ground + ext_new + c.lift, p_new[1]), p_new[2])
    zero3 = m.Array3f(0.0)
    return LeafState(position=p_new, orientation=q_new, velocity=dr.select(hit, zero3, v),
                     angular_velocity=dr.select(hit, zero3, axis * w), landed=m.Bool(hit),
                     landing_time=dr.select(hit, t_hit, st.landing_time))


def _settle(st: LeafState, c, size, p: SimParams, h, rem) -> LeafState:
    """A landed leaf: rotate towards flat (normal -> +-Y, whichever is closer) so the remaining
    angle reaches 0 at landing_time + settle_time (a slerp at constant angular rate), its lowest
    vertex kept on the ground."""
    import drjit as dr

    m = backend.current().module
    q = st.orientation
    qx, qy, qz, qw = q
    nx = 2.0 * (qx * qy - qw * qz)
    ny = 1.0 - 2.0 * (qx * qx + qz * qz)
    nz = 2.0 * (qy * qz + qw * qx)
    sgn = dr.select(ny >= 0.0, 1.0, -1.0)
    sin_t = dr.sqrt(nx * nx + nz * nz)
    theta = dr.atan2(sin_t, dr.abs(ny))
    frac = dr.select(rem > h, h / dr.select(rem > h, rem, 1.0), 1.0)
    ok = sin_t > 1e-12
    inv_s = dr.select(ok, 1.0 / dr.select(ok, sin_t, 1.0), 0.0)
    s_half, c_half = dr.sincos(0.5 * theta * frac)
    dq = m.Array4f(-sgn * nz * inv_s * s_half, 0.0, sgn * nx * inv_s * s_half, c_half)
    q_new = quat_mul(dq, q)
    q_new = q_new * dr.rsqrt(dr.squared_norm(q_new))
    pos = st.position
    p_new = m.Array3f(pos[0], p.ground + half_extent_y(q_new, size) + c.lift, pos[2])
    return LeafState(position=p_new, orientation=q_new, velocity=st.velocity,
                     angular_velocity=st.angular_velocity, landed=st.landed, landing_time=st.landing_time)


def hang(c, q, p: SimParams, t):
    """A leaf still on the tree at time t: anchor + smooth periodic sway (horizontal along the wind,
    vertical bob at twice the frequency), its velocity the sway's derivative."""
    import drjit as dr

    m = backend.current().module
    dx, dz = p.wind_dir
    ws = 2.0 * math.pi * SWAY_HZ
    s_sw, c_sw = dr.sincos(ws * t + c.sway_phase)
    amp = c.sway_amp
    a = c.anchor
    pos = m.Array3f(a[0] + amp * s_sw * dx, a[1] + (amp * SWAY_VERTICAL) * (2.0 * s_sw * c_sw),
                    a[2] + amp * s_sw * dz)
    vel = m.Array3f(amp * ws * c_sw * dx, (amp * SWAY_VERTICAL * 2.0 * ws) * (c_sw * c_sw - s_sw * s_sw),
                    amp * ws * c_sw * dz)
    n = dr.width(c.release_time)
    return LeafState(position=pos, orientation=m.Array4f(q), velocity=vel,
                     angular_velocity=dr.zeros(m.Array3f, n), landed=dr.full(m.Bool, False, n),
                     landing_time=dr.full(m.Float, math.inf, n))


def step(st: LeafState, c, traj, size, data, p: SimParams, t_new, h) -> LeafState:
    """Advance ``st`` from ``t_new - h`` to ``t_new`` (pure; see the module docstring).

    The three regimes (in the air, settling on the ground, on the tree) are symbolic
    ``dr.if_stmt`` branches: on LLVM a packet of leaves runs only the branches its leaves need
    (leaves at rest run nothing); every leaf's result is the same as if it were alone.
    """
    import drjit as dr

    ts = t_new - c.release_time
    released = ts > 0.0
    h_eff = dr.minimum(ts, h)                       # the moving part of this step (release inside)
    rem = st.landing_time + p.settle_time - (t_new - h)
    moving = released & ~st.landed
    settling = st.landed & (rem > 0.0)

    def f_move(s):
        return _move(s, c, traj, size, data, p, t_new, ts, h_eff)

    def f_settle(s):
        return _settle(s, c, size, p, h, rem)

    def f_hang(s):
        return hang(c, s.orientation, p, t_new)

    def f_keep(s):
        return s

    def f_rest(s):
        return dr.if_stmt((s,), settling, f_settle,
                          lambda s: dr.if_stmt((s,), ~released, f_hang, f_keep, label="hang"),
                          label="settle")

    return dr.if_stmt((st,), moving, f_move, f_rest, label="move")


# ----------------------------------------------------------------------------- drivers
def advance(st: LeafState, c, traj, size, data, p: SimParams, k0: int, k1: int) -> LeafState:
    """Grid steps k0 -> k1 (t_k = k dt) in one kernel; returns the evaluated state at k1."""
    import drjit as dr

    m = backend.current().module
    if k1 <= k0:
        return st
    k = dr.opaque(m.UInt32, k0)
    k_end = dr.opaque(m.UInt32, k1)
    dt = p.dt

    def cond(k, s):
        return k < k_end

    def body(k, s):
        k = k + 1
        return k, step(s, c, traj, size, data, p, m.Float(k) * dt, dt)

    _, out = dr.while_loop((k, st), cond, body, labels=("k", "state"), label="leafpipe.sim.advance")
    dr.eval(out)
    return out


def partial_step(st: LeafState, c, traj, size, data, p: SimParams, t_new: float, h: float) -> LeafState:
    """One step of length h (0 < h < dt) ending at t_new; evaluated; ``st`` is not modified."""
    import drjit as dr

    m = backend.current().module
    out = step(st, c, traj, size, data, p, dr.opaque(m.Float, t_new), dr.opaque(m.Float, h))
    dr.eval(out)
    return out


def initial_state(c, q0, p: SimParams) -> LeafState:
    """State at t = 0 (grid point 0): every leaf hanging at its anchor + sway(0)."""
    import drjit as dr

    m = backend.current().module
    st = hang(c, q0, p, m.Float(0.0))
    dr.make_opaque(st)   # evaluated arrays, not literals: the step kernel is the same for every k
    return st
