"""Pure simulation kernels over Dr.Jit arrays: ``(drift state, packed constants, params, t) -> state``.

The frame step composes the parts of the model, each in its own module:

* :mod:`.pose` -- closed-form primitive motion (Eq. (5)). The records are played at their physical
  rate from the record position ``u = (ts - t_s,i) rate + P_i S`` samples (ts = time since release;
  the paper's ``(t - t_s) / T_i`` would stretch a record over a whole stage, so T_i only sets when
  stage i switches, at ``t_release + (T_1 + ... + T_i)`` times the leaf's own fall time,
  :func:`.streams.leaf_fall_time`). Every record is stored with
  its cumulative integrals ``C(u) = (X, Y, Z, Theta)(u)`` (:func:`.streams.motion_table`, the exact
  integral of the linearly interpolated velocity), so a leaf's pose is exact at any time: no
  substeps, no quaternion integration.
* :mod:`.wind` -- Eqs. (6)-(7), the only stepped term: the drift velocity relaxing towards the
  wind (drag time constant ``wind.response_time_s``), stepped exactly over each interval of the
  absolute grid ``t_k = k wind_dt_s``: two numbers along the wind, or x and z when keys turn it.
* :mod:`.contact` -- ground contact (found once per leaf at set-up) and settling flat.
* :mod:`.layout` / :mod:`.packing` -- the packed per-leaf tables the kernels read, and their set-up.

:func:`advance` runs wind steps k0 -> k1 in ONE kernel (a symbolic ``dr.while_loop`` with k0/k1
opaque) and builds the output :class:`LeafState` at k1 in the same kernel (its :class:`KernelOut`
part; ``landed`` stays lazy), so the state at grid
point k is bit-identical however the interval was chunked and a new frame never recompiles.
:func:`partial_step` does one step of length ``h < wind_dt_s`` for sub-frame times (opaque t: one
kernel for every offset). Both are ``dr.freeze``-recorded, so a frame replays its kernel without
re-tracing.

CPU layout (LLVM): leaves are sorted by release time and a leaf still on the tree takes its own
branch (``dr.if_stmt``, whole SIMD packets skip the rest): its drift state stays zero and it reads
only its tree constants; a released leaf reads its in-air constants and stage packet. The
constants are interleaved per group and packet-gathered inside the branch that reads them (arrays
used directly are loaded for every leaf), and every buffer a kernel gathers from is made by a
kernel (:func:`.packing.upload`): arrays made from numpy memory get per-lane gathers instead of
packet loads. Every simulation kernel is compiled at 16 lanes (:data:`SIM_WIDTH`,
:class:`.backend.llvm_packet_width`): Dr.Jit writes kernel outputs with non-temporal stores, and at
8 lanes (half a cache line) the frame kernel's 17 output streams overflow the write-combining buffers.
"""

from __future__ import annotations

import math

from leafpipe import backend
from leafpipe.sim import collide, contact
from leafpipe.sim.layout import KernelOut, PackedLeaf, PackedStreams, packed_leaf
from leafpipe.sim.packing import pack_streams
from leafpipe.sim.params import SimParams
from leafpipe.sim.pose import hang_pose
from leafpipe.sim.streams import LeafState
from leafpipe.sim.wind import DriftState, air_step, dr_if, drift_step, drift_xz, hang_step, rest_state

SIM_WIDTH = 16                       # LLVM packet width of the frame kernels (backend.llvm_packet_width)


def frame_width(p: SimParams) -> int:
    """The packet width of the frame kernels of a shot: :data:`SIM_WIDTH`, or with colliders the
    CPU's native width (:func:`.backend.native_llvm_width`): Embree's packet traversal must match
    the ISA it was dispatched for (measured: 16 lanes find no hits on an AVX2 CPU, 8 or 4 lanes
    crash on an AVX-512 one). Every frame kernel of a shot runs at the same width, so their bits
    agree."""
    return SIM_WIDTH if p.collide is None else (backend.native_llvm_width() or SIM_WIDTH)


def to_state(o: KernelOut) -> LeafState:
    """The :class:`LeafState` of a kernel output (no kernel: the derived fields stay lazy)."""
    return LeafState(position=o.position, orientation=o.orientation, velocity=o.velocity,
                     angular_velocity=o.omega,
                     landed=o.landing_time < math.inf, landing_time=o.landing_time)


def step_state(lf: PackedLeaf, p: SimParams, t_k, t_end, st: DriftState, col=None):
    """(DriftState, KernelOut) at t_end from the drift state at grid time t_k: one step and the
    output state, with the leaves still on the tree at t_end on their own (cheap) branch. With
    colliders (``p.collide``, ``col``: :mod:`.collide`) the step also tests contacts."""
    def f_hang(s):
        return hang_step(lf, p, t_end, s), tree_state(lf, p, t_end)

    def f_air(s):
        la = lf.in_air()
        if p.collide is None:
            out, pose = air_step(la, p, t_k, t_end, s, full=True)
            return out, leaf_state(la, p, t_end, out, pose)
        out, pose, extra = collide.air_step(la, p, col, t_k, t_end, s, full=True)
        return out, collide.output(la, p, t_end, out, pose, extra, leaf_state(la, p, t_end, out, pose))

    return dr_if(lf.t_rel >= t_end, f_hang, f_air, st, "hang_state")


def step_drift(lf: PackedLeaf, p: SimParams, t_k, t_end, st: DriftState, col=None) -> DriftState:
    """:func:`.wind.drift_step`, with the contact tests where the shot has colliders."""
    if p.collide is None:
        return drift_step(lf, p, t_k, t_end, st)
    return dr_if(lf.t_rel >= t_end, lambda s: hang_step(lf, p, t_end, s),
                 lambda s: collide.air_step(lf, p, col, t_k, t_end, s, full=False)[0], st, "hang_step")


def tree_state(lf: PackedLeaf, p: SimParams, t) -> KernelOut:
    """The output state of a leaf still on the tree at t: hanging pose, initial orientation."""
    import drjit as dr

    m = backend.current().module
    h_pos, h_vel = hang_pose(lf, p, t)
    q0 = dr.gather(m.Array4f, lf.pk.q0, lf.idx)
    return KernelOut(position=h_pos, orientation=q0, velocity=h_vel, omega=m.Array3f(dr.zeros(m.Float, lf.n)),
                     landing_time=dr.full(m.Float, math.inf, lf.n))


def leaf_state(lf: PackedLeaf, p: SimParams, t, st: DriftState, pose) -> KernelOut:
    """The output state at time t of a leaf released before t (:func:`tree_state` otherwise) from
    the drift state and the primitive pose at min(t, detection)."""
    import drjit as dr

    m = backend.current().module
    t_rel, t_det = lf.a[0], lf.a[1]
    released = t - t_rel > 0.0
    landed = t >= t_det
    (px, py, pz), q, vel, om = pose
    cs = st.contact                   # colliders: the push moves the leaf; one with a vertical part
    if cs is not None:                # voids the analytic landing (:mod:`.collide`)
        landed = landed & (cs.push_y == 0.0)
        px, py, pz = px + cs.push_x, py + cs.push_y, pz + cs.push_z
    size = lf.size
    q = contact.settle(lf, p, t, q, landed)
    # Ground: lowest vertex kept lift above the ground once landed; between contact grid points
    # (sub-frame times) a leaf that reaches the ground is landed there.
    ext = contact.half_extent_y(q, size)
    hit = landed | (released & (py - ext <= p.ground))
    (d_x, d_z), (u_x, u_z) = drift_xz(p, st)
    air = KernelOut(position=m.Array3f(px + d_x, py, pz + d_z), orientation=q,
                    velocity=m.Array3f(vel[0] + u_x, vel[1], vel[2] + u_z),
                    omega=m.Array3f(om[0], om[1], om[2]),
                    landing_time=dr.full(m.Float, math.inf, dr.width(t_rel)))
    return contact.ground(lf, p, t, air, ext, hit)


# ----------------------------------------------------------------------------- drivers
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


def _advance(st: DriftState, pk: PackedStreams, col, p: SimParams, n: int, k, k_last):
    import drjit as dr

    m = backend.current().module
    lf = packed_leaf(pk, n)

    def cond(k, s):
        return k < k_last

    def body(k, s):
        t_k = m.Float(k) * p.wind_dt
        k = k + 1
        return k, step_drift(lf, p, t_k, m.Float(k) * p.wind_dt, s, col)

    k, st = dr.while_loop((k, st), cond, body, labels=("k", "drift"), label="leafpipe.sim.advance")
    t_end = m.Float(k + 1) * p.wind_dt
    out, state = step_state(lf, p, m.Float(k) * p.wind_dt, t_end, st, col)
    dr.eval(out, state)
    return out, state


def advance(st: DriftState, pk: PackedStreams, p: SimParams, n: int, k0: int, k1: int, col=None):
    """Wind steps k0 -> k1 (t_k = k wind_dt) and the output state at k1, in one kernel (evaluated).
    The last step is outside the loop so that its primitive pose is also the output's. ``col``: the
    :class:`.collide.ColliderData` where ``p.collide`` is set."""
    import drjit as dr

    m = backend.current().module
    with backend.llvm_packet_width(frame_width(p)):
        out, o = _frozen(_advance)(st, pk, col, p, n, dr.opaque(m.UInt32, k0), dr.opaque(m.UInt32, k1 - 1))
    return out, to_state(o)


def _partial(st: DriftState, pk: PackedStreams, col, p: SimParams, n: int, k, t):
    import drjit as dr

    m = backend.current().module
    out = step_state(packed_leaf(pk, n), p, m.Float(k) * p.wind_dt, t, st, col)[1]
    dr.eval(out)
    return out


def partial_step(st: DriftState, pk: PackedStreams, p: SimParams, n: int, k: int, t: float, col=None) -> LeafState:
    """The output state at t (between grid points k and k + 1) from the drift state at k; evaluated."""
    import drjit as dr

    m = backend.current().module
    with backend.llvm_packet_width(frame_width(p)):
        return to_state(_frozen(_partial)(st, pk, col, p, n, dr.opaque(m.UInt32, k), dr.opaque(m.Float, t)))


def initial(pk: PackedStreams, p: SimParams, n: int, col=None):
    """(DriftState, LeafState) at t = 0 (grid point 0): every leaf hanging (or just released)."""
    import drjit as dr

    m = backend.current().module
    with backend.llvm_packet_width(frame_width(p)):
        lf = packed_leaf(pk, n)
        t0 = dr.opaque(m.Float, 0.0)
        st = rest_state(p, n)
        if p.collide is not None:
            st.contact = collide.initial_contact(n)
        s, out = step_state(lf, p, t0, t0, st, col)
        dr.make_opaque(s)
        dr.eval(s, out)
    return s, to_state(out)


def build_packed(cons, traj, geo, q0, table_np, p: SimParams, n: int) -> PackedStreams:
    """:func:`.packing.pack_streams` at the frame kernels' packet width (every simulation kernel runs
    at one width: LLVM picks other instructions for some operations at another width)."""
    with backend.llvm_packet_width(SIM_WIDTH):
        return pack_streams(cons, traj, geo, q0, table_np, p, n)
