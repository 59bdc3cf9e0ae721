"""Leaf pose in the air (Eq. (5), closed form) and on the tree, and the rotations they use.

A leaf's primitive displacement in stage i is ``fall_scale R(psi) (C(u) - C(u_start,i))`` and its
flutter angle ``Theta(u) - Theta(u_start,i)`` (:func:`primitive_pose`); the orientation is
``rot(axis(t), Delta Theta) * q_start,i`` with the flutter axis local z (planar primitives) or, for
TH/PS, the horizontal axis perpendicular to the primitive's horizontal velocity (:func:`flutter_axis`).
Every stage start, the release included (from the hanging leaf's velocity and zero angular
velocity), fades the jump of the velocity and angular velocity out (:func:`switch_blend`).
A leaf still on the tree sways about its anchor (:func:`hang_pose`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from leafpipe import backend
from leafpipe.sim.layout import STAGE_ROW, PackedLeaf, PackedStreams, packed_leaf, table_eval
from leafpipe.sim.streams import SWAY_HZ, SWAY_VERTICAL

if TYPE_CHECKING:
    from leafpipe.sim.params import SimParams

AXIS_EPS = 1e-6                      # |v_h| below which a helical stage uses the local z axis
RELEASE_TURN_S = 0.5                 # a leaf released from a from_mesh card turns to its flight orientation over this time
SWITCH_BLEND_S = 0.6                 # a stage switch (the release too) blends the velocity / angular velocity over this time
G = 9.81                             # m/s^2 (the bank of a turn)
BANK_GAIN = 0.5                      # bank = atan(BANK_GAIN |v_h| Omega_h / g): less than a full coordinated turn


# sin / cos on [-pi/4, pi/4] (Cephes sinf / cosf); pi/2 in two float32 parts (Cody-Waite).
SIN_Q = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
COS_Q = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)
HALF_PI_HI, HALF_PI_LO = 1.5707963705062866, -4.371138828673793e-08


def sincos(x):
    """(sin x, cos x) for the rotation angles: one reduction by the nearest multiple of pi/2 and
    both quarter-period polynomials, about half the operations of ``dr.sincos`` (its extra
    reduction part and special cases are not needed here); absolute error below 1e-7 for
    |x| <= 300 rad (the flutter and bank angles are at most tens of rad), growing with |x| as the
    float32 reduction loses bits (about 3e-4 rad at the 3000 rad a 10-minute pre-roll gives the
    0.8 Hz sway phase: 3 micrometres of a centimetre sway)."""
    import drjit as dr

    m = backend.current().module
    k = dr.round(x * (2.0 / math.pi))
    r = dr.fma(k, -HALF_PI_HI, x)
    r = dr.fma(k, -HALF_PI_LO, r)
    r2 = r * r
    s0 = dr.fma(r * r2, dr.fma(dr.fma(SIN_Q[2], r2, SIN_Q[1]), r2, SIN_Q[0]), r)
    c0 = dr.fma(r2 * r2, dr.fma(dr.fma(COS_Q[2], r2, COS_Q[1]), r2, COS_Q[0]), dr.fma(r2, -0.5, 1.0))
    q = m.Int32(k)
    swap = (q & 1) != 0
    sv, cv = dr.select(swap, c0, s0), dr.select(swap, s0, c0)
    return dr.select((q & 2) != 0, -sv, sv), dr.select(((q + 1) & 2) != 0, -cv, cv)


def switch_blend(x):
    """Weights of the switch blend at x = (ts - stage start) / SWITCH_BLEND_S clipped to [0, 1].

    Returns (f, W F): a jump (dv of the velocity, dw of the angular velocity) fades as ``dv f``,
    f(x) = (1 - x)^2 (1 - 4x) (1 at the switch, 0 with zero slope at the window's end), with the
    offset ``dv W F`` (position; rotation angle ``|dw| W F``), F(x) = x - 3x^2 + 3x^3 - x^4 = x (1 - x)^3,
    f's integral: zero at both ends, so a blend leaves no net displacement or turn and the stages
    keep the fall the stage lengths were derived for.
    """
    import drjit as dr

    x = dr.clip(x, 0.0, 1.0)
    y = 1.0 - x
    y2 = y * y
    return y2 * dr.fma(x, -4.0, 1.0), (SWITCH_BLEND_S * x) * (y2 * y)


def offset_rotation(wx, wy, wz, angle_per_rate):
    """Quaternion of the rotation by |w| * angle_per_rate about the axis w / |w|."""
    import drjit as dr

    m = backend.current().module
    n2 = dr.fma(wx, wx, dr.fma(wy, wy, wz * wz))
    ok = n2 > 1e-12
    inv = dr.rsqrt(dr.select(ok, n2, 1.0))
    s, c = sincos((0.5 * angle_per_rate) * (n2 * inv))
    s = dr.select(ok, s * inv, 0.0)
    return m.Array4f(wx * s, wy * s, wz * s, dr.select(ok, c, 1.0))


def quat_mul(a, b):
    """Hamilton product of Array4f quaternions stored (x, y, z, w), each component one product
    and three fused multiply-adds."""
    import drjit as dr

    m = backend.current().module
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return m.Array4f(dr.fma(aw, bx, dr.fma(ax, bw, dr.fma(ay, bz, -az * by))),
                     dr.fma(aw, by, dr.fma(-ax, bz, dr.fma(ay, bw, az * bx))),
                     dr.fma(aw, bz, dr.fma(ax, by, dr.fma(-ay, bx, az * bw))),
                     dr.fma(aw, bw, dr.fma(-ax, bx, dr.fma(-ay, by, -az * bz))))


def quat_mul_horizontal(b, c):
    """Hamilton product ``b c`` of two rotations about horizontal axes (quaternions with y = 0):
    :func:`quat_mul` without the terms that vanish."""
    import drjit as dr

    m = backend.current().module
    bx, _, bz, bw = b
    cx, _, cz, cw = c
    return m.Array4f(dr.fma(bw, cx, bx * cw), dr.fma(bz, cx, -bx * cz), dr.fma(bw, cz, bz * cw),
                     dr.fma(bw, cw, dr.fma(-bx, cx, -bz * cz)))


def quat_yaw_mul(sp, cp, d):
    """Hamilton product ``(0, sp, 0, cp) d``: the rotation about +Y by the angle whose half has
    sine sp and cosine cp, then d."""
    import drjit as dr

    m = backend.current().module
    dx, dy, dz, dw = d
    return m.Array4f(dr.fma(cp, dx, sp * dz), dr.fma(cp, dy, sp * dw), dr.fma(cp, dz, -sp * dx),
                     dr.fma(cp, dw, -sp * dy))


def to_world(ch, sh, fs, x, y, z):
    """Local primitive frame -> world: fall-speed scale, then the heading rotation about +Y."""
    lx, ly, lz = fs * x, fs * y, fs * z
    return ch * lx + sh * lz, ly, ch * lz - sh * lx


def flutter_axis(ch, sh, fs, v, helical):
    """World flutter axis: local z, or (TH/PS) horizontal, perpendicular to the primitive's velocity."""
    import drjit as dr

    rx, rz = v[0] * fs, v[2] * fs
    vh2 = rx * rx + rz * rz
    use_perp = helical & (vh2 > AXIS_EPS * AXIS_EPS)
    inv = dr.rsqrt(dr.select(use_perp, vh2, 1.0))
    ax_l = dr.select(use_perp, -rz * inv, 0.0)
    az_l = dr.select(use_perp, rx * inv, 1.0)
    return ch * ax_l + sh * az_l, ch * az_l - sh * ax_l


def axis_angle(ax, az, angle):
    """Quaternion of a rotation by angle about the horizontal unit axis (ax, 0, az)."""
    m = backend.current().module
    s, c = sincos(0.5 * angle)
    return m.Array4f(ax * s, 0.0, az * s, c)


def heading_half(v, u, omega_h, p: SimParams):
    """(sin, cos) of half the unwrapped heading of the record's horizontal velocity at record
    position u (samples): ``phi = Omega_h u / rate + delta``, delta the angle of (v_x, -v_z)
    rotated back by the linear part (a helical record's deviation from its mean turn stays well
    inside (-pi, pi), so delta never wraps); R_y(phi) maps local +x onto the horizontal velocity.
    Half of delta is the direction of ``(|w| + w_x, w_y)`` (w the rotated velocity: no atan2), the
    linear part's full angle from its half by the double-angle formulas: one sincos in all."""
    import drjit as dr

    lin = u * (omega_h * (1.0 / p.rate_hz))
    sh, chh = sincos(0.5 * lin)
    sl, cl = 2.0 * sh * chh, dr.fma(-2.0 * sh, sh, 1.0)
    hx, hz = v[0], -v[2]
    y, x = dr.fma(hz, cl, -hx * sl), dr.fma(hx, cl, hz * sl)
    hx2 = dr.sqrt(dr.fma(x, x, y * y)) + x           # (|(x, y)| + x, y) points at delta / 2
    n2 = dr.fma(hx2, hx2, y * y)
    ok = n2 > 0.0
    inv = dr.rsqrt(dr.select(ok, n2, 1.0))
    cd, sd = dr.select(ok, hx2 * inv, 1.0), dr.select(ok, y * inv, 0.0)
    return dr.fma(sh, cd, chh * sd), dr.fma(chh, cd, -sh * sd)


def bank_angle(fs, v, acc, omega_h, x_b, vh2, inv):
    """Bank about the horizontal velocity into the turn, ``-r(x) atan(B |v_h| Omega_h / g)`` (r the
    smoothstep ramp over the switch window from the stage start), and its rate (needs dv/dt:
    ``acc``, the record's acceleration). B = :data:`BANK_GAIN`: like Eq. (3)'s ``tilt_gain``, a leaf
    turns its face less than a full coordinated turn would, so it stays mostly face down.
    ``vh2`` = |v_h|^2 and ``inv`` = 1 / max(|v_h|, AXIS_EPS) (shared with :func:`body_rotation`)."""
    import drjit as dr

    x = dr.clip(x_b, 0.0, 1.0)
    r = x * x * (3.0 - 2.0 * x)
    r_dot = (6.0 / SWITCH_BLEND_S) * x * (1.0 - x)
    kk = (fs * omega_h * (BANK_GAIN / G)) * (vh2 * inv)
    full = -dr.atan(kk)
    vh_dot = dr.fma(v[0], acc[0], v[2] * acc[2]) * inv
    full_dot = -(fs * omega_h * (BANK_GAIN / G)) * vh_dot * dr.rcp(dr.fma(kk, kk, 1.0))
    return r * full, dr.fma(r_dot, full, r * full_dot)


def body_rotation(ch, sh, fs, v, acc, theta, u, omega_h, x_b, p: SimParams):
    """The primitive's rotation ``Q = R_y(phi) R_x'(beta) R_z'(Theta)`` (x' = R_y(psi) x, z' =
    R_y(psi) z: the planar primitive's plane normal is z') and its angular velocity (world).

    Planar stages (``omega_h == 0``): phi = beta = 0, a flutter about z'. TH/PS: phi the heading of
    the horizontal velocity (:func:`heading_half`), beta the bank into the turn
    (:func:`bank_angle`). ``v``, ``acc``: the record's value and its rate of change (local). A stage's
    orientation is ``Q(t) q_body`` with ``q_body = Q(start)^-1 q_start``.
    """
    import drjit as dr

    hel = omega_h != 0.0
    vh2 = dr.fma(v[0], v[0], v[2] * v[2])
    inv = dr.rsqrt(dr.maximum(vh2, AXIS_EPS * AXIS_EPS))
    beta, beta_dot = bank_angle(fs, v, acc, omega_h, x_b, vh2, inv)
    beta, beta_dot = dr.select(hel, beta, 0.0), dr.select(hel, beta_dot, 0.0)
    phi_dot = dr.select(hel, dr.fma(v[2], acc[0], -v[0] * acc[2]) * (inv * inv), 0.0)
    sp, cp = heading_half(v, u, omega_h, p)
    sp, cp = dr.select(hel, sp, 0.0), dr.select(hel, cp, 1.0)
    q = quat_yaw_mul(sp, cp, quat_mul_horizontal(axis_angle(ch, -sh, beta), axis_angle(sh, ch, theta)))
    ax, az = flutter_axis(ch, sh, fs, v, hel)            # side axis a = R_y(phi) z'; forward h = (a_z, -a_x)
    sbh, cbh = sincos(0.5 * beta)                     # beta's full angle from its half (axis_angle's)
    sb, cb = 2.0 * sbh * cbh, dr.fma(-2.0 * sbh, sbh, 1.0)
    wc = v[3] * cb
    om = (dr.fma(beta_dot, az, wc * ax), dr.fma(-v[3], sb, phi_dot), dr.fma(-beta_dot, ax, wc * az))
    return q, om


def quat_conj(q):
    """Conjugate (inverse of a unit quaternion)."""
    m = backend.current().module
    return m.Array4f(-q[0], -q[1], -q[2], q[3])


def primitive_pose(lf: PackedLeaf, p: SimParams, t, full: bool = True):
    """Eq. (5) in closed form at time t (in the air, without the wind drift).

    Returns (position, primitive velocity) as (x, y, z) tuples if not ``full``, else (position,
    orientation Array4f, primitive velocity, angular velocity (x, y, z)).
    """
    import drjit as dr

    m = backend.current().module
    ts = t - lf.t_rel
    s = lf.stage_of(ts)
    b, q_body, rec, jump = lf.stage_row(s)
    v, c, acc = table_eval(lf.pk.table, m.UInt32(rec[1]), dr.fma(ts, p.rate_hz, rec[0]), p, accel=True)
    fs, ch, sh = lf.a[3], lf.g[0], lf.g[1]
    f_w, off = switch_blend((ts - lf.stage_start(s)) * (1.0 / SWITCH_BLEND_S))
    wx, wy, wz = to_world(ch, sh, fs, c[0], c[1], c[2])
    vx, vy, vz = to_world(ch, sh, fs, v[0], v[1], v[2])
    pos = (dr.fma(jump[0], off, b[0] + wx), dr.fma(jump[1], off, b[1] + wy), dr.fma(jump[2], off, b[2] + wz))
    vel = (dr.fma(jump[0], f_w, vx), dr.fma(jump[1], f_w, vy), dr.fma(jump[2], f_w, vz))
    if not full:
        return pos, vel
    x_b = (ts - lf.stage_start(s)) * (1.0 / SWITCH_BLEND_S)
    q_prim, om = body_rotation(ch, sh, fs, v, acc, c[3], dr.fma(ts, p.rate_hz, rec[0]), rec[2], x_b, p)
    turn = offset_rotation(jump[3], b[3], rec[3], off)
    q = quat_mul(turn, quat_mul(q_prim, q_body))
    omega = (dr.fma(jump[3], f_w, om[0]), dr.fma(b[3], f_w, om[1]), dr.fma(rec[3], f_w, om[2]))
    if p.release_turn:
        q, omega = release_turn(dr.gather(m.Array4f, lf.pk.q0, lf.idx), q, omega, ts)
    return pos, q, vel, omega


def release_turn(q_card, q, omega, ts):
    """A leaf released from a from_mesh card: its orientation turns from the card's (``q_card``,
    any tilt) to the fall's own (``q``, which starts from the flight orientation), eased over
    :data:`RELEASE_TURN_S`: ``q_out = nlerp(q_card, q, w)``, w = smoothstep(ts / RELEASE_TURN_S),
    and its exact angular velocity ``2 (dq_out/dt) q_out^-1`` (with ``dq/dt = omega q / 2``): no
    spin at the release, the fall's own at the end, continuous at both."""
    import drjit as dr

    m = backend.current().module
    x = dr.clip(ts * (1.0 / RELEASE_TURN_S), 0.0, 1.0)
    w = x * x * dr.fma(x, -2.0, 3.0)
    w_rate = (6.0 / RELEASE_TURN_S) * x * (1.0 - x)
    qa = dr.select(dr.dot(q_card, q) < 0.0, -q_card, q_card)            # the short way round
    mix = dr.fma(m.Array4f(w), q - qa, qa)
    inv_len = dr.rsqrt(dr.squared_norm(mix))
    q_out = mix * inv_len
    dq = quat_mul(m.Array4f(0.5 * omega[0], 0.5 * omega[1], 0.5 * omega[2], 0.0), q)
    dmix = dr.fma(m.Array4f(w_rate), q - qa, m.Array4f(w) * dq)
    dq_out = (dmix - q_out * dr.dot(q_out, dmix)) * inv_len
    r = quat_mul(dq_out, quat_conj(q_out))
    return q_out, (2.0 * r[0], 2.0 * r[1], 2.0 * r[2])


def stage_record(pk: PackedStreams, p: SimParams, n: int, ts):
    """Eq. (5) lookup alone: the record value (v_x, v_y, v_z, w) of each leaf's stage at ts seconds
    after its release (stage i from ts >= the end of stage i-1), linearly interpolated."""
    import drjit as dr

    m = backend.current().module
    lf = packed_leaf(pk, n)
    sv = (lf.stage_of(ts) * lf.n + lf.idx) * STAGE_ROW
    rec = dr.gather(m.Array4f, pk.stage, sv + 2)
    return table_eval(pk.table, m.UInt32(rec[1]), dr.fma(ts, p.rate_hz, rec[0]), p)[0]


def sway(anchor, phase, amp, p: SimParams, t):
    """A hanging leaf's pose at t: anchor + smooth periodic sway (horizontal along the wind, vertical
    bob at twice the frequency), and its velocity, the sway's derivative: ((x, y, z), (vx, vy, vz))."""
    dx, dz = p.wind_dir
    ws = 2.0 * math.pi * SWAY_HZ
    s_sw, c_sw = sincos(ws * t + phase)
    pos = (anchor[0] + amp * s_sw * dx, anchor[1] + (amp * SWAY_VERTICAL) * (2.0 * s_sw * c_sw),
           anchor[2] + amp * s_sw * dz)
    vel = (amp * ws * c_sw * dx, (amp * SWAY_VERTICAL * 2.0 * ws) * (c_sw * c_sw - s_sw * s_sw), amp * ws * c_sw * dz)
    return pos, vel


def hang_pose(lf: PackedLeaf, p: SimParams, t):
    """A leaf still on the tree at t (:func:`sway` of its tree constants), as Array3f."""
    m = backend.current().module
    a = lf.tree()
    pos, vel = sway((a[0], a[1], a[2]), a[3], a[4], p, t)
    return m.Array3f(*pos), m.Array3f(*vel)
