"""``bench sim``'s collision figures: the in-air frame with and without colliders, side by side in
one run.

Without: the shot with ``collision.enabled: false`` (the figures the rest of ``bench sim`` reports).
With: the shot's own colliders (the default shot: the bark of its three trees) plus a generated set
piece of at least :data:`SET_TRIANGLES` triangles, a finely tessellated block under the leaves'
paths (:func:`block_mesh`, written as a PLY set piece, so it goes the way a user's does). Both
simulate the same leaves; each frame of the in-air window is timed on one and then the other.
``contact_bytes_per_leaf`` is the contact state the collisions add to the stepped state (12 floats:
push 3, its rate 3, rest time 1, rest point 3, rest normal 2); a frame kernel reads and writes it
once more.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

SET_TRIANGLES = 100_000
BLOCK = {"name": "bench_block", "centre": (-3.0, 0.0, 0.5), "size": (4.0, 1.0, 2.0)}


def block_mesh(size, triangles: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed box of ``size`` (x, y, z) metres, its foot centred on the origin, each face an
    n x n grid of quads (two triangles each) with n the least for 12 n^2 >= ``triangles``."""
    n = int(np.ceil(np.sqrt(triangles / 12.0)))
    u = np.linspace(0.0, 1.0, n + 1)
    a, b = np.meshgrid(u, u, indexing="ij")
    hx, hy, hz = (0.5 * s for s in size)
    verts, faces = [], []
    grid = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    quad = np.stack([grid[:-1, :-1], grid[1:, :-1], grid[1:, 1:], grid[:-1, 1:]], -1).reshape(-1, 4)
    for axis in range(3):
        for side in (-1.0, 1.0):
            p = np.zeros((n + 1, n + 1, 3))
            i, j = [k for k in range(3) if k != axis]
            p[..., axis] = side
            p[..., i], p[..., j] = 2 * a - 1, 2 * b - 1
            base = sum(len(v) for v in verts)
            verts.append(p.reshape(-1, 3) * (hx, hy, hz) + (0.0, hy, 0.0))
            q = quad if side > 0 else quad[:, ::-1]
            faces.append(np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]) + base)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.int32)


def write_block(directory: Path, triangles: int = SET_TRIANGLES) -> Path:
    """The benchmark's set piece as a binary PLY (meshio) in ``directory``."""
    import meshio

    v, f = block_mesh(BLOCK["size"], triangles)
    path = Path(directory) / "bench_block.ply"
    meshio.write(str(path), meshio.Mesh(v, [("triangle", f)]), file_format="ply", binary=True)
    return path


def with_block(shot, path: Path):
    """``shot`` with collisions on and the block as one more set piece."""
    from leafpipe.config.schema import SetMesh

    piece = SetMesh(name=BLOCK["name"], file=str(path), translate=BLOCK["centre"])
    return shot.model_copy(update={"set": list(shot.set) + [piece],
                                   "collision": shot.collision.model_copy(update={"enabled": True})})


def contact_counts(sim, ground: float) -> dict:
    """Shares of the leaves pushed by a collider and at rest on one (above the ground plane)."""
    cs = sim._cache[0].contact
    if cs is None or sim.n == 0:
        return {"pushed_fraction": 0.0, "resting_on_colliders": 0}
    push = np.stack([np.asarray(cs.push_x), np.asarray(cs.push_y), np.asarray(cs.push_z)], 1)
    rest = np.isfinite(np.asarray(cs.t_rest)) & (np.asarray(cs.rest_y) > ground + 0.01)
    return {"pushed_fraction": round(float((np.abs(push).max(1) > 0).mean()), 3),
            "resting_on_colliders": int(rest.sum())}


def collide_regime(loaded, sim_off, frames: list[int]) -> dict:
    """The in-air frames ``frames[1:]`` (``frames[0]`` is seeked to) without colliders (``sim_off``)
    and with (the shot's colliders and the block), interleaved frame by frame."""
    import drjit as dr

    from leafpipe.atomic import scratch_dir
    from leafpipe.sim import LeafSim
    from leafpipe.sim.collide import CONTACT_FLOATS

    with scratch_dir(Path(tempfile.gettempdir()) / "leafpipe-bench") as tmp:   # the one temp scheme
        shot = with_block(loaded.shot, write_block(Path(tmp)))
        t0 = time.perf_counter()
        sim_on = LeafSim(shot, base_dir=loaded.base_dir)
        setup_s = time.perf_counter() - t0
    for s in (sim_off, sim_on):
        s.state_at(frames[0])
        dr.sync_thread()
    t_off, t_on = [], []
    for f in frames[1:]:
        for s, out in ((sim_off, t_off), (sim_on, t_on)):
            t = time.perf_counter()
            s.state_at(f)
            dr.sync_thread()
            out.append(time.perf_counter() - t)
    ms_off, ms_on = float(np.mean(t_off)) * 1e3, float(np.mean(t_on)) * 1e3
    cp = sim_on.params.collide
    block = next(m for m in sim_on.inputs.collision.colliders.meshes if m.name == BLOCK["name"])
    return {"frames": [frames[1], frames[-1]], "ms_per_frame_without": round(ms_off, 3),
            "ms_per_frame_with": round(ms_on, 3), "ratio": round(ms_on / ms_off, 3),
            "collider_triangles": cp.triangles, "set_piece_triangles": block.triangle_count,
            "colliders": [m.name for m in sim_on.inputs.collision.colliders.meshes],
            "grid_cells": int(np.prod(cp.dims)), "grid_cell_m": round(1.0 / cp.inv_cell, 4),
            "setup_s": round(setup_s, 2), "contact_bytes_per_leaf": 4 * CONTACT_FLOATS,
            **contact_counts(sim_on, sim_on.params.ground)}
