"""Plain numpy (float64) implementation of the same simulation math, for tests and the benchmark.

It takes the per-leaf streams from :meth:`LeafSim.reference_inputs` (so the mapping of random
numbers is shared; the dynamics are independent code) and integrates the same absolute time grid
``t_k = k dt`` with the same step rule (kernels.py): Eq. (5) stage lookup and record
interpolation, Eqs. (6)-(7) wind, semi-implicit Euler, exact axis-angle rotation, landing and
settling. It uses the same float64 equations in a different association order, so it agrees with
the float32 Dr.Jit kernels to rounding (tests state the tolerances), except for leaves whose
landing or stage switch falls within rounding of a step boundary.
"""

from __future__ import annotations

import math

import numpy as np

from .kernels import AXIS_EPS, GUST_WEIGHT, W_A, W_B, SimParams
from .streams import SWAY_HZ, SWAY_VERTICAL


def _qmul(a, b):
    ax, ay, az, aw = a.T
    bx, by, bz, bw = b.T
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], 1)


def _ext(q, size):
    x, y, z, w = q.T
    return 0.5 * (np.abs(2 * (x * y + w * z)) * size[:, 0] + np.abs(2 * (w * x - y * z)) * size[:, 1])


def wind_speed_np(p: SimParams, t, xw):
    """Eq. (6) (+ gust) in numpy."""
    fw = p.wind_strength
    a0, a1, a2, a3, a4 = W_A
    b0, b1, b2, b3, b4 = W_B
    v = (p.wind_base + a0 * fw * np.cos(a1 + a2 * t + xw) * np.sin(a3 + a4 * t + xw)
         + b0 * fw * np.cos(b1 + b2 * t + xw) * np.sin(b3 + b4 * xw))
    if p.gust_amp > 0:
        for wgt, om, k, ph in zip(GUST_WEIGHT, p.gust_omega, p.gust_k, p.gust_phase):
            v = v + p.gust_amp * wgt * np.sin(om * t - k * xw + ph)
    return v


class ReferenceSim:
    """Numpy twin of :class:`leafpipe.sim.LeafSim` (same leaves, same order)."""

    def __init__(self, inputs: dict, params: SimParams, samples: np.ndarray):
        self.i = {k: np.asarray(v) for k, v in inputs.items()}
        self.p = params
        self.data = np.asarray(samples, dtype=np.float64)
        fall = params.fall_time
        cum = np.cumsum(self.i["durations"], axis=1)
        self.stage_end = (cum[:, :4] * fall).astype(np.float32).astype(np.float64)
        self.stage_start = np.concatenate([np.zeros((len(cum), 1)), cum[:, :4] * fall], 1)
        self.k = 0
        self.state = self._hang(self.i["q0"].copy(), 0.0)

    # ------------------------------------------------------------------ regimes
    def _hang(self, q, t):
        i, p = self.i, self.p
        dx, dz = p.wind_dir
        ws = 2 * math.pi * SWAY_HZ
        ph = ws * t + i["sway_phase"]
        s, c = np.sin(ph), np.cos(ph)
        amp = i["sway_amp"]
        pos = i["anchor"] + np.stack([amp * s * dx, amp * SWAY_VERTICAL * np.sin(2 * ph), amp * s * dz], 1)
        vel = np.stack([amp * ws * c * dx, amp * SWAY_VERTICAL * 2 * ws * np.cos(2 * ph), amp * ws * c * dz], 1)
        n = len(amp)
        return {"position": pos, "orientation": q, "velocity": vel, "angular_velocity": np.zeros((n, 3)),
                "landed": np.zeros(n, bool), "landing_time": np.full(n, np.inf)}

    def _stage(self, ts):
        s = (ts[:, None] >= self.stage_end).sum(1)
        return np.minimum(s, 4)

    def step(self, st: dict, t_new: float, h: float) -> dict:
        i, p = self.i, self.p
        dx, dz = p.wind_dir
        n = len(st["landed"])
        rows = np.arange(n)
        ts = t_new - i["release_time"]
        released = ts > 0
        h_eff = np.minimum(ts, h)
        rem = st["landing_time"] + p.settle_time - (t_new - h)
        landed = st["landed"]
        moving = released & ~landed
        settling = landed & (rem > 0)
        out = {k: v.copy() for k, v in st.items()}

        # In the air: Eq. (5) record lookup (physical rate, periodic, linear interpolation).
        s = self._stage(ts)
        lab, var = i["labels"][rows, s], i["variants"][rows, s]
        u = (ts - self.stage_start[rows, s]) / (p.n_samples / p.rate_hz) + i["phases"][rows, s]
        x = np.mod(u, 1.0) * p.n_samples
        i0 = np.floor(x).astype(np.int64) % p.n_samples
        f = (x - np.floor(x))[:, None]
        i1 = (i0 + 1) % p.n_samples
        rec = (1 - f) * self.data[lab, var, i0] + f * self.data[lab, var, i1]
        rx, ry, rz = (rec[:, :3] * i["fall_scale"][:, None]).T
        ch, sh = i["heading"].T
        vh = np.hypot(rx, rz)
        perp = (lab >= 4) & (vh > AXIS_EPS)
        ax_l = np.where(perp, -rz / np.where(perp, vh, 1), 0.0)
        az_l = np.where(perp, rx / np.where(perp, vh, 1), 1.0)
        pos = st["position"]
        vw = wind_speed_np(p, t_new, pos[:, 0] * dx + pos[:, 2] * dz) * i["wind_i"]
        v = np.stack([ch * rx + sh * rz + vw * dx, ry, ch * rz - sh * rx + vw * dz], 1)
        axis = np.stack([ch * ax_l + sh * az_l, np.zeros(n), ch * az_l - sh * ax_l], 1)
        w = rec[:, 3]
        half = 0.5 * h_eff * w
        dq = np.concatenate([axis * np.sin(half)[:, None], np.cos(half)[:, None]], 1)
        q = st["orientation"]
        qm = _qmul(dq, q)
        qm /= np.linalg.norm(qm, axis=1, keepdims=True)
        pm = pos + h_eff[:, None] * v
        ext_new = _ext(qm, i["size"])
        low_new = pm[:, 1] - ext_new
        hit = low_new <= p.ground
        low_old = pos[:, 1] - _ext(q, i["size"])
        drop = low_old - low_new
        alpha = np.clip(np.where(drop > 0, (low_old - p.ground) / np.where(drop > 0, drop, 1), 1.0), 0, 1)
        pm[:, 1] = np.where(hit, p.ground + ext_new + i["lift"], pm[:, 1])
        mv = moving
        out["position"][mv] = pm[mv]
        out["orientation"][mv] = qm[mv]
        out["velocity"][mv] = np.where(hit[:, None], 0.0, v)[mv]
        out["angular_velocity"][mv] = np.where(hit[:, None], 0.0, axis * w[:, None])[mv]
        out["landed"][mv] = hit[mv]
        out["landing_time"][mv] = np.where(hit, t_new - h_eff + alpha * h_eff, st["landing_time"])[mv]

        # Settling on the ground.
        if settling.any():
            qs = q[settling]
            x_, y_, z_, w_ = qs.T
            nx, ny, nz = 2 * (x_ * y_ - w_ * z_), 1 - 2 * (x_ * x_ + z_ * z_), 2 * (y_ * z_ + w_ * x_)
            sgn = np.where(ny >= 0, 1.0, -1.0)
            sin_t = np.hypot(nx, nz)
            theta = np.arctan2(sin_t, np.abs(ny))
            r = rem[settling]
            frac = np.where(r > h, h / np.where(r > h, r, 1), 1.0)
            inv = np.where(sin_t > 1e-12, 1 / np.where(sin_t > 1e-12, sin_t, 1), 0.0)
            hs = 0.5 * theta * frac
            dq = np.stack([-sgn * nz * inv * np.sin(hs), np.zeros_like(hs), sgn * nx * inv * np.sin(hs),
                           np.cos(hs)], 1)
            qn = _qmul(dq, qs)
            qn /= np.linalg.norm(qn, axis=1, keepdims=True)
            out["orientation"][settling] = qn
            out["position"][settling, 1] = p.ground + _ext(qn, i["size"][settling]) + i["lift"][settling]

        # On the tree.
        hang = ~released
        if hang.any():
            hs_ = self._hang(q, t_new)
            for k in out:
                out[k][hang] = hs_[k][hang]
        return out

    def state_at_time(self, t: float) -> dict:
        """State at t (s), integrating the grid from the cached point (or from 0) as LeafSim does."""
        from . import grid_index

        k, h = grid_index(t, self.p.dt)
        if k < self.k:
            self.k, self.state = 0, self._hang(self.i["q0"].copy(), 0.0)
        st = self.state
        for j in range(self.k + 1, k + 1):
            st = self.step(st, j * self.p.dt, self.p.dt)
        self.k, self.state = k, st
        return self.step(st, t, h) if h > 0 else st
