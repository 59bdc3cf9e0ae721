"""``leafpipe bench table2``: the paper's Table 2 experiment, reproduced side by side on this machine.

Li et al. 2015 compare two ways of animating N falling leaves:

* **approach 1** (Xie and Miyata 2014): a trajectory is computed for each leaf ahead of time and
  stored; every frame, the CPU updates the leaves from the stored data. Here: the same leaves, from
  the same features and dataset, are simulated by leafpipe once over every frame of their falls
  and stored per leaf, aligned at its release frame, as float32 ``(K, N, 7)`` (position and
  orientation, ``K`` frames of the longest fall); the per-frame update is a numpy gather of each
  leaf's sample at ``frame - release_frame`` (clamped: hanging leaves show their first sample,
  landed ones their last) into the ``(N, 7)`` buffer a renderer reads.
* **approach 2** (the paper's, leafpipe's): the trajectories are rebuilt each frame from the
  15-value features by the Dr.Jit kernels (:class:`leafpipe.sim.LeafSim.state_at`).

Each (approach, leaf count) runs in a fresh child process, so its peak memory (``ru_maxrss``) is
its own. Per row: ms per frame (mean over the timed frames, at least ``frames`` consecutive ones
from the frame the last leaf is released and at least a second of them; Dr.Jit timed with
``dr.sync_thread``),
fps equivalent, bytes held per leaf (resident memory grown by building the approach, over N),
peak RSS and CPU use (process CPU time over wall time, as a share of this machine's cores, during
the timed frames). An approach-1 row whose estimated memory (its bytes per leaf measured at the
largest count that ran, times N) exceeds ``memory_fraction`` of this machine's memory is not run:
it is computed from the measured per-leaf figures and marked ``estimated``; it never runs into swap.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import resource
import time

import numpy as np

COUNTS = (1_000, 10_000, 50_000, 100_000, 1_000_000)
#: Table 2 of Li et al. 2015 (fps / CPU %); the first approach-2 cell is our reading of the table.
PAPER = [
    {"leaves": 1_000, "approach1": {"fps": 124, "cpu_pct": 17}, "approach2": {"fps": 450, "cpu_pct": 13}},
    {"leaves": 10_000, "approach1": {"fps": 65, "cpu_pct": 21}, "approach2": {"fps": 350, "cpu_pct": 15}},
    {"leaves": 50_000, "approach1": {"fps": 14, "cpu_pct": 45}, "approach2": {"fps": 220, "cpu_pct": 15}},
    {"leaves": 100_000, "approach1": {"fps": 3, "cpu_pct": 63}, "approach2": {"fps": 164, "cpu_pct": 15}},
    {"leaves": 1_000_000, "approach1": {"fps": 0.05, "cpu_pct": 89}, "approach2": {"fps": 75, "cpu_pct": 15}},
]


# ----------------------------------------------------------------------------- measuring helpers
def _rss_bytes() -> int:
    """Current resident set size of this process."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _timed(step, first: int, frames: int, min_s: float = 1.0) -> tuple[float, float]:
    """(mean ms per frame, CPU use in % of all cores) of ``step(frame)`` over at least ``frames``
    consecutive frames from ``first``, and on until ``min_s`` seconds have passed (CPU time is
    counted in scheduler ticks: a window of a few milliseconds would read as noise)."""
    c0, t0 = _cpu_s(), time.perf_counter()
    f = first
    while f < first + frames or time.perf_counter() - t0 < min_s:
        step(f)
        f += 1
    wall = time.perf_counter() - t0
    cpu = (_cpu_s() - c0) / wall / (os.cpu_count() or 1) * 100.0
    return wall / (f - first) * 1e3, cpu


def _row(ms: float, bytes_per_leaf: float, cpu: float, extra: dict) -> dict:
    ms = round(ms, 4)
    return {"ms_per_frame": ms, "fps": round(1e3 / ms, 2) if ms > 0 else None,
            "bytes_per_leaf": round(bytes_per_leaf, 1), "peak_rss_mb": round(_peak_rss_mb(), 1),
            "cpu_pct": round(cpu, 1), "estimated": False, **extra}


# ----------------------------------------------------------------------------- the two approaches
def precompute_trajectories(sim, fps: float, max_fall_s: float = 60.0) -> tuple[np.ndarray, np.ndarray, int]:
    """Approach 1's stored data: every leaf's position and orientation at each frame of its fall.

    A first pass steps the simulation until every leaf has landed and settled (at most
    ``max_fall_s`` after the last release) to size the store; a second fills it. Returns ``(traj (K, N, 7) float32,
    release_frame (N,) int64 counted from the shot start, shot start frame)``: ``traj[k, i]`` is
    leaf ``i`` (simulation order) ``k`` frames after its release frame; ``K`` covers the longest fall.
    """
    start, n = int(sim.shot.frames.start), sim.n
    if sim.shot.simulation.preroll_s or not np.all(np.isfinite(np.asarray(sim.cons.release_time))):
        raise ValueError("approach 1 needs every leaf to fall from the shot start: load the shot with "
                         "leafpipe.bench.every_leaf_falls")
    rel = np.floor(np.asarray(sim.cons.release_time, np.float64) * fps).astype(np.int64)
    last = start + int(rel.max()) + int(math.ceil(max_fall_s * fps))
    f = start + int(rel.max())
    while f < last and not bool(np.all(np.asarray(sim.state_at(f).landed))):
        f += 1
    f += int(math.ceil(float(sim.shot.ground.settle_time_s) * fps)) + 1    # and lies still (settled)
    k_max = int((f - start - rel).max()) + 1
    traj = np.empty((k_max, n, 7), np.float32)
    cols = np.arange(n)
    for g in range(start + int(rel.min()), f + 1):
        host = sim.to_numpy(sim.state_at(g), order="sim")
        k = g - start - rel
        ok = (k >= 0) & (k < k_max)
        traj[k[ok], cols[ok], :3] = host["positions"][ok]
        traj[k[ok], cols[ok], 3:] = host["orientations"][ok]
    last = f - start - rel                      # a leaf released later ends its store early: it lies
    for k_last in np.unique(last[last < k_max - 1]):    # still by then, so its last sample holds
        idx = np.flatnonzero(last == k_last)
        traj[k_last + 1:, idx] = traj[k_last, idx][None]
    return traj, rel, start


def approach1_update(traj: np.ndarray, rel: np.ndarray, start: int, frame: int, out: np.ndarray) -> np.ndarray:
    """One frame of approach 1: each leaf's stored sample at ``frame - release_frame`` into ``out``."""
    k = np.clip(frame - start - rel, 0, traj.shape[0] - 1)
    np.take(traj.reshape(traj.shape[0] * traj.shape[1], 7), k * traj.shape[1] + np.arange(traj.shape[1]),
            axis=0, out=out)
    return out


def _load(shot_path: str, overrides: list[str], n: int):
    from leafpipe.backend import init_backend
    from leafpipe.bench import every_leaf_falls
    from leafpipe.config import load_shot

    loaded = load_shot(shot_path, [*overrides, f"leaves.count={n}"], "simulate")
    loaded = load_shot(shot_path, [*overrides, f"leaves.count={n}", *every_leaf_falls(loaded.shot)], "simulate")
    init_backend(loaded.shot.backend)
    return loaded


def _approach1(shot_path: str, overrides: list[str], n: int, frames: int) -> dict:
    from leafpipe.sim import LeafSim

    loaded = _load(shot_path, overrides, n)
    fps = float(loaded.shot.frames.rate)
    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir)
    base = _rss_bytes()
    t0 = time.perf_counter()
    traj, rel, start = precompute_trajectories(sim, fps)
    pre_s = time.perf_counter() - t0
    del sim
    held = _rss_bytes() - base
    out = np.empty((n, 7), np.float32)
    f0 = start + int(rel.max())                    # every leaf released: all in the air or landed
    ms, cpu = _timed(lambda f: approach1_update(traj, rel, start, f, out), f0, frames)
    return _row(ms, max(held, traj.nbytes + rel.nbytes) / n, cpu,
                {"precompute_s": round(pre_s, 2), "trajectory_frames": int(traj.shape[0]),
                 "trajectory_bytes_per_leaf": round((traj.nbytes + rel.nbytes) / n, 1)})


def _approach2(shot_path: str, overrides: list[str], n: int, frames: int) -> dict:
    import drjit as dr

    from leafpipe.sim import LeafSim

    loaded = _load(shot_path, overrides, n)
    base = _rss_bytes()
    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir)
    rel_max = float(np.asarray(sim.cons.release_time).max())
    f0 = int(loaded.shot.frames.start) + int(math.ceil(rel_max * float(loaded.shot.frames.rate)))
    sim.state_at(f0)
    dr.sync_thread()
    held = _rss_bytes() - base

    def step(f):
        sim.state_at(f)
        dr.sync_thread()

    ms, cpu = _timed(step, f0 + 1, frames)
    return _row(ms, held / n, cpu, {"backend": loaded.shot.backend})


def _child(conn, fn, args) -> None:
    try:
        conn.send(("ok", fn(*args)))
    except BaseException as e:  # noqa: BLE001 - reported to the parent, which fails with it
        conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        conn.close()


def _in_child(fn, *args) -> dict:
    """Run ``fn(*args)`` in a fresh (spawned) process, so its memory figures are its own."""
    from leafpipe.errors import LeafpipeError

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_child, args=(child, fn, args))
    p.start()
    child.close()
    status, value = parent.recv()
    p.join()
    if status != "ok":
        raise LeafpipeError(f"bench table2: {fn.__name__} failed: {value}")
    return value


# ----------------------------------------------------------------------------- the table
def _estimate(measured: dict, n_measured: int, n: int) -> dict:
    """An approach-1 row too large for this machine, from a measured row's per-leaf figures."""
    ms = measured["ms_per_frame"] * n / n_measured
    return {"ms_per_frame": round(ms, 4), "fps": round(1e3 / ms, 3), "bytes_per_leaf": measured["bytes_per_leaf"],
            "peak_rss_mb": round(measured["bytes_per_leaf"] * n / 2**20, 1), "cpu_pct": measured["cpu_pct"],
            "estimated": True, "estimated_from_leaves": n_measured}


def run_table2(shot_path: str, overrides: list[str] = (), counts=COUNTS, frames: int = 24,
               memory_fraction: float = 0.5) -> dict:
    """The Table 2 rows for ``counts`` leaves (see the module docstring); JSON-ready."""
    from leafpipe.config import machine_memory_bytes

    budget = memory_fraction * machine_memory_bytes()
    rows, last = [], None
    for n in sorted(counts):
        if last is not None and last[1]["bytes_per_leaf"] * n > budget:
            a1 = _estimate(last[1], last[0], n)
        else:
            a1 = _in_child(_approach1, shot_path, list(overrides), n, frames)
            last = (n, a1)
        a2 = _in_child(_approach2, shot_path, list(overrides), n, frames)
        rows.append({"leaves": n, "approach1": a1, "leafpipe": a2,
                     "speedup": round(a1["ms_per_frame"] / a2["ms_per_frame"], 2)})
    return {"rows": rows, "paper": PAPER, "frames_timed": frames, "cores": os.cpu_count(),
            "memory_budget_gib": round(budget / 2**30, 1)}


def format_table(report: dict) -> str:
    """The rows beside the paper's figures, as a Markdown table."""
    paper = {p["leaves"]: p for p in report["paper"]}
    lines = ["| leaves | approach 1 ms/frame (fps) | B/leaf | leafpipe ms/frame (fps) | B/leaf | speedup "
             "| paper approach 1 fps / CPU % | paper approach 2 fps / CPU % |",
             "|---|---|---|---|---|---|---|---|"]
    for r in report["rows"]:
        a1, a2, p = r["approach1"], r["leafpipe"], paper.get(r["leaves"], {})
        est = " (estimated)" if a1["estimated"] else ""
        lines.append(f"| {r['leaves']:,} | {a1['ms_per_frame']:.3f} ({a1['fps']}){est} | {a1['bytes_per_leaf']:.0f} "
                     f"| {a2['ms_per_frame']:.3f} ({a2['fps']}) | {a2['bytes_per_leaf']:.0f} | {r['speedup']} "
                     f"| {p.get('approach1', {}).get('fps', '')} / {p.get('approach1', {}).get('cpu_pct', '')} "
                     f"| {p.get('approach2', {}).get('fps', '')} / {p.get('approach2', {}).get('cpu_pct', '')} |")
    return "\n".join(lines)


def plot(report: dict, path: str) -> None:
    """Log-log ms per frame and bytes per leaf against leaves, ours beside the paper's ms (1000/fps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from leafpipe.atomic import atomic_output

    n = [r["leaves"] for r in report["rows"]]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for key, label, style in (("approach1", "approach 1 (stored trajectories, numpy)", "o-"),
                              ("leafpipe", "approach 2 (leafpipe, Dr.Jit)", "s-")):
        ax1.loglog(n, [r[key]["ms_per_frame"] for r in report["rows"]], style, label=f"{label}, here")
        ax2.loglog(n, [r[key]["bytes_per_leaf"] for r in report["rows"]], style, label=label)
    pn = [p["leaves"] for p in report["paper"]]
    ax1.loglog(pn, [1e3 / p["approach1"]["fps"] for p in report["paper"]], "o--", alpha=0.5, label="approach 1, paper")
    ax1.loglog(pn, [1e3 / p["approach2"]["fps"] for p in report["paper"]], "s--", alpha=0.5, label="approach 2, paper")
    est = [r["leaves"] for r in report["rows"] if r["approach1"]["estimated"]]
    for x in est:
        ax1.annotate("estimated", (x, next(r["approach1"]["ms_per_frame"] for r in report["rows"] if r["leaves"] == x)))
    ax1.set(xlabel="leaves", ylabel="ms per frame", title="Time per frame")
    ax2.set(xlabel="leaves", ylabel="bytes held per leaf", title="Memory per leaf")
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
