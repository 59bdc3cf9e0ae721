"""The simulation writer: per-frame leaf states of a :class:`leafpipe.sim.LeafSim`, streamed into one
``.npz`` (what ``leafpipe simulate`` writes).

The archive holds ``frames`` (F,) int64, ``leaf_id`` (N,) uint32, ``positions``, ``velocities`` and
``angular_velocities`` (F, N, 3) float32, ``orientations`` (F, N, 4) float32 (x, y, z, w) and
``landed`` (F, N) bool, in the simulation's row order. Memory holds one frame, not F: each frame goes
into memory-mapped ``.npy`` members in a scratch folder beside the output, which are then packed
(stored, not compressed) into the ``.npz``, written atomically.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from leafpipe.atomic import atomic_output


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
    with atomic_output(path) as tmp, tempfile.TemporaryDirectory(dir=path.resolve().parent,
                                                                 prefix=".leafpipe-simulate-") as scratch:
        maps = {k: np.lib.format.open_memmap(Path(scratch) / f"{k}.npy", mode="w+", dtype=dt, shape=shape)
                for k, (shape, dt) in layout.items()}
        leaf_id = np.zeros(sim.n, np.uint32)
        for i, fr in enumerate(frames):
            host = sim.to_numpy(sim.state_at(fr))
            leaf_id = host["leaf_id"]
            for k, m in maps.items():
                m[i] = host[k]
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
