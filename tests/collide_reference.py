"""A numpy (float64) reference of the contact rule of docs/motion-model.md ("Collisions with the
set"), for tests: brute-force Moller-Trumbore ray/triangle tests against every triangle, no
occupancy grid for the rays, written from that description (not from leafpipe/sim/collide.py).

It steps the wind grid like the simulation and takes the leaves' motion from the numpy motion
reference (:class:`leafpipe.sim.reference.ReferenceSim`); still air only (no wind drift), so the
two agree on the motion to float32 rounding and differ only where a contact decision falls within
rounding of its threshold. The occupancy grid is used for one thing, as the rule says: a landing on
the ground plane becomes a rest record (and its settled pose is checked) only where the leaf's
cell is set.
"""

from __future__ import annotations

import math

import numpy as np

# The constants of the description, typed in.
CLEAR = 0.002            # a deflected centre or corner ends 2 mm in front of the surface
GRACE = 0.3              # s after the release during which bark and trunks do not count
CUSHION = 0.1            # s: a leaf closes at most 1 - e^(-h / CUSHION) of its gap to a deflecting surface ahead per step
FLAT_DOT = math.cos(math.radians(5.0))   # a surface within 5 degrees of the rest plane does not move a settled leaf


def mt(o, d, maxt, tris):
    """First hit of rays (R,) o + s d, 0 <= s <= maxt, among triangles (F, 3, 3): (hit (R,), s (R,),
    face (R,)). Moller & Trumbore 1997, every ray against every triangle."""
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    p = np.cross(d[:, None, :], e2[None])
    det = np.einsum("fk,rfk->rf", e1, p)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = o[:, None, :] - v0[None]
    u = np.einsum("rfk,rfk->rf", tv, p) * inv
    q = np.cross(tv, e1[None])
    v = np.einsum("rk,rfk->rf", d, q) * inv
    s = np.einsum("fk,rfk->rf", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (s >= 0) & (s <= maxt[:, None])
    s = np.where(hit, s, np.inf)
    face = s.argmin(1)
    best = s[np.arange(len(o)), face]
    return np.isfinite(best), np.where(np.isfinite(best), best, 0.0), face


def frame(q):
    """(Tan, Nor, Lup) of quaternions (N, 4) xyzw."""
    x, y, z, w = q.T
    tan = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], 1)
    nor = np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], 1)
    lup = np.cross(nor, tan)
    return tan, nor, lup


def quad_corners(c, q, size):
    tan, _, lup = frame(q)
    ht, hl = tan * (size[:, :1] / 2), lup * (size[:, 1:] / 2)
    return [c - ht - hl, c + ht - hl, c + ht + hl, c - ht + hl]


def extent(q, size, n):
    tan, _, lup = frame(q)
    return 0.5 * (np.abs((tan * n).sum(1)) * size[:, 0] + np.abs((lup * n).sum(1)) * size[:, 1])


def turn_onto(q, n, frac):
    """Rotate each q so that its normal turns ``frac`` of the way onto the nearer of +-n."""
    _, nor, _ = frame(q)
    c = (nor * n).sum(1)
    target = np.where((c >= 0)[:, None], n, -n)
    axis = np.cross(nor, target)
    s = np.linalg.norm(axis, axis=1)
    ang = np.arctan2(s, np.abs(c)) * frac
    axis = axis / np.where(s > 1e-12, s, 1.0)[:, None]
    r = np.concatenate([axis * np.sin(ang / 2)[:, None], np.cos(ang / 2)[:, None]], 1)
    out = _qmul(r, q)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _qmul(a, b):
    ax, ay, az, aw = a.T
    bx, by, bz, bw = b.T
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], 1)


def dot(a, b):
    return (a * b).sum(1)


class ContactReference:
    """The contact rule over a :class:`ReferenceSim` (same leaves, still air)."""

    def __init__(self, ref, tris, rest_faces, rest_slope_deg, friction, grid, settle_time, ground):
        assert ref.p.wind_base <= 0, "still air only"
        self.ref, self.tris = ref, np.asarray(tris, np.float64)
        n = np.cross(self.tris[:, 1] - self.tris[:, 0], self.tris[:, 2] - self.tris[:, 0])
        self.normal = n / np.linalg.norm(n, axis=1, keepdims=True)
        self.rest_faces, self.rest_cos = rest_faces, math.cos(math.radians(rest_slope_deg))
        self.friction, self.grid, self.settle, self.ground = friction, grid, settle_time, ground
        self.size, self.lift = ref.i["size"], ref.i["lift"]
        self.rel = ref.i["release_time"]
        self.dt = ref.p.wind_dt
        N = ref.n
        self.push = np.zeros((N, 3))
        self.rate = np.zeros((N, 3))          # the push's rate, decaying with the drag time constant
        self.tau = ref.p.response_time
        self.t_rest = np.full(N, np.inf)
        self.point = np.zeros((N, 3))
        self.nrest = np.zeros((N, 3))
        self.k = 0

    # --------------------------------------------------------------------- geometry
    def trace(self, o, d, maxt, grace=None):
        hit, s, f = mt(o, d, maxt, self.tris)
        if grace is not None:
            hit &= ~(grace & (f >= self.rest_faces))
        n = self.normal[f]
        n = np.where((dot(n, d) > 0)[:, None], -n, n)
        rest = hit & (f < self.rest_faces) & (n[:, 1] >= self.rest_cos)
        thin = hit & (f >= self.rest_faces)
        return hit, np.where(hit, s, 0.0), n, rest, thin

    def near(self, c):
        lo, cell, dims, words = self.grid
        f = np.floor((c - lo) / cell).astype(np.int64)
        inside = np.all((f >= 0) & (f < dims), axis=1)
        f = np.where(inside[:, None], f, 0)
        idx = (f[:, 2] * dims[1] + f[:, 1]) * dims[0] + f[:, 0]
        bit = (words[idx >> 5] >> (idx & 31).astype(np.uint32)) & 1
        return inside & (bit == 1)

    # --------------------------------------------------------------------- one step
    def step(self, t_k, t_end):
        """The contact state from t_k to t_end (returns the touch normal per leaf, for the output)."""
        ref, N = self.ref, self.ref.n
        ref._detect_until(t_end)
        resting = np.isfinite(self.t_rest)
        free_y = self.push[:, 1] == 0.0
        t_det = ref.t_detect
        t_stop = np.where(resting, self.t_rest, np.where(free_y, t_det, np.inf))
        t0 = np.maximum(t_k, self.rel)
        t1 = np.minimum(t_end, t_stop)
        act = (self.rel < t_end) & ~resting & (t1 > t0)
        touch = np.zeros((N, 3))
        if not act.any():
            return touch
        a = np.nonzero(act)[0]
        sub = _Rows(ref, a)
        pos1, q1 = sub.air(t1[a])[:2]
        pos0 = sub.air(t0[a])[0]
        span = t1[a] - t0[a]
        e = np.exp(-span / self.tau)
        push, rate = self.push[a] + self.rate[a] * (self.tau * (1 - e))[:, None], self.rate[a] * e[:, None]
        c1, c0 = pos1 + push, pos0 + self.push[a]
        size, lift = self.size[a], self.lift[a]
        radius = 0.5 * np.hypot(size[:, 0], size[:, 1])
        close = self.near(c1)
        grace = t1[a] - self.rel[a] < GRACE
        step = c1 - c0
        length = np.linalg.norm(step, axis=1)
        moving = length > 1e-7
        d = step / np.where(moving, length, 1.0)[:, None]
        # the centre's path, then the corners from the centre put back in front of what it passed
        slowing = np.maximum(1 - np.exp(-span / CUSHION), 1e-3)
        hc, sc, nc, rc, thc = self.trace(c0, d, length * (1 + 1 / slowing) + radius + CLEAR)   # grace: corners only
        hc &= moving
        depth_c = CLEAR - dot(c1 - (c0 + d * sc[:, None]), nc)
        hits = [(hc, nc, depth_c, thc & hc)]
        cand = rc & hc & moving & (depth_c > 0)
        alpha = np.where(cand, np.clip(sc / np.where(moving, length, 1), 0, 1), 2.0)
        n_r = nc.copy()
        back = nc * np.where(hc & (depth_c > 0), depth_c, 0.0)[:, None]
        c1b = c1 + back
        for pc in quad_corners(c1b, q1, size):
            v = pc - c1b
            lv = np.linalg.norm(v, axis=1)
            u = v / np.maximum(lv, 1e-9)[:, None]
            h, s, n, r, th = self.trace(c1b, u, lv + CLEAR, grace)
            hp = c1b + u * s[:, None]
            h1 = dot(pc - back - hp, n)
            h0 = h1 - dot(step, n)
            depth = CLEAR - h1
            drop = h0 - h1
            al = np.where(drop > 1e-9, np.clip(h0 / np.where(drop > 1e-9, drop, 1), 0, 1), 1.0)
            c = r & (depth > 0)
            better = c & (al < alpha)
            alpha = np.where(better, al, alpha)
            n_r = np.where(better[:, None], n, n_r)
            cand |= c
            hits.append((h, n, depth, th))
        # support under the centre at the contact
        c_a = c0 + step * np.minimum(alpha, 1.0)[:, None]
        o_s = c_a + n_r * radius[:, None]
        hs, ss, ns, rs, _ = self.trace(o_s, -n_r, 2 * radius + CLEAR)
        rest_ev = cand & rs & hs
        point_s = o_s - n_r * ss[:, None]
        # the ground
        ext_y = extent(q1, size, np.array([[0.0, 1.0, 0.0]]))
        analytic = free_y[a] & (t_det[a] <= t_end)
        low1, low0 = c1[:, 1] - ext_y, c0[:, 1] - ext_y
        fall = low0 - low1
        a_p = np.where(fall > 1e-9, np.clip((low0 - self.ground) / np.where(fall > 1e-9, fall, 1), 0, 1), 1.0)
        t_land = ref.t_land[a]
        a_a = np.clip((t_land - t0[a]) / np.where(span > 0, span, 1), 0, 1)
        ground_ev = (analytic & close) | (~free_y[a] & (low1 <= self.ground))
        a_g = np.where(analytic, a_a, a_p)
        use_g = ground_ev & ~(rest_ev & (alpha <= a_g))
        event = rest_ev | ground_ev
        al = np.where(use_g, a_g, alpha)
        t_r = np.where(use_g & analytic, t_land, t0[a] + al * span)
        c_g = c0 + step * a_g[:, None]
        up = np.array([0.0, 1.0, 0.0])
        point = np.where(use_g[:, None], np.stack([c_g[:, 0], np.full(len(a), self.ground), c_g[:, 2]], 1), point_s)
        n_rest = np.where(use_g[:, None], up, ns)
        if event.any():
            point = self._settled(sub, event & close, point, n_rest, t_r, size, lift)
        # deflection
        delta = np.zeros((len(a), 3))
        deep, n_f = np.zeros(len(a)), np.zeros((len(a), 3))
        for h, n, dp, th in hits:
            dp = np.where(th, np.minimum(dp, np.maximum(-dot(step, n), 0.0) + CLEAR), dp)
            r = dp - dot(delta, n)
            delta += n * np.where(h & (r > 0), r, 0.0)[:, None]
            take = h & (dp > deep)
            deep, n_f = np.where(take, dp, deep), np.where(take[:, None], n, n_f)
        touched = (deep > 0) & ~event
        tang = step - n_f * dot(step, n_f)[:, None]
        fric = np.where(touched[:, None], -tang * self.friction, 0.0)
        delta = np.where(touched[:, None], delta, 0.0)
        # the cushion: the approach to a deflecting surface on the centre's path, at most the gap
        # from the leaf's nearest point times the slowing share
        gap = sc * np.abs(dot(d, nc)) - extent(q1, size, nc) - CLEAR
        excess = -dot(step, nc) - np.maximum(gap, 0) * slowing
        slowed = hc & ~rc & (excess > 0)
        r = excess - dot(delta, nc)
        delta += nc * np.where(slowed & (r > 0), r, 0.0)[:, None]
        touched_or_slowed = (touched | slowed) & ~event
        self.push[a] = np.where(touched_or_slowed[:, None], push + delta + fric, push)
        # the rate gains the planes' correction over the step (not friction's), at most the step's speed; a rest clears it
        gain = np.minimum(1.0, length / np.maximum(np.linalg.norm(delta, axis=1), 1e-9)) / np.where(span > 0, span, 1)
        self.rate[a] = np.where(touched_or_slowed[:, None], rate + delta * gain[:, None], np.where(event[:, None], 0.0, rate))
        ev = a[event]
        self.t_rest[ev] = t_r[event]
        self.point[ev] = point[event]
        self.nrest[ev] = n_rest[event]
        touch[a] = np.where(touched[:, None], n_f, 0.0)
        return touch

    def _settled(self, sub, active, point, n, t_r, size, lift):
        """Rest points moved off surfaces that a settled corner would be behind."""
        q_r = sub.air(t_r)[1]
        q_f = turn_onto(q_r, n, 1.0)
        c = point + n * (extent(q_f, size, n) + lift)[:, None]
        shift = np.zeros_like(point)
        for pc in quad_corners(c, q_f, size):
            v = pc - c
            lv = np.linalg.norm(v, axis=1)
            u = v / np.maximum(lv, 1e-9)[:, None]
            h, s, nh, _, _ = self.trace(c, u, lv + CLEAR)
            h &= active & (lv > 1e-7)
            depth = CLEAR - dot(pc + shift - (c + u * s[:, None]), nh)
            tang = nh - n * dot(nh, n)[:, None]
            ok = h & (depth > 0) & (np.abs(dot(nh, n)) < FLAT_DOT)
            shift += tang * np.where(ok, depth / np.where(ok, (tang * tang).sum(1), 1), 0)[:, None]
        return point + shift

    # --------------------------------------------------------------------- states
    def state_at_time(self, t):
        """Output state at t (t never decreasing between calls): position, orientation, velocity,
        landed, landing_time, in the reference's leaf order. Grid points come from the step that
        ends there, other times from one partial step from the grid point below (not kept)."""
        k = int(math.floor(t / self.dt + 1e-6))
        h = t - k * self.dt
        while self.k < k:
            self._touch = self.step(self.k * self.dt, (self.k + 1) * self.dt)
            self.k += 1
        if h <= 1e-6 * self.dt:
            return self._output(t, getattr(self, "_touch", np.zeros((self.ref.n, 3))))
        saved = (self.push.copy(), self.rate.copy(), self.t_rest.copy(), self.point.copy(), self.nrest.copy())
        out = self._output(t, self.step(k * self.dt, t))
        self.push, self.rate, self.t_rest, self.point, self.nrest = saved
        return out

    def _output(self, t, touch):
        ref, N = self.ref, self.ref.n
        ref._detect_until(t)
        rel = self.rel
        released = t - rel > 0
        resting = np.isfinite(self.t_rest)
        free_y = self.push[:, 1] == 0.0
        t_det = np.where(free_y, ref.t_detect, np.inf)
        landed = t >= t_det
        te = np.where(resting, self.t_rest, np.where(landed, t_det, t))
        pos, q, vel, om = _Rows(ref, np.arange(N)).air(np.where(released, te, rel))
        # the analytic ground (as without colliders): flat at a constant rate, lowest vertex lift up
        up = np.tile([0.0, 1.0, 0.0], (N, 1))
        with np.errstate(invalid="ignore", divide="ignore"):
            span = ref.t_land + self.settle - ref.t_detect
            frac_g = np.where(span > 0, np.clip((t - ref.t_detect) / np.where(span > 0, span, 1), 0, 1), 1.0)
        q_g = np.where((landed & ~resting)[:, None], turn_onto(q, up, np.where(landed, frac_g, 0.0)), q)
        pos = pos + self.push
        ext = extent(q_g, self.size, up)
        hit = landed | (released & (pos[:, 1] - ext <= self.ground))
        pos_g = np.where(hit[:, None], np.stack([pos[:, 0], self.ground + ext + self.lift, pos[:, 2]], 1), pos)
        # the push's rate adds to the motion; deflected in this step: no velocity into the surface
        v = vel + self.rate
        v = v - touch * np.minimum(dot(v, touch), 0)[:, None]
        v = np.where(hit[:, None], 0.0, v)
        # at rest on a surface
        frac = np.clip((t - self.t_rest) / self.settle, 0, 1)
        q_r = turn_onto(q, np.where(resting[:, None], self.nrest, up), np.where(resting, frac, 0.0))
        c_r = self.point + self.nrest * (extent(q_r, self.size, self.nrest) + self.lift)[:, None]
        c_r[:, 1] = np.maximum(c_r[:, 1], self.ground + extent(q_r, self.size, up) + self.lift)
        r = resting[:, None]
        return {"position": np.where(r, c_r, pos_g), "orientation": np.where(r, q_r, q_g),
                "velocity": np.where(r | ~released[:, None], 0.0, v),
                "landed": resting | (released & hit),
                "landing_time": np.where(resting, self.t_rest, np.where(released & hit, np.minimum(ref.t_land, t), np.inf))}


class _Rows:
    """The reference's in-air motion of a subset of its leaves."""

    def __init__(self, ref, rows):
        self.ref, self.rows = ref, rows

    def air(self, t):
        full = np.full(self.ref.n, np.nan)
        full[self.rows] = t
        full = np.where(np.isnan(full), self.ref.i["release_time"], full)
        pos, q, vel, om = self.ref._air(full)
        return pos[self.rows], q[self.rows], vel[self.rows], om[self.rows]
