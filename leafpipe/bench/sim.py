"""``leafpipe bench sim``: Dr.Jit kernels vs the numpy reference, in one process, as one JSON object.

Timing is with ``dr.sync_thread()`` around each frame. The first frame (kernel compile) is timed
separately (``compile_ms``); later frames must compile nothing (``kernels_compiled_after_first``,
from ``dr.kernel_history``). ``bytes_per_leaf`` is what one frame's kernel reads and writes per leaf in
DRAM-streamed buffers, averaged over the timed frames: every leaf reads its release time and the
drift state (4 floats) and writes the drift state and the output state (position 3, orientation 4,
velocity 3, angular velocity 3, landing time 1 float; ``landed`` (= landing time < inf) is a lazy
expression, not written by the frame kernel, so not counted); a leaf still on the tree at
the frame time also reads its tree constants (8 floats) and orientation (4 floats), a released leaf
its in-air constants (16 floats) and its current stage's packet (4 x float4)
(``released_fraction_timed``; a leaf released within the step also reads the tree constants, not
counted). The motion table (3 MB, shared by all leaves) is cache-resident and not counted.
``measured_bandwidth_gbps`` is a Dr.Jit streaming copy (``y = x + 0.5``, read + write) of 32M
floats measured in the same run; ``bandwidth_fraction`` = bytes_per_leaf * N / time / bandwidth.
The numpy baseline runs on at most ``numpy_leaves`` leaves and is scaled per leaf to N (stated in
the JSON). Everything above runs with ``collision.enabled: false``; ``colliders``
(:mod:`.collide`) times the in-air frames with the shot's colliders plus a generated set piece of
at least 100k triangles against the same frames without, interleaved in the same run.

``regimes`` times the same kernel in two extreme windows of the same shot, in the same run: frames
right after the shot start (almost every leaf still on the tree) and frames just after the last
release (every leaf in the air, few landed), each with its released fraction, bytes per leaf and
bandwidth fraction, and ``core_ns_per_leaf`` (time x threads / N), so that where a frame's time
goes, and how far a regime is from the streaming rate, can be read off one JSON object.
"""

from __future__ import annotations

import math
import resource
import time

import numpy as np

# Per leaf and frame (see the module docstring).
from leafpipe.sim.layout import AIR_FLOATS, STAGE_ROW, TREE_FLOATS  # noqa: E402

DRIFT_BYTES = 2 * 4 * 4
OUTPUT_BYTES = 4 * (3 + 4 + 3 + 3 + 1)      # position, orientation, velocity, angular velocity, landing time
COMMON_BYTES = 4 + DRIFT_BYTES + OUTPUT_BYTES                  # release time, drift in/out, output
BYTES_PER_LEAF_TREE = COMMON_BYTES + 4 * (TREE_FLOATS + 4)     # + tree constants and orientation
BYTES_PER_LEAF = COMMON_BYTES + 4 * AIR_FLOATS + 16 * STAGE_ROW  # a released leaf


def measure_bandwidth_gbps(m, n: int = 32 << 20) -> float:
    import drjit as dr

    x = dr.arange(m.Float, n)
    dr.eval(x)
    best = float("inf")
    for _ in range(4):
        dr.sync_thread()
        t0 = time.perf_counter()
        y = x + 0.5
        dr.eval(y)
        dr.sync_thread()
        best = min(best, time.perf_counter() - t0)
        del y
    return 2 * 4 * n / best / 1e9


FLOOR_BYTES = 4 * (3 + 4 + 1 + 1 + 1) + 4 * (3 + 4 + 3)   # read position, orientation, record
#                                          position, record, W_I; write position, orientation, velocity


def floor_kernels(sim, frame: int, bw_gbps: float, reps: int = 8) -> dict:
    """A lower bound for this machine: the least an in-air step of the issue's model needs, as one
    stateful kernel at the simulation's packet width, timed in the same run. Per leaf it reads the
    position, orientation, record position, record and W_I, and writes position, orientation and
    velocity (:data:`FLOOR_BYTES`); ``stream`` does only that (plus a few arithmetic operations),
    ``+table`` adds the Eq. (5) sample (an 8-float packet gather of the motion table and the
    interpolation), ``+wind`` the Eq. (6)-(7) wind, ``+rotation`` the orientation update (a
    quaternion rotation by the record's angular rate, about the leaf's local z axis), ``all`` all
    three. None has stages, ground
    contact, settling or sub-frame times. ms per frame and bandwidth fraction each."""
    import drjit as dr

    from leafpipe import backend
    from leafpipe.sim.kernels import SIM_WIDTH
    from leafpipe.sim.layout import TABLE_FLOATS
    from leafpipe.sim.wind import wind_speed

    m = backend.current().module
    n, p = sim.n, sim.params
    st = sim.state_at(frame)
    pos0 = [m.Float(st.position[j]) for j in range(3)]
    q0 = [m.Float(st.orientation[j]) for j in range(4)]
    n_var = int(sim.dataset.samples.shape[1])
    base = (m.UInt32(sim.traj.labels[0]) * n_var + m.UInt32(sim.traj.variants[0])) * (p.n_samples + 1)
    u0, wi = m.Float(sim.traj.rec_offset[0]), m.Float(sim.cons.wind_i)
    dr.eval(pos0, q0, base, u0, wi)
    table = sim.packed.table
    dx, dz = p.wind_dir
    t0 = sim.time_of(frame)

    def step(table_on, wind_on, rot_on, t, a):
        pos0, q0, base, u0, wi, table = a["pos"], a["q"], a["base"], a["u0"], a["wi"], a["table"]
        u = dr.maximum(dr.fma(t, p.rate_hz, u0), 0.0)
        i0 = dr.minimum(m.UInt32(u), p.n_samples - 1)
        fr = u - m.Float(i0)
        if table_on:   # (v_n, v_(n+1) - v_n) of the entry: the first 8 of its TABLE_FLOATS
            g = dr.gather(m.ArrayXf, table, (base + i0) * (TABLE_FLOATS // 8), shape=(8, n))
        else:
            g = [fr * (0.25 * j) for j in range(8)]
        v = [dr.fma(fr, g[4 + j], g[j]) for j in range(4)]
        xw = pos0[0] * dx + pos0[2] * dz
        vw = wi * (wind_speed(p, t, xw) if wind_on else dr.fma(xw, 0.01, p.wind_base))
        vel = (dr.fma(vw, dx, v[0]), v[1], dr.fma(vw, dz, v[2]))
        pos = [dr.fma(vel[j], 1.0 / float(sim.fps), pos0[j]) for j in range(3)]
        half = (0.5 / float(sim.fps)) * v[3]
        if rot_on:
            sn, cs = dr.sincos(half)
        else:
            sn, cs = half, 1.0 - half * half
        q = (cs * q0[0] + sn * q0[1], cs * q0[1] - sn * q0[0], cs * q0[2] + sn * q0[3], cs * q0[3] - sn * q0[2])
        out = pos + list(q) + list(vel)
        dr.eval(out)

    arrays = {"pos": pos0, "q": q0, "base": base, "u0": u0, "wi": wi, "table": table}
    frozen = dr.freeze(step)      # replayed like the frame kernels: no tracing in the timed part
    res = {}
    for name, flags in (("stream", (0, 0, 0)), ("+table", (1, 0, 0)), ("+wind", (0, 1, 0)),
                        ("+rotation", (0, 0, 1)), ("all", (1, 1, 1))):
        times = []
        with backend.llvm_packet_width(SIM_WIDTH):
            for r in range(reps + 1):
                t = dr.opaque(m.Float, t0 + r / float(sim.fps))
                dr.sync_thread()
                t1 = time.perf_counter()
                frozen(*flags, t, arrays)
                dr.sync_thread()
                times.append(time.perf_counter() - t1)
        ms = float(np.median(times[1:])) * 1e3
        res[name] = {"ms_per_frame": round(ms, 3),
                     "bandwidth_fraction": round(FLOOR_BYTES * n / (ms / 1e3) / (bw_gbps * 1e9), 3)}
    res["bytes_per_leaf"] = FLOOR_BYTES
    return res


def _sim_packet_width():
    """The LLVM packet width the simulation kernels run at (what the width context gives)."""
    from leafpipe import backend
    from leafpipe.sim.kernels import SIM_WIDTH

    with backend.llvm_packet_width(SIM_WIDTH):
        return backend.llvm_width()


def _time_frames(sim, frames) -> list[float]:
    """Seconds of ``sim.state_at`` for each of ``frames``, in order (timed with ``dr.sync_thread``)."""
    import drjit as dr

    out = []
    for f in frames:
        t = time.perf_counter()
        sim.state_at(f)
        dr.sync_thread()
        out.append(time.perf_counter() - t)
    return out


def _regime(sim, frames, bw_gbps: float, threads: int) -> dict:
    """Timing of one window of frames (the first is seeked to, not timed): ms per frame, released
    fraction, bytes, bandwidth fraction."""
    import drjit as dr

    sim.state_at(frames[0])
    dr.sync_thread()
    times = _time_frames(sim, frames[1:])
    rel = np.asarray(sim.cons.release_time)
    released = float(np.mean([(rel < sim.time_of(f)).mean() for f in frames[1:]])) if sim.n else 0.0
    ms = float(np.mean(times)) * 1e3
    bpl = BYTES_PER_LEAF_TREE + (BYTES_PER_LEAF - BYTES_PER_LEAF_TREE) * released
    return {"frames": [frames[1], frames[-1]], "ms_per_frame": round(ms, 3),
            "released_fraction": round(released, 3), "bytes_per_leaf": round(bpl, 1),
            "bandwidth_fraction": round(bpl * sim.n / (ms / 1e3) / (bw_gbps * 1e9), 3),
            "core_ns_per_leaf": round(ms * 1e6 * threads / max(sim.n, 1), 2)}


def run_bench(loaded, leaves: int, frames: int, numpy_leaves: int = 100_000, warm_s: float = 1.0) -> dict:
    """Benchmark ``frames`` consecutive frames starting ``warm_s`` after the shot start."""
    import drjit as dr

    from leafpipe import backend
    from leafpipe.sim import LeafSim
    from leafpipe.sim.reference import ReferenceSim

    from leafpipe.bench.collide import collide_regime

    b = backend.current()
    m = b.module
    shot = loaded.shot.model_copy(update={"collision": loaded.shot.collision.model_copy(update={"enabled": False})})
    sim = LeafSim(shot, base_dir=loaded.base_dir)
    f0 = shot.frames.start + int(round(warm_s * float(shot.frames.rate)))
    dr.sync_thread()
    t0 = time.perf_counter()
    sim.state_at(shot.frames.start + 1)       # first frame: traces and compiles the step kernel
    dr.sync_thread()
    compile_ms = (time.perf_counter() - t0) * 1e3
    sim.state_at(f0 + 1)                      # seek to the benchmarked window
    dr.sync_thread()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()                       # clear
    times = _time_frames(sim, range(f0 + 2, f0 + 2 + frames))
    rss_sim_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    hist = dr.kernel_history()
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    compiled = sum(1 for k in hist if not k.get("cache_hit", True))
    launched = len(hist)
    dr_ms = float(np.mean(times)) * 1e3

    # numpy reference on a subset of the same leaves (same streams, same order), scaled per leaf.
    n_np = min(numpy_leaves, sim.n)
    inputs = {k: v[:n_np] for k, v in sim.reference_inputs().items()}
    ref = ReferenceSim(inputs, sim.params, sim.dataset.samples)
    ref.state_at_time(sim.time_of(f0 + 1))
    np_times = []
    for f in range(f0 + 2, f0 + 2 + max(1, min(frames, 5))):
        t = time.perf_counter()
        ref.state_at_time(sim.time_of(f))
        np_times.append(time.perf_counter() - t)
    np_ms = float(np.mean(np_times)) * 1e3 * sim.n / n_np

    bw = measure_bandwidth_gbps(m)
    threads = int(dr.thread_count()) if hasattr(dr, "thread_count") else 1
    rel_np = np.asarray(sim.cons.release_time)
    start = shot.frames.start
    k = min(6, max(2, frames))
    last_release = float(rel_np.max()) if sim.n else 0.0
    f_air = start + int(math.ceil(last_release * float(shot.frames.rate))) + 1
    regimes = {"on_tree": _regime(sim, list(range(start, start + k + 1)), bw, threads),
               "in_air": _regime(sim, list(range(f_air, f_air + k + 1)), bw, threads)}
    floor = floor_kernels(sim, f_air, bw)
    regimes["in_air"]["landed_fraction"] = round(float(np.asarray(sim.state_at(f_air + k).landed).mean()), 3) \
        if sim.n else 0.0
    # the in-air window continued (no seek back): without colliders (this sim) and with
    colliders = collide_regime(loaded, sim, list(range(f_air + k, f_air + 2 * k + 1)))
    rel_timed = float(np.mean([(rel_np < sim.time_of(f)).mean() if sim.n else 0.0
                               for f in range(f0 + 2, f0 + 2 + frames)]))
    bytes_per_leaf = BYTES_PER_LEAF_TREE + (BYTES_PER_LEAF - BYTES_PER_LEAF_TREE) * rel_timed
    moved = bytes_per_leaf * sim.n
    st = sim.state_at(f0 + 1 + frames)
    landed = float(np.asarray(st.landed).mean()) if sim.n else 0.0
    released = float((np.asarray(sim.cons.release_time) < sim.time_of(f0 + 1 + frames)).mean())
    return {
        "backend": b.name, "leaves": sim.n, "frames": frames, "first_frame": f0,
        "steps_per_frame": float(1.0 / float(shot.frames.rate) / sim.params.wind_dt),
        "drjit_ms_per_frame": round(dr_ms, 3), "drjit_ms_min": round(min(times) * 1e3, 3),
        "numpy_ms_per_frame": round(np_ms, 3), "numpy_leaves": n_np,
        "numpy_scaled_per_leaf": n_np != sim.n,
        "ratio": round(np_ms / dr_ms, 2),
        "bytes_per_leaf": round(bytes_per_leaf, 1),
        "bytes_per_leaf_released": BYTES_PER_LEAF, "bytes_per_leaf_on_tree": BYTES_PER_LEAF_TREE,
        "released_fraction_timed": round(rel_timed, 3),
        "measured_bandwidth_gbps": round(bw, 2),
        "bandwidth_method": "drjit streaming y = x + 0.5 over 32M float32 (read + write), best of 4",
        "bandwidth_fraction": round(moved / (dr_ms / 1e3) / (bw * 1e9), 3),
        "compile_ms": round(compile_ms, 1),
        "kernels_compiled_after_first": compiled, "kernels_per_frame": round(launched / frames, 2),
        "released_fraction_end": round(released, 3), "landed_fraction_end": round(landed, 3),
        "peak_rss_mb": round(rss_sim_mb, 1),
        "peak_rss_note": "high-water mark after the Dr.Jit part (before the numpy baseline and the bandwidth test)",
        "peak_rss_mb_total": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "threads": threads,
        "packet_width": _sim_packet_width() if b.name == "llvm" else None,
        "regimes": regimes,
        "colliders": colliders,
        "floor_kernels": floor,
    }
