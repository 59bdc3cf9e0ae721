"""Resource policy: what a workload needs in memory, checked against the machine before any work."""

from __future__ import annotations

import os

from leafpipe.errors import ConfigError

# ----------------------------------------------------------------------------- checks that need the machine
# Peak resident memory per workload, measured here (LLVM backend, 1M leaves, `/usr/bin/time -v`):
# `features` 0.37 GB; the simulation alone (`bench sim`) 0.93 GB; `simulate` (8 frames, host
# copies and the .npz streams) 1.49 GB; `cache` 1.26 GB; a 1920x1080 frame (`render`) 2.8 GB (leaf
# mesh, Embree BVH, per-leaf render attributes, plus the bounded render/AOV wavefronts). About
# 0.2 GB of each is the interpreter and libraries. Nothing scales with the number of frames.
BYTES_PER_LEAF_SIM = 900
BYTES_PER_LEAF_RENDER = 1500
RENDER_BASE_BYTES = 600 << 20
WORKLOADS = {                        # name: (bytes per leaf, fixed bytes)
    "features": (200, 200 << 20),
    "simulate": (1400, 200 << 20),   # simulate, cache, bench sim
    "render": (BYTES_PER_LEAF_SIM + BYTES_PER_LEAF_RENDER, RENDER_BASE_BYTES),
}


def memory_estimate_bytes(shot, *, workload: str = "render") -> int:
    """Peak memory of a workload ('features', 'simulate' or 'render') on the shot's leaves, from
    the figures measured above."""
    per, base = WORKLOADS[workload]
    return shot.leaves.count * per + base


def machine_memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 16 << 30


def check_resources(loaded, workload: str = "render", memory_bytes: int | None = None) -> None:
    """Values that validate but cannot work on this machine (memory) are errors too: the leaf count
    the command's workload (:data:`WORKLOADS`) cannot hold in 80% of this machine's memory."""
    shot = loaded.shot
    need = memory_estimate_bytes(shot, workload=workload)
    per, base = WORKLOADS[workload]
    have = memory_bytes or machine_memory_bytes()
    whose = "the worker's" if memory_bytes else "this machine's"
    if need > 0.8 * have:
        line = loaded.line_of("leaves", "count")
        where = str(loaded.path)
        ov = [o for o in loaded.overrides if o.replace(" ", "").startswith("leaves.count=")]
        if ov:
            where, line = f"{where} (-D {ov[-1]})", None
        raise ConfigError(
            f"leaf count needs about {need / 2**30:.1f} GiB to {workload} ({per} bytes/leaf"
            f" + {base >> 20} MiB), more than 80% of {whose} {have / 2**30:.1f} GiB",
            file=where, line=line, key="leaves.count", got=shot.leaves.count,
            expected=f"at most {int((0.8 * have - base) / per)}")
