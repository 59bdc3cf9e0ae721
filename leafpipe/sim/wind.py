"""Wind (Eqs. (6)-(7)): the wind speed V_W(t, x) and the drift it adds along the wind direction.

Wind is the only stepped term: it adds a horizontal drift D whose rate u relaxes to W_I V_W d(t),
d(t) the horizontal wind direction (keyed: :func:`wind_direction`), with the drag time constant
``wind.response_time_s`` (``du/dt = (W_I V_W d - u) / tau``, a leaf starts from rest), stepped
exactly for the wind at each step's midpoint on the absolute grid ``t_k = k wind_dt_s``
(:func:`drift_step`). V_W is the prevailing speed times one plus a soft-bounded fluctuation, Eq. (6)
as the gust term (:func:`wind_speed`), its spatial argument the height and cross-wind position
over a wavelength (:func:`gust_coordinate`), so the along-wind speed never varies along the wind
(divergence-free). The drift state per leaf (:class:`DriftState`) is (D, u) in x and z (or along the
wind, when the keys do not turn it) and the gust coordinate at the grid point; where the shot has
colliders, also the contact state (:mod:`.collide`), stepped on the same grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from leafpipe import backend
from leafpipe.sim.layout import PackedLeaf
from leafpipe.sim.pose import primitive_pose

if TYPE_CHECKING:
    from leafpipe.sim.params import SimParams

# Eq. (6) constants, as printed.
W_A = (0.6, 2.4, 0.2, 0.4, 0.35)     # 0.6 F cos(2.4 + 0.2 t + x) sin(0.4 + 0.35 t + x)
W_B = (0.7, 0.3, 0.1, 1.2, 0.35)     # 0.7 F cos(0.3 + 0.1 t + x) sin(1.2 + 0.35 x)
GUST_WEIGHT = (0.6, 0.3, 0.1)        # gust harmonics' amplitude shares (sum 1: |gust| <= amplitude);
#                                      their frequencies and wavelengths: .params.GUST_FREQ, GUST_WAVE


@dataclass
class DriftState:
    """Wind drift of N leaves at a grid point: the horizontal drift D (m, ``drift_x``, ``drift_z``),
    its rate u (m/s, ``slope_x``, ``slope_z``) and the gust coordinate of the primitive position
    there (``prim_x``). Zero for a leaf still on the tree (its step of release derives its start
    values).

    Unless the keys turn the wind (:func:`keyed_direction`), d is constant and u, which starts
    from rest, stays parallel to it: then ``drift_x`` / ``slope_x`` hold D and u along d and
    ``drift_z`` / ``slope_z`` are None (:func:`rest_state`), two streams fewer read and written per
    leaf and frame (:func:`drift_xz`)."""

    drift_x: Any
    drift_z: Any
    slope_x: Any
    slope_z: Any
    prim_x: Any
    contact: Any = None      # :class:`.collide.ContactState` where the shot has colliders, else None


def rest_state(p: SimParams, n: int) -> DriftState:
    """The drift state of n leaves at rest (every leaf on the tree): zero, along the wind unless
    the keys turn it (:class:`DriftState`)."""
    import drjit as dr

    m = backend.current().module
    zero = dr.zeros(m.Float, n)
    side = zero if keyed_direction(p) else None
    return DriftState(drift_x=zero, drift_z=side, slope_x=zero, slope_z=side, prim_x=zero)


def drift_xz(p: SimParams, st: DriftState):
    """((D_x, D_z), (u_x, u_z)): the drift and its rate in world x and z (:class:`DriftState`)."""
    if st.drift_z is not None:
        return (st.drift_x, st.drift_z), (st.slope_x, st.slope_z)
    dx, dz = p.wind_dir
    return (st.drift_x * dx, st.drift_x * dz), (st.slope_x * dx, st.slope_x * dz)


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


CROSS_MIX = 0.618                    # s = height + CROSS_MIX * cross-wind coordinate (Eq. (6)'s x)


def _key_weights(p: SimParams, t):
    """Smoothstep weight of each pair of consecutive keys at t (0 before, 1 after the pair)."""
    import drjit as dr

    out = []
    for k0, k1 in zip(p.wind_keys, p.wind_keys[1:], strict=False):
        x = dr.clip((t - k0[0]) * (1.0 / (k1[0] - k0[0])), 0.0, 1.0)
        out.append(x * x * (3.0 - 2.0 * x))
    return out


def key_factors(p: SimParams, t):
    """(speed, strength) multipliers of the wind keyframes at t: smoothstep between keys (C1, a
    pure function of t), 1 without keys, held before the first key and after the last."""
    import drjit as dr

    if not p.wind_keys:
        return 1.0, 1.0
    sp, st = p.wind_keys[0][1:3]
    speed, strength = sp + 0.0 * t, st + 0.0 * t
    for w, k0, k1 in zip(_key_weights(p, t), p.wind_keys, p.wind_keys[1:], strict=False):
        speed, strength = dr.fma(w, k1[1] - k0[1], speed), dr.fma(w, k1[2] - k0[2], strength)
    return speed, strength


def keyed_direction(p: SimParams) -> bool:
    """Whether the keys turn the wind (some key's direction differs from another's)."""
    return len({k[3] for k in p.wind_keys}) > 1


def wind_direction(p: SimParams, t):
    """Horizontal unit wind direction (x, z) at t: ``p.wind_dir`` (Python floats) unless the keys
    turn the wind, then (cos a, sin a) of the keys' angles (:func:`.params.key_angles`: the shortest
    way round) smoothstep-interpolated as :func:`key_factors`, a pure function of t."""
    import drjit as dr

    if not keyed_direction(p):
        return p.wind_dir
    a = p.wind_keys[0][3] + 0.0 * t
    for w, k0, k1 in zip(_key_weights(p, t), p.wind_keys, p.wind_keys[1:], strict=False):
        if k1[3] != k0[3]:
            a = dr.fma(w, k1[3] - k0[3], a)
    s, c = dr.sincos(a)
    return c, s


def gust_coordinate(p: SimParams, pos, t):
    """Eq. (6)'s spatial argument at time t, in radians: 2 pi (y + CROSS_MIX c) / wavelength_m, c
    the horizontal coordinate across the wind d(t) (:func:`wind_direction`). The along-wind speed
    does not vary along the wind, so the wind field is divergence-free (it never squeezes leaves
    together)."""
    dx, dz = wind_direction(p, t)
    return (pos[1] + CROSS_MIX * (pos[2] * dx - pos[0] * dz)) * p.wind_k


GUST_BOUND = 0.8                     # soft bound of the relative fluctuation: V_W >= (1 - 0.8) base


def soft_bound(e):
    """e / sqrt(1 + (e / B)^2), B = :data:`GUST_BOUND`: e for small e, never beyond +-B."""
    import drjit as dr

    return e * dr.rsqrt(dr.fma(e * (1.0 / GUST_BOUND), e * (1.0 / GUST_BOUND), 1.0))


def wind_speed(p: SimParams, t, xs):
    """V_W at time t and gust coordinate xs (:func:`gust_coordinate`): the prevailing speed times
    one plus a bounded fluctuation, ``base k_speed(t) (1 + b(k_strength(t) g / base))``, g Eq. (6)'s
    fluctuation (strength F_W, m/s) plus the optional gust harmonics, b :func:`soft_bound`. The
    wind always blows downwind (at least 0.2 of the keyed prevailing speed); no base speed, no wind."""
    import drjit as dr

    k_speed, k_strength = key_factors(p, t)
    if p.wind_base <= 0.0:
        return 0.0 * t + 0.0 * xs
    if p.preroll:                    # Eq. (6) and the gusts run on shot time (first frame = 0), so a
        t = t - p.preroll            # preroll does not change the wind the shot sees
    fw = p.wind_strength
    a0, a1, a2, a3, a4 = W_A
    b0, b1, b2, b3, b4 = W_B
    # Product to sum, cos A sin B = (sin(A + B) - sin(A - B)) / 2: three sines per leaf instead of
    # two sines and two cosines.
    g = ((0.5 * a0 * fw) * (sin_wind(dr.fma(a2 + a4, t, a1 + a3) + 2.0 * xs) - sin_wind(dr.fma(a2 - a4, t, a1 - a3)))
         + (0.5 * b0 * fw) * (sin_wind(dr.fma(b2, t, b1 + b3) + (1.0 + b4) * xs)
                              - sin_wind(dr.fma(b2, t, b1 - b3) + (1.0 - b4) * xs)))
    if p.gust_amp > 0.0:
        for wgt, om, k, ph in zip(GUST_WEIGHT, p.gust_omega, p.gust_k, p.gust_phase, strict=True):
            g = g + (p.gust_amp * wgt) * sin_wind(om * t - (k / p.wind_k) * xs + ph)
    base = p.wind_base * k_speed
    return dr.fma(base, soft_bound(k_strength * g * (1.0 / p.wind_base)), base)


def dr_if(cond, f_true, f_false, arg, label: str):
    """``dr.if_stmt`` on one PyTree argument."""
    import drjit as dr

    return dr.if_stmt((arg,), cond, f_true, f_false, label=label)


def air_step(lf: PackedLeaf, p: SimParams, t_k, t_end, st: DriftState, full: bool, t_stop=None):
    """Eqs. (6)-(7) with drag for a leaf released before t_end: the drift velocity u relaxes to
    the wind, du/dt = (W_I V_W(t, s(t)) d(t) - u) / tau, dD/dt = u, over the part [t0, t1] of the
    step the leaf spends in the air (t0 = max(t_k, release), t1 = min(t_end, detection)), exactly for
    the wind taken at the step's midpoint (time, direction and gust coordinate, the mean of its
    values at t0 and t1), per horizontal axis. A released leaf starts from u = 0. ``t_stop`` replaces
    the detection time where the shot has colliders (:mod:`.collide`: the time a leaf came to rest,
    or +inf where a push made the analytic landing wrong). Returns (DriftState at t_end, primitive
    pose at t1); the contact state is passed through."""
    import drjit as dr

    m = backend.current().module
    lf = lf.in_air()
    t_rel, t_det, wi = lf.a[0], lf.a[1], lf.a[2]

    def f_first(s):
        # Released in this step: the drift starts from rest at the release position.
        tr = lf.tree()
        side = s.drift_z is not None
        return DriftState(drift_x=m.Float(s.drift_x), drift_z=m.Float(s.drift_z) if side else None,
                          slope_x=m.Float(0.0) + 0.0 * s.slope_x,
                          slope_z=m.Float(0.0) + 0.0 * s.slope_z if side else None, prim_x=m.Float(tr[5]),
                          contact=s.contact)

    def f_keep(s):
        return s

    st = dr_if(t_rel >= t_k, f_first, f_keep, st, "first_air")
    if t_stop is not None:
        t_det = t_stop
    t0 = dr.maximum(t_k, t_rel)
    t1 = dr.minimum(t_end, t_det)
    h = dr.maximum(t1 - t0, 0.0)
    pose = primitive_pose(lf, p, t1, full=full)
    pos = pose[0]
    s1 = gust_coordinate(p, pos, t1)
    tm = dr.fma(0.5, h, t0)
    g = wi * wind_speed(p, tm, 0.5 * (st.prim_x + s1))
    dx, dz = wind_direction(p, tm)
    tau = p.response_time
    e = dr.exp(h * (-1.0 / tau))
    landed = t_end >= t_det

    def relax(d0, u0, gj):                 # exact over h for the constant target gj
        du = u0 - gj
        return d0 + dr.fma(gj, h, du * (tau * (1.0 - e))), dr.select(landed, 0.0, dr.fma(du, e, gj))

    if st.drift_z is None:                 # along the constant wind direction
        d_a, u_a = relax(st.drift_x, st.slope_x, g)
        return DriftState(drift_x=d_a, drift_z=None, slope_x=u_a, slope_z=None, prim_x=s1, contact=st.contact), pose
    d_x, u_x = relax(st.drift_x, st.slope_x, g * dx)
    d_z, u_z = relax(st.drift_z, st.slope_z, g * dz)
    return DriftState(drift_x=d_x, drift_z=d_z, slope_x=u_x, slope_z=u_z, prim_x=s1, contact=st.contact), pose


def hang_step(lf: PackedLeaf, p: SimParams, t_end, st: DriftState) -> DriftState:
    """The drift state at t_end of a leaf still on the tree then: unchanged (zero). The step in which
    the leaf is released starts from the values a hanging leaf has at its grid point (the wind
    slope at the hanging position, the primitive's coordinate and rate at the release), so
    nothing is evaluated for a leaf on the tree."""
    return st


def drift_step(lf: PackedLeaf, p: SimParams, t_k, t_end, st: DriftState) -> DriftState:
    """Eqs. (6)-(7): the drift state from grid time t_k to t_end (``t_end - t_k <= wind_dt``).

    Leaves still on the tree at t_end take :func:`hang_step` under ``dr.if_stmt``: the leaves are
    sorted by release time, so whole SIMD packets skip the primitive pose and the midpoint wind.
    Either branch gives the values the other would compute for that leaf (bit for bit).
    """
    return dr_if(lf.t_rel >= t_end, lambda s: hang_step(lf, p, t_end, s),
                 lambda s: air_step(lf, p, t_k, t_end, s, full=False)[0], st, "hang_step")
