"""Plain numpy (float64) implementation of the same simulation math, for tests and the benchmark.

It takes the per-leaf streams from :meth:`LeafSim.reference_inputs` (so the mapping of random
numbers is shared; the dynamics are independent code) and follows the rules of kernels.py written
out directly: the records' cumulative integrals by the trapezoid rule, the primitive displacement
and flutter angle of each stage as differences of them (Eq. (5)), the stage-start positions and
orientations by chaining the stages, the Eq. (6)-(7) wind drift by the explicit midpoint rule on
the grid ``k wind_dt`` (the primitive's along-wind coordinate at the midpoint by cubic Hermite
interpolation of its values and rates at both ends of the step), ground contact by checking every contact grid point ``j dt`` as time
advances, and settling as a constant-rate rotation to flat. It agrees with the float32 Dr.Jit
kernels to rounding (tests state the tolerances), except for leaves whose landing or stage switch
falls within rounding of a grid point.
"""

from __future__ import annotations

import math

import numpy as np

from leafpipe.sim.params import SimParams

# Constants of docs/motion-model.md, written out here (not imported from the kernels).
RELEASE_TURN_S = 0.5     # docs/motion-model.md: a leaf leaves its from_mesh card and turns to its flight orientation
SWITCH_BLEND_S = 0.6     # Eq. (5): a stage switch, and the release, fade the velocity / angular velocity jump over 0.6 s
AXIS_EPS = 1e-6          # |v_h| (m/s) below which a helical stage has no heading (never, for TH/PS)
SWAY_HZ, SWAY_VERTICAL = 0.8, 0.3   # prerelease sway: 0.8 Hz along the wind, vertical bob 0.3 x at 1.6 Hz
BANK_GAIN, G = 0.5, 9.81  # Eq. (2) orientation: bank atan(0.5 |v_h| Omega_h / g) into the turn


def _conj(q):
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def _qmul(a, b):
    ax, ay, az, aw = a.T
    bx, by, bz, bw = b.T
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], 1)


def _rot(axis, angle):
    """Quaternions (N, 4) of rotations by angle (N,) about unit axes (N, 3)."""
    return np.concatenate([axis * np.sin(0.5 * angle)[:, None], np.cos(0.5 * angle)[:, None]], 1)


def _ext(q, size):
    x, y, z, w = q.T
    return 0.5 * (np.abs(2 * (x * y + w * z)) * size[:, 0] + np.abs(2 * (w * x - y * z)) * size[:, 1])


def _key_blend_np(p: SimParams, t, vals):
    """Smoothstep interpolation of per-key values (K, c) at t, held outside the keys."""
    times = np.array([k[0] for k in p.wind_keys])
    j = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1)
    j1 = np.minimum(j + 1, len(times) - 1)
    span = np.where(j1 > j, times[j1] - times[j], 1.0)
    x = np.clip((t - times[j]) / span, 0, 1)
    w = (x * x * (3 - 2 * x))[..., None]
    return vals[j] * (1 - w) + vals[j1] * w


def key_factors_np(p: SimParams, t):
    """Wind keyframe multipliers (speed, strength) at t: smoothstep between keys, held outside."""
    t = np.asarray(t, dtype=np.float64)
    if not p.wind_keys:
        return np.ones_like(t), np.ones_like(t)
    out = _key_blend_np(p, t, np.array([[k[1], k[2]] for k in p.wind_keys]))
    return out[..., 0], out[..., 1]


def wind_direction_np(p: SimParams, t):
    """Horizontal wind direction (..., 2) = (x, z) at t: the keys' horizontal angles, unwrapped so
    that each turn is the shortest way round, smoothstep-interpolated; wind.direction without keys."""
    t = np.asarray(t, dtype=np.float64)
    if not p.wind_keys:
        return np.broadcast_to(np.array(p.wind_dir), t.shape + (2,))
    a = np.array([k[3] for k in p.wind_keys])
    a = np.unwrap(np.arctan2(np.sin(a), np.cos(a)))
    ang = _key_blend_np(p, t, a[:, None])[..., 0]
    return np.stack([np.cos(ang), np.sin(ang)], -1)


def wind_speed_np(p: SimParams, t, s_m):
    """V_W at time t and gust position s_m (metres: height + 0.618 cross-wind), docs/motion-model.md
    Eq. (6): base k_speed (1 + b(e)), e = k_strength g / base, g Eq. (6)'s fluctuation as printed
    (strength F_W, x = 2 pi s_m / wavelength) plus the gust harmonics, b(e) = e / sqrt(1 + (e/0.8)^2)."""
    fw = p.wind_strength
    x = s_m * p.wind_k
    g = (0.6 * fw * np.cos(2.4 + 0.2 * t + x) * np.sin(0.4 + 0.35 * t + x)
         + 0.7 * fw * np.cos(0.3 + 0.1 * t + x) * np.sin(1.2 + 0.35 * x))
    if p.gust_amp > 0:
        for wgt, om, k, ph in zip((0.6, 0.3, 0.1), p.gust_omega, p.gust_k, p.gust_phase, strict=True):
            g = g + p.gust_amp * wgt * np.sin(om * t - k * s_m + ph)
    ks, kf = key_factors_np(p, t)
    if p.wind_base <= 0:
        return np.zeros_like(g)
    e = kf * g / p.wind_base
    return p.wind_base * ks * (1 + e / np.sqrt(1 + (e / 0.8) ** 2))


class ReferenceSim:
    """Numpy twin of :class:`leafpipe.sim.LeafSim` (same leaves, same order)."""

    def __init__(self, inputs: dict, params: SimParams, samples: np.ndarray):
        self.i = {k: np.asarray(v) for k, v in inputs.items()}
        self.p = params
        i, p = self.i, params
        data = np.asarray(samples, dtype=np.float64)
        # Record values v(n) at n = 0..S (n = S is sample 0 again) and their integrals C(n).
        self.v = np.concatenate([data, data[:, :, :1]], axis=2)
        steps = (self.v[:, :, 1:] + self.v[:, :, :-1]) / 2 / p.rate_hz
        self.c = np.concatenate([np.zeros_like(self.v[:, :, :1]), np.cumsum(steps, axis=2)], axis=2)
        fall = self._fall_time()[:, None]
        cum = np.cumsum(i["durations"], axis=1)
        self.stage_end = (cum[:, :4] * fall).astype(np.float32).astype(np.float64)
        self.stage_start = np.concatenate([np.zeros((len(cum), 1)), cum[:, :4] * fall], 1)
        n = len(i["release_time"])
        self.n = n
        # Stage-start positions and orientations: each stage starts where the previous one ended.
        # The velocity / angular velocity jump at each switch (docs/motion-model.md, continuity) is
        # faded out over SWITCH_BLEND_S: the previous stage's values at its end less this one's;
        # the release is the first switch, from the hanging leaf (its sway velocity, no rotation).
        self.pos0 = np.zeros((n, 5, 3))
        self.q0 = np.zeros((n, 5, 4))
        self.dv = np.zeros((n, 5, 3))
        self.dw = np.zeros((n, 5, 3))
        # Heading of each record's horizontal velocity, unwrapped over samples 0..S, and its winding.
        self.heading = np.unwrap(np.arctan2(-self.v[..., 2], self.v[..., 0]), axis=2)
        turn = self.heading[:, :, -1] - self.heading[:, :, 0]
        self.omega_h = np.where(np.arange(6)[:, None] >= 4, turn * p.rate_hz / p.n_samples, 0.0)
        pos, vel = self._hang(i["release_time"])
        om = np.zeros((n, 3))
        # A leaf on a from_mesh card falls from its flight orientation (the release turns it there).
        q = i.get("flight_q", i["q0"]).copy()
        for s in range(5):
            stage = np.full(n, s)
            start = np.zeros(n) if s == 0 else self.stage_end[:, s - 1]
            q_s, w_s = self._body(start, stage)
            self.pos0[:, s], self.q0[:, s] = pos, _qmul(_conj(q_s), q)
            _, _, v_new, _ = self._in_stage(start, stage, with_turn=False)
            self.dv[:, s], self.dw[:, s] = vel - v_new, om - w_s
            if s < 4:       # the chain is the fall's own orientation (the release turn is on top of it)
                pos, q, vel, om = self._in_stage(self.stage_end[:, s], stage, with_turn=False)
        # Contact detection so far (a pure function of each leaf, never undone).
        self.t_detect = np.full(n, np.inf)
        self.t_land = np.full(n, np.inf)
        self.j_checked = 0
        self._restart()

    def _fall_time(self):
        """Each leaf's fall (docs/motion-model.md, stage lengths): the drop from its anchor to the
        ground (less half its larger side, at least 5 cm) over fall_scale * sum_i T_i U_i, U_i the
        mean of -v_y over the record stage i plays."""
        i = self.i
        u = -self.v[:, :, :-1, 1].mean(axis=2)                       # (6, V) descent of each record
        speed = (i["durations"] * u[i["labels"], i["variants"]]).sum(1) * i["fall_scale"]
        drop = np.maximum(i["anchor"][:, 1] - self.p.ground - 0.5 * i["size"].max(1), 0.05)
        return drop / speed

    # ------------------------------------------------------------------ primitive motion
    def _record(self, s, ts):
        """(v, C) of each leaf's stage-s record at time ts since release."""
        i, p = self.i, self.p
        rows = np.arange(self.n)
        lab, var = i["labels"][rows, s], i["variants"][rows, s]
        u = (ts - self.stage_start[rows, s]) * p.rate_hz + i["phases"][rows, s] * p.n_samples
        loops = np.floor(u / p.n_samples)
        x = u - loops * p.n_samples
        i0 = np.minimum(np.floor(x).astype(np.int64), p.n_samples - 1)
        f = (x - i0)[:, None]
        v0, v1 = self.v[lab, var, i0], self.v[lab, var, i0 + 1]
        v = (1 - f) * v0 + f * v1
        c = loops[:, None] * self.c[lab, var, p.n_samples] + self.c[lab, var, i0] + f / p.rate_hz * (v0 + f / 2 * (v1 - v0))
        # Heading: unwrapped at sample i0, plus the turn from v(i0) to v(u), plus whole loops.
        h0, h = v0[:, [0, 2]] * [1, -1], v[:, [0, 2]] * [1, -1]
        turn = np.arctan2(h0[:, 0] * h[:, 1] - h0[:, 1] * h[:, 0], (h0 * h).sum(1))
        hd = self.heading
        phi = loops * (hd[lab, var, -1] - hd[lab, var, 0]) + hd[lab, var, i0] + turn
        return v, c, phi, (v1 - v0) * p.rate_hz

    def _in_stage(self, ts, s, with_turn: bool = True):
        """Position (without wind drift), orientation, velocity, angular velocity in stage s at ts."""
        i = self.i
        rows = np.arange(self.n)
        ch, sh = i["heading"].T
        fs = i["fall_scale"][:, None]
        start = np.where(s == 0, 0.0, self.stage_end[rows, np.maximum(s - 1, 0)])
        v, c = self._record(s, ts)[:2]
        c0 = self._record(s, start)[1]

        def world(a):                        # local primitive frame -> world: scale, heading about +Y
            a = a * fs
            return np.stack([ch * a[:, 0] + sh * a[:, 2], a[:, 1], ch * a[:, 2] - sh * a[:, 0]], 1)

        # Switch blend: x = (ts - start) / W; a jump (dv, dw) fades as (1-x)^2 (1-4x), its integral
        # W x (1-x)^3 the position offset (rotation angle |dw| times it): none left after the window.
        x = np.clip((ts - start) / SWITCH_BLEND_S, 0, 1)[:, None]
        fade = f_w = (1 - x) ** 2 * (1 - 4 * x)
        shift = turn = SWITCH_BLEND_S * x * (1 - x) ** 3
        dv, dw = self.dv[rows, s], self.dw[rows, s]
        pos = self.pos0[rows, s] + world(c[:, :3] - c0[:, :3]) + dv * shift
        dw_n = np.linalg.norm(dw, axis=1)
        dw_axis = dw / np.where(dw_n > 0, dw_n, 1)[:, None]
        q_turn = _rot(dw_axis, dw_n * turn[:, 0])
        q_prim, w_prim = self._body(ts, s)
        q = _qmul(q_turn, _qmul(q_prim, self.q0[rows, s]))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        w = w_prim + dw * f_w
        if with_turn and "flight_q" in i:
            q, w = self._release_turn(ts, q, w)
        return pos, q, world(v[:, :3]) + dv * fade, w

    def _release_turn(self, ts, q, w):
        """From the card's orientation to the fall's: q(ts) = normalise(q_card + a (q - q_card)),
        a = 3y^2 - 2y^3, y = ts / RELEASE_TURN_S in [0, 1] (the card's sign taken nearer q), and
        the angular velocity of that path, 2 q'(ts) q(ts)^-1, with q' = w q / 2 for the fall's q."""
        card = self.i["q0"]
        card = np.where((np.sum(card * q, axis=1) < 0)[:, None], -card, card)
        y = np.clip(ts / RELEASE_TURN_S, 0.0, 1.0)[:, None]
        a, a_dot = 3 * y ** 2 - 2 * y ** 3, 6 * y * (1 - y) / RELEASE_TURN_S
        mix = card + a * (q - card)
        length = np.linalg.norm(mix, axis=1, keepdims=True)
        out = mix / length
        q_dot = 0.5 * _qmul(np.concatenate([w, np.zeros((len(w), 1))], axis=1), q)
        mix_dot = a_dot * (q - card) + a * q_dot
        out_dot = (mix_dot - out * np.sum(out * mix_dot, axis=1, keepdims=True)) / length
        return out, 2.0 * _qmul(out_dot, _conj(out))[:, :3]

    def _body(self, ts, s):
        """The primitive's rotation Q = R_y(phi) R_x'(beta) R_z'(Theta) in stage s at ts and its
        angular velocity (docs/motion-model.md, Eqs. (2)-(3)): x' = R_y(psi) x, z' = R_y(psi) z;
        Theta the record's angle; TH/PS: phi the heading of the record's horizontal velocity, beta
        the bank -r atan(0.5 |v_h| Omega_h / g), r the smoothstep over the switch window."""
        i = self.i
        rows = np.arange(self.n)
        ch, sh = i["heading"].T
        fs = i["fall_scale"]
        start = np.where(s == 0, 0.0, self.stage_end[rows, np.maximum(s - 1, 0)])
        v, c, phi, acc = self._record(s, ts)
        hel = i["labels"][rows, s] >= 4
        om_h = self.omega_h[i["labels"][rows, s], i["variants"][rows, s]]
        vh = np.hypot(v[:, 0], v[:, 2])
        x = np.clip((ts - start) / SWITCH_BLEND_S, 0, 1)
        r, r_dot = x * x * (3 - 2 * x), 6 / SWITCH_BLEND_S * x * (1 - x)
        kk = BANK_GAIN * fs * vh * om_h / G
        vh_dot = (v[:, 0] * acc[:, 0] + v[:, 2] * acc[:, 2]) / np.maximum(vh, AXIS_EPS)
        beta = np.where(hel, -r * np.arctan(kk), 0.0)
        beta_dot = np.where(hel, -r_dot * np.arctan(kk) - r * BANK_GAIN * fs * om_h / G * vh_dot / (1 + kk * kk), 0.0)
        phi = np.where(hel, phi, 0.0)
        phi_dot = np.where(hel, (v[:, 2] * acc[:, 0] - v[:, 0] * acc[:, 2]) / np.maximum(vh, AXIS_EPS) ** 2, 0.0)
        zero = np.zeros(self.n)
        x_psi = np.stack([ch, zero, -sh], 1)
        z_psi = np.stack([sh, zero, ch], 1)
        y_ax = np.stack([zero, np.ones(self.n), zero], 1)
        q = _qmul(_rot(y_ax, phi), _qmul(_rot(x_psi, beta), _rot(z_psi, c[:, 3])))
        # World: forward h = R_y(phi) x', side a = R_y(phi) z'; w = phi' y + beta' h + Theta' R_h(beta) a.
        cp, sp = np.cos(phi), np.sin(phi)
        h = np.stack([cp * ch - sp * sh, zero, -(sp * ch + cp * sh)], 1)
        a = np.stack([-h[:, 2], zero, h[:, 0]], 1)
        w = v[:, 3]
        om = (phi_dot - w * np.sin(beta))[:, None] * y_ax + beta_dot[:, None] * h + (w * np.cos(beta))[:, None] * a
        return q, om

    def _air(self, t):
        ts = t - self.i["release_time"]
        s = (ts[:, None] >= self.stage_end).sum(1)
        return self._in_stage(ts, s)

    def _hang(self, t):
        i, p = self.i, self.p
        dx, dz = p.wind_dir
        ws = 2 * math.pi * SWAY_HZ
        ph = ws * t + i["sway_phase"]
        amp = i["sway_amp"]
        pos = i["anchor"] + np.stack([amp * np.sin(ph) * dx, amp * SWAY_VERTICAL * np.sin(2 * ph),
                                      amp * np.sin(ph) * dz], 1)
        vel = np.stack([amp * ws * np.cos(ph) * dx, amp * SWAY_VERTICAL * 2 * ws * np.cos(2 * ph),
                        amp * ws * np.cos(ph) * dz], 1)
        return pos, vel

    def _low(self, t):
        pos, q, _, _ = self._air(t)
        return pos[:, 1] - _ext(q, self.i["size"])

    # ------------------------------------------------------------------ ground contact
    def _detect_until(self, t):
        """Check every contact grid point j dt <= t: the first one with the lowest vertex at or
        below the ground is the leaf's detection time; the landing time is interpolated."""
        p, rel = self.p, self.i["release_time"]
        while (self.j_checked + 1) * p.dt <= t + 1e-9:
            j = self.j_checked + 1
            tj = j * p.dt
            todo = (rel < tj) & np.isinf(self.t_detect)
            if todo.any():
                low1 = self._low(np.full(self.n, tj))
                t_prev = np.maximum((j - 1) * p.dt, rel)
                hit = todo & (low1 <= p.ground)
                if hit.any():
                    low0 = self._low(t_prev)
                    drop = low0 - low1
                    alpha = np.clip(np.where(drop > 0, (low0 - p.ground) / np.where(drop > 0, drop, 1), 1.0), 0, 1)
                    self.t_detect[hit] = tj
                    self.t_land[hit] = (t_prev + alpha * (tj - t_prev))[hit]
            self.j_checked = j

    # ------------------------------------------------------------------ wind drift
    def _xs(self, pos, t):
        """Gust position at t: height + 0.618 x the horizontal coordinate across the wind then, metres."""
        d = wind_direction_np(self.p, t)
        return pos[:, 1] + 0.618 * (pos[:, 2] * d[..., 0] - pos[:, 0] * d[..., 1])

    def _restart(self):
        self.k = 0
        self.drift = np.zeros((self.n, 2))      # horizontal drift (x, z), m
        self.slope = np.zeros((self.n, 2))      # its rate, m/s

    def _drift_step(self, t_k, t_end, drift, slope):
        """Midpoint rule over the part of [t_k, t_end] in the air; slope at t_end."""
        i, p = self.i, self.p
        self._detect_until(t_end)
        t0 = np.maximum(t_k, i["release_time"])
        t1 = np.minimum(t_end, self.t_detect)
        h = t1 - t0
        air = h > 0
        tm = t0 + h / 2
        # Drag: du/dt = (g - u) / tau with g = W_I V_W d at the step's midpoint (gust position the
        # mean of its values at both ends, d the wind direction then), solved exactly per axis; a
        # leaf starts from u = 0 at release.
        first = (i["release_time"] >= t_k)[:, None]
        slope = np.where(first, 0.0, slope)
        sm = (self._xs(self._air(t0)[0], t0) + self._xs(self._air(t1)[0], t1)) / 2
        g = (i["wind_i"] * wind_speed_np(p, tm, sm))[:, None] * wind_direction_np(p, tm)
        tau = p.response_time
        e = np.exp(-np.maximum(h, 0) / tau)[:, None]
        a = air[:, None]
        new = np.where(a, drift + g * h[:, None] + (slope - g) * tau * (1 - e), drift)
        u = np.where(a, g + (slope - g) * e, slope)
        return new, np.where(((t_end >= self.t_detect) | (t_end <= i["release_time"]))[:, None], 0.0, u)

    # ------------------------------------------------------------------ state
    def _state(self, t, drift, slope):
        i, p = self.i, self.p
        rel = i["release_time"]
        released = t - rel > 0
        landed = t >= self.t_detect
        t_eval = np.where(landed, self.t_detect, t)
        pos, q, vel, om = self._air(t_eval)
        pos = pos + np.stack([drift[:, 0], np.zeros(self.n), drift[:, 1]], 1)
        # Settling: rotate the normal to +-Y at a constant rate, flat at t_land + settle_time.
        x_, y_, z_, w_ = q.T
        nx, ny, nz = 2 * (x_ * y_ - w_ * z_), 1 - 2 * (x_ * x_ + z_ * z_), 2 * (y_ * z_ + w_ * x_)
        sgn = np.where(ny >= 0, 1.0, -1.0)
        sin_t = np.hypot(nx, nz)
        inv = np.where(sin_t > 1e-12, 1 / np.where(sin_t > 1e-12, sin_t, 1), 0.0)
        with np.errstate(invalid="ignore"):
            span = self.t_land + p.settle_time - self.t_detect
            frac = np.where(span > 0, np.clip((t - self.t_detect) / np.where(span > 0, span, 1), 0, 1), 1.0)
        frac = np.where(landed, frac, 0.0)
        axis = np.stack([-sgn * nz * inv, np.zeros(self.n), sgn * nx * inv], 1)
        qs = _qmul(_rot(axis, np.arctan2(sin_t, np.abs(ny)) * frac), q)
        qs /= np.linalg.norm(qs, axis=1, keepdims=True)
        q = np.where(landed[:, None], qs, q)
        ext = _ext(q, i["size"])
        hit = landed | (released & (pos[:, 1] - ext <= p.ground))
        pos[:, 1] = np.where(hit, p.ground + ext + i["lift"], pos[:, 1])
        vel = vel + np.stack([slope[:, 0], np.zeros(self.n), slope[:, 1]], 1)
        h_pos, h_vel = self._hang(t)
        r = released[:, None]
        return {"position": np.where(r, pos, h_pos), "orientation": np.where(r, q, i["q0"]),
                "velocity": np.where(r, np.where(hit[:, None], 0.0, vel), h_vel),
                "angular_velocity": np.where(r & ~hit[:, None], om, 0.0), "landed": released & hit,
                "landing_time": np.where(released & hit, np.minimum(self.t_land, t), np.inf)}

    def state_at_time(self, t: float) -> dict:
        """State at t (s), integrating the wind grid from the cached point (or from 0) as LeafSim does."""
        from leafpipe.sim.leafsim import grid_index

        k, h = grid_index(t, self.p.wind_dt)
        if k < self.k:
            self._restart()
        dt = self.p.wind_dt
        while self.k < k:
            self.drift, self.slope = self._drift_step(self.k * dt, (self.k + 1) * dt, self.drift, self.slope)
            self.k += 1
        drift, slope = self.drift, self.slope
        if h > 0:
            drift, slope = self._drift_step(k * dt, t, drift, slope)
        else:
            self._detect_until(t)
        return self._state(t, drift, slope)
