"""Set-up of the packed per-leaf tables (:mod:`.layout`): stage rows, interleaved constants,
the kernel motion table, the landing search.

Every buffer a kernel gathers from is made by a kernel (:func:`upload`): arrays made from numpy
memory get per-lane gathers instead of packet loads. :func:`pack_streams` runs inside the frame
kernels' packet width (:func:`.kernels.build_packed`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from leafpipe import backend
from leafpipe.sim.contact import landing_search
from leafpipe.sim.layout import AIR_FLOATS, STAGE_ROW, TREE_FLOATS, PackedStreams, packed_leaf, table_eval
from leafpipe.sim.pose import (SWITCH_BLEND_S, axis_angle, flutter_axis, offset_rotation, primitive_pose, quat_mul,
                               switch_blend, to_world)
from leafpipe.sim.streams import N_STAGES, SWAY_HZ, SWAY_VERTICAL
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


def _release_position(cons, p: SimParams):
    """Each leaf's position at its release: the hanging position then."""
    import drjit as dr

    dx, dz = p.wind_dir
    ws = 2.0 * math.pi * SWAY_HZ
    s_sw, c_sw = dr.sincos(ws * cons.release_time + cons.sway_phase)
    amp = cons.sway_amp
    a = cons.anchor
    return (a[0] + amp * s_sw * dx, a[1] + (amp * SWAY_VERTICAL) * (2.0 * s_sw * c_sw), a[2] + amp * s_sw * dz)


def _stage_rows(table, cons, traj, q, pos, p: SimParams, n: int, n_var: int):
    """The stage planes (:data:`.layout.STAGE_ROW` vectors per leaf and stage), from the position
    and orientation at the release.

    Stage i starts at the end of stage i-1 (position and orientation continuous): B_i is chosen so
    that ``B_i + fall_scale R(psi) C(u)`` is the leaf's position in stage i, and the jump (dv, dw)
    of the velocity and angular velocity there (the previous stage's values at its end, its own
    blend included, less this stage's) is what :func:`.pose.switch_blend` fades out.
    """
    import drjit as dr

    m = backend.current().module
    idx = dr.arange(m.UInt32, n)
    fs, ch, sh = cons.fall_scale, cons.heading[0], cons.heading[1]
    stage = dr.zeros(m.Float, n * N_STAGES * STAGE_ROW * 4)
    v_old = om_old = None
    for i in range(N_STAGES):
        base = (traj.labels[i] * n_var + traj.variants[i]) * (p.n_samples + 1)
        u_off = traj.rec_offset[i]
        ts0 = m.Float(0.0) if i == 0 else traj.stage_end[i - 1]
        hel = m.Float(dr.select(((traj.helical >> i) & 1) != 0, 1.0, 0.0))
        v0, c0 = table_eval(table, base, dr.fma(ts0, p.rate_hz, u_off), p)
        w0 = to_world(ch, sh, fs, c0[0], c0[1], c0[2])
        b = m.Array4f(pos[0] - w0[0], pos[1] - w0[1], pos[2] - w0[2], c0[3])
        if v_old is None:
            dv, dw = (m.Float(0.0),) * 3, (m.Float(0.0),) * 2
        else:
            vn = to_world(ch, sh, fs, v0[0], v0[1], v0[2])
            ax0, az0 = flutter_axis(ch, sh, fs, v0, hel > 0.5)
            dv = tuple(v_old[j] - vn[j] for j in range(3))
            dw = (om_old[0] - ax0 * v0[3], om_old[1] - az0 * v0[3])
        sv = i * n + idx
        _scatter_vecs(stage, sv, STAGE_ROW, 0, b)
        _scatter_vecs(stage, sv, STAGE_ROW, 1, q)
        _scatter_vecs(stage, sv, STAGE_ROW, 2, m.Array4f(u_off, m.Float(base), hel, dw[1]))
        _scatter_vecs(stage, sv, STAGE_ROW, 3, m.Array4f(dv[0], dv[1], dv[2], dw[0]))
        if i < N_STAGES - 1:
            v1, c1 = table_eval(table, base, dr.fma(traj.stage_end[i], p.rate_hz, u_off), p)
            f_w, off = switch_blend((traj.stage_end[i] - ts0) * (1.0 / SWITCH_BLEND_S))
            w1 = to_world(ch, sh, fs, c1[0], c1[1], c1[2])
            pos = tuple(b[j] + w1[j] + dv[j] * off for j in range(3))
            ax, az = flutter_axis(ch, sh, fs, v1, hel > 0.5)
            q = quat_mul(axis_angle(ax, az, c1[3] - b[3]), quat_mul(offset_rotation(dw[0], dw[1], off), q))
            q = q * dr.rsqrt(dr.squared_norm(q))
            vw = to_world(ch, sh, fs, v1[0], v1[1], v1[2])
            v_old = tuple(vw[j] + dv[j] * f_w for j in range(3))
            om_old = (ax * v1[3] + dw[0] * f_w, az * v1[3] + dw[1] * f_w)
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
    table = upload(m, kernel_table(table_np))
    q_tree = m.Array4f(q0)
    r_pos = _release_position(cons, p)
    stage = _stage_rows(table, cons, traj, q_tree, r_pos, p, n, int(table_np.shape[1]))
    ends, a = traj.stage_end, cons.anchor
    inf = dr.full(m.Float, math.inf, n)
    rel = m.Float(cons.release_time)
    dr.eval(rel)
    air = _interleave(m, idx, n, AIR_FLOATS, [inf, cons.wind_i, cons.fall_scale, cons.lift, ends[0], ends[1],
                                              ends[2], ends[3], cons.heading[0], cons.heading[1], geo.size[0],
                                              geo.size[1], inf, r_pos[0], r_pos[1], r_pos[2]])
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
    dr.scatter(tree, gust_coordinate(p, p_rel), idx * TREE_FLOATS + 5)
    dr.eval(tree)
    return pk
