"""Set-up of the packed per-leaf tables (:mod:`.layout`): stage rows, interleaved constants,
the kernel motion table, the landing search.

Every buffer a kernel gathers from is made by a kernel (:func:`upload`): arrays made from numpy
memory get per-lane gathers instead of packet loads. :func:`pack_streams` runs inside the frame
kernels' packet width (:func:`.kernels.build_packed`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from leafpipe import backend
from leafpipe.sim.contact import landing_search
from leafpipe.sim.layout import AIR_FLOATS, STAGE_ROW, TREE_FLOATS, PackedStreams, packed_leaf, table_eval
from leafpipe.sim.pose import (SWITCH_BLEND_S, body_rotation, offset_rotation, primitive_pose, quat_conj, quat_mul,
                               sway, switch_blend, to_world)
from leafpipe.sim.streams import N_STAGES, PLANAR_LABELS
from leafpipe.sim.wind import gust_coordinate

if TYPE_CHECKING:
    from leafpipe.sim.params import SimParams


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


def _scatter_vecs(buf, idx, stride_vecs, offset_vec, vec):
    import drjit as dr

    for j in range(4):
        dr.scatter(buf, vec[j], (idx * stride_vecs + offset_vec) * 4 + j)


def _interleave(m, idx, n: int, w: int, cols):
    """A Float of w floats per leaf: column j holds cols[j] (zero where None); evaluated."""
    import drjit as dr

    buf = dr.zeros(m.Float, n * w)
    for j, c in enumerate(cols):
        if c is not None:
            dr.scatter(buf, c, idx * w + j)
    dr.eval(buf)
    return buf


def _release_state(cons, p: SimParams):
    """Each leaf's position and velocity at its release: the hanging pose then (:func:`.pose.sway`)."""
    return sway(cons.anchor, cons.sway_phase, cons.sway_amp, p, cons.release_time)


def heading_rates(table_np, rate_hz: float):
    """Mean heading rate Omega_h (rad/s) of every record (6, V): the winding of its horizontal
    velocity's heading over one loop (an integer number of turns) over the loop's length; 0 for the
    planar primitives (their orientation has no yaw)."""
    import numpy as np

    v = np.asarray(table_np, dtype=np.float64)[..., :3]
    n_s = v.shape[2] - 1
    heading = np.unwrap(np.arctan2(-v[..., 2], v[..., 0]), axis=2)
    turns = np.round((heading[:, :, -1] - heading[:, :, 0]) / (2 * np.pi))
    turns[list(PLANAR_LABELS)] = 0.0
    return (2 * np.pi * rate_hz / n_s) * turns


def _stage_rows(table, cons, traj, q, release, p: SimParams, n: int, n_var: int, omega_h):
    """The stage planes (:data:`.layout.STAGE_ROW` vectors per leaf and stage), from the position,
    velocity (``release``) and orientation at the release.

    Stage i starts at the end of stage i-1 (position and orientation continuous): B_i is chosen so
    that ``B_i + fall_scale R(psi) C(u)`` is the leaf's position in stage i, ``q_body = Q(start)^-1
    q_start`` so that ``Q(t) q_body`` (:func:`.pose.body_rotation`) is its orientation, and the jump
    (dv, dw) of the velocity and angular velocity there (the previous stage's values at its end, its
    own blend included, less this stage's) is what :func:`.pose.switch_blend` fades out. The
    release is the first switch: from the hanging leaf's velocity and its zero angular velocity to
    stage 0's, so a released leaf starts from (nearly) rest and takes up its primitive motion with
    the blend's time constant W/6.
    """
    import drjit as dr

    m = backend.current().module
    idx = dr.arange(m.UInt32, n)
    fs, ch, sh = cons.fall_scale, cons.heading[0], cons.heading[1]
    stage = dr.zeros(m.Float, n * N_STAGES * STAGE_ROW * 4)
    om_table = m.Float(np.asarray(omega_h, dtype=np.float32).ravel())
    pos, v_old = release
    om_old = (m.Float(0.0),) * 3
    for i in range(N_STAGES):
        base = (traj.labels[i] * n_var + traj.variants[i]) * (p.n_samples + 1)
        om_h = dr.gather(m.Float, om_table, traj.labels[i] * n_var + traj.variants[i])
        u_off = traj.rec_offset[i]
        ts0 = m.Float(0.0) if i == 0 else traj.stage_end[i - 1]
        u0 = dr.fma(ts0, p.rate_hz, u_off)
        v0, c0, a0 = table_eval(table, base, u0, p, accel=True)
        w0 = to_world(ch, sh, fs, c0[0], c0[1], c0[2])
        q_s, om_s = body_rotation(ch, sh, fs, v0, a0, c0[3], u0, om_h, m.Float(0.0), p)
        q_body = quat_mul(quat_conj(q_s), q)
        vn = to_world(ch, sh, fs, v0[0], v0[1], v0[2])
        dv = tuple(v_old[j] - vn[j] for j in range(3))
        dw = tuple(om_old[j] - om_s[j] for j in range(3))
        sv = i * n + idx
        b = m.Array4f(pos[0] - w0[0], pos[1] - w0[1], pos[2] - w0[2], dw[1])
        _scatter_vecs(stage, sv, STAGE_ROW, 0, b)
        _scatter_vecs(stage, sv, STAGE_ROW, 1, q_body)
        _scatter_vecs(stage, sv, STAGE_ROW, 2, m.Array4f(u_off, m.Float(base), om_h, dw[2]))
        _scatter_vecs(stage, sv, STAGE_ROW, 3, m.Array4f(dv[0], dv[1], dv[2], dw[0]))
        if i < N_STAGES - 1:
            u1 = dr.fma(traj.stage_end[i], p.rate_hz, u_off)
            v1, c1, a1 = table_eval(table, base, u1, p, accel=True)
            x_b = (traj.stage_end[i] - ts0) * (1.0 / SWITCH_BLEND_S)
            f_w, off = switch_blend(x_b)
            w1 = to_world(ch, sh, fs, c1[0], c1[1], c1[2])
            pos = tuple(b[j] + w1[j] + dv[j] * off for j in range(3))
            q_e, om_e = body_rotation(ch, sh, fs, v1, a1, c1[3], u1, om_h, x_b, p)
            q = quat_mul(offset_rotation(dw[0], dw[1], dw[2], off), quat_mul(q_e, q_body))
            q = q * dr.rsqrt(dr.squared_norm(q))
            vw = to_world(ch, sh, fs, v1[0], v1[1], v1[2])
            v_old = tuple(vw[j] + dv[j] * f_w for j in range(3))
            om_old = tuple(om_e[j] + dw[j] * f_w for j in range(3))
        dr.eval(stage, pos, q, v_old, om_old)
    return stage


def pack_streams(cons, traj, geo, q0, table_np, p: SimParams, n: int) -> PackedStreams:
    """Interleave the per-leaf constants, derive the stage rows and find each leaf's landing.

    Args:
        cons, traj, geo: the leaves' :class:`.streams.MotionConstants`, :class:`.streams.TrajectoryStreams`
            and :class:`.streams.GeometricStreams`.
        q0: the leaves' orientation on the tree (Array4f).
        table_np: the host motion table (:func:`.streams.motion_table`).
        p: the shot's kernel constants.
        n: number of leaves.

    Returns:
        :class:`.layout.PackedStreams`, evaluated.
    """
    import drjit as dr

    m = backend.current().module
    idx = dr.arange(m.UInt32, n)
    cons, never = _finite_release(m, cons)
    table = upload(m, kernel_table(table_np))
    q_tree = m.Array4f(q0)
    r_pos, r_vel = _release_state(cons, p)
    q_start = m.Array4f(cons.flight_q) if p.release_turn else q_tree    # where the fall's orientation starts
    stage = _stage_rows(table, cons, traj, q_start, (r_pos, r_vel), p, n, int(table_np.shape[1]),
                        heading_rates(table_np, p.rate_hz))
    ends, a = traj.stage_end, cons.anchor
    inf = dr.full(m.Float, math.inf, n)
    rel = m.Float(cons.release_time)
    dr.eval(rel)
    air = _interleave(m, idx, n, AIR_FLOATS, [inf, cons.wind_i, cons.fall_scale, cons.lift, ends[0], ends[1],
                                              ends[2], ends[3], cons.heading[0], cons.heading[1], geo.size[0],
                                              geo.size[1], inf])
    tree = _interleave(m, idx, n, TREE_FLOATS, [a[0], a[1], a[2], cons.sway_phase, cons.sway_amp, None, None, None])
    pk = PackedStreams(t_rel=rel, air=air, stage=stage, tree=tree, table=table,
                       q0=_interleave(m, idx, n, 4, list(q_tree)))
    t_det, t_land = landing_search(pk, p, n)
    dr.scatter(air, t_det, idx * AIR_FLOATS + 0)
    dr.scatter(air, t_land, idx * AIR_FLOATS + 12)
    dr.eval(air)
    # The gust coordinate at the release (the same traced code as in the frame kernels, so the same
    # bits): the first air step of a leaf starts from it.
    p_rel = primitive_pose(packed_leaf(pk, n), p, rel, full=False)[0]
    dr.scatter(tree, gust_coordinate(p, p_rel, rel), idx * TREE_FLOATS + 5)
    dr.eval(tree)
    if never is not None:
        _never_release(m, pk, never, idx)
    return pk


def _finite_release(m, cons):
    """(cons, never): the leaves that never release (release time +inf, ``release.fraction``) get a
    stand-in release time 0 for the set-up (stage rows, landing search: finite, never read), and
    ``never`` marks them (None when every leaf releases: nothing changes)."""
    import dataclasses

    import drjit as dr

    rel = m.Float(cons.release_time)
    never = ~dr.isfinite(rel)
    if not dr.any(never):
        return cons, None
    return dataclasses.replace(cons, release_time=dr.select(never, 0.0, rel)), never


def _never_release(m, pk: PackedStreams, never, idx) -> None:
    """Release, detection and landing times +inf for the leaves ``never``: the frame kernels keep
    them on the tree's branch (``t_rel >= t``) at every time, and they never land."""
    import drjit as dr

    pk.t_rel = dr.select(never, math.inf, pk.t_rel)
    for col in (0, 12):
        dr.scatter(pk.air, math.inf, idx * AIR_FLOATS + col, never)
    dr.eval(pk.t_rel, pk.air)
