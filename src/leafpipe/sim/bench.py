"""``leafpipe bench sim``: Dr.Jit kernels vs the numpy reference, in one process, as one JSON object.

Timing is with ``dr.sync_thread()`` around each frame. The first frame (kernel compile) is timed
separately (``compile_ms``); later frames must compile nothing (``kernels_compiled_after_first``,
from ``dr.kernel_history``). ``bytes_per_leaf`` is what one frame's kernel reads and writes per leaf in
DRAM-streamed buffers, averaged over the timed frames: every leaf reads its release time and the
drift state (4 floats) and writes the drift state and the output state (position 3, orientation 4,
velocity 3, angular velocity x and z 2, landing time 1 float; the angular velocity's y component
(always zero) and ``landed`` (= landing time < inf) are lazy expressions, not written by the
frame kernel, so not counted); a leaf still on the tree at
the frame time also reads its tree constants (8 floats) and orientation (4 floats), a released leaf
its in-air constants (16 floats) and its current stage's packet (3 x float4)
(``released_fraction_timed``; a leaf released within the step also reads the tree constants, not
counted). The motion table (3 MB, shared by all leaves) is cache-resident and not counted.
``measured_bandwidth_gbps`` is a Dr.Jit streaming copy (``y = x + 0.5``, read + write) of 32M
floats measured in the same run; ``bandwidth_fraction`` = bytes_per_leaf * N / time / bandwidth.
The numpy baseline runs on at most ``numpy_leaves`` leaves and is scaled per leaf to N (stated in
the JSON).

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
from .kernels import AIR_FLOATS, STAGE_ROW, TREE_FLOATS  # noqa: E402

DRIFT_BYTES = 2 * 4 * 4
OUTPUT_BYTES = 4 * (3 + 4 + 3 + 2 + 1)      # position, orientation, velocity, omega (x, z), landing time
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


def _sim_packet_width():
    """The LLVM packet width the simulation kernels run at (what the width context gives)."""
    from .. import backend
    from .kernels import SIM_WIDTH

    with backend.llvm_packet_width(SIM_WIDTH):
        return backend.llvm_width()


def _time_frames(sim, frames) -> list[float]:
    """Seconds per frame of ``sim.state_at`` over consecutive ``frames`` (the first one is seeked
    to and not timed)."""
    import drjit as dr

    sim.state_at(frames[0])
    dr.sync_thread()
    out = []
    for f in frames[1:]:
        t = time.perf_counter()
        sim.state_at(f)
        dr.sync_thread()
        out.append(time.perf_counter() - t)
    return out


def _regime(sim, frames, bw_gbps: float, threads: int) -> dict:
    """Timing of one window of frames: ms per frame, released fraction, bytes, bandwidth fraction."""
    times = _time_frames(sim, frames)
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

    from .. import backend
    from . import LeafSim
    from .reference import ReferenceSim

    b = backend.current()
    m = b.module
    shot = loaded.shot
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
    times = []
    for f in range(f0 + 2, f0 + 2 + frames):
        t = time.perf_counter()
        sim.state_at(f)
        dr.sync_thread()
        times.append(time.perf_counter() - t)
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
    regimes["in_air"]["landed_fraction"] = round(float(np.asarray(sim.state_at(f_air + k).landed).mean()), 3) \
        if sim.n else 0.0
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
    }
