"""The simulation writer: per-frame leaf states of a :class:`leafpipe.sim.LeafSim`, streamed into one
``.npz`` (what ``leafpipe simulate`` writes).

The archive holds ``frames`` (F,) int64, ``leaf_id`` (N,) uint32, ``positions``, ``velocities`` and
``angular_velocities`` (F, N, 3) float32, ``orientations`` (F, N, 4) float32 (x, y, z, w) and
``landed`` (F, N) bool, in the simulation's row order. Memory holds one frame, not F: each frame goes
into memory-mapped ``.npy`` members in a scratch folder beside the output, which are then packed
(stored, not compressed) into the ``.npz``, written atomically. The scratch folder is of the atomic
scheme (:func:`leafpipe.atomic.scratch_dir`), so a killed run's (gigabytes at a million leaves) goes
with the next run.
"""

from __future__ import annotations

import errno
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from leafpipe import progress
from leafpipe.atomic import atomic_output, scratch_dir


def _layout(f: int, n: int) -> dict[str, tuple[tuple[int, ...], type]]:
    """The per-frame members: name -> (shape, dtype)."""
    return {"positions": ((f, n, 3), np.float32), "orientations": ((f, n, 4), np.float32),
            "velocities": ((f, n, 3), np.float32), "angular_velocities": ((f, n, 3), np.float32),
            "landed": ((f, n), bool)}


def write_states(sim, frames: Sequence[int], path: str | os.PathLike) -> Path:
    """Simulate ``frames`` in order and write their states to the ``.npz`` at ``path``, atomically.

    Args:
        sim: a :class:`leafpipe.sim.LeafSim` (``n``, ``state_at``, ``to_numpy``).
        frames: integer frames, in the order they are stored.
        path: the output ``.npz``; nothing appears there unless the whole archive is written.

    Returns:
        The output path.
    """
    path = Path(path)
    frames = list(frames)
    layout = _layout(len(frames), sim.n)
    with atomic_output(path) as tmp, scratch_dir(path) as scratch:
        maps = {k: _allocated_memmap(scratch / f"{k}.npy", shape, dt) for k, (shape, dt) in layout.items()}
        leaf_id = np.zeros(sim.n, np.uint32)
        progress.frames_started("simulate", len(frames))
        for i, fr in enumerate(frames):
            progress.frame_started(fr)
            host = sim.to_numpy(sim.state_at(fr))
            leaf_id = host["leaf_id"]
            for k, m in maps.items():
                m[i] = host[k]
            progress.frame_done(fr)
        progress.frames_ended()
        for m in maps.values():
            m.flush()
        del maps
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
            for name, arr in (("frames", np.asarray(frames, np.int64)), ("leaf_id", leaf_id)):
                with z.open(f"{name}.npy", "w") as fh:
                    np.lib.format.write_array(fh, np.ascontiguousarray(arr))
            for k in layout:
                z.write(Path(scratch) / f"{k}.npy", arcname=f"{k}.npy")
    return path


def _allocated_memmap(path, shape, dtype) -> np.memmap:
    """A ``.npy`` file mapped for writing, its blocks allocated up front: on a full disk a mapped
    page that cannot be allocated kills the process (SIGBUS) when it is written; allocated here,
    the disk's refusal is an ``OSError`` (ENOSPC) before the simulation starts."""
    arr = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)
    if hasattr(os, "posix_fallocate") and arr.nbytes:
        fd = os.open(path, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
        except OSError as e:
            if e.errno not in (errno.EINVAL, errno.EOPNOTSUPP):   # a file system that cannot: as before
                raise
        finally:
            os.close(fd)
    return arr
