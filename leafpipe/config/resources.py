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


# Asset files (set meshes, from_mesh trees): the host copies read from them plus the Mitsuba mesh
# and its BVH, per byte of the file on disk (see asset_bytes). Measured here (`/usr/bin/time -v`,
# a binary PLY of 977k triangles, 18.6 MB, as from_mesh bark, against one of 1 triangle): peak
# +64 MB to render a frame, +75 MB to simulate, i.e. about 4x the file; 6x leaves headroom (an
# ASCII OBJ is ~3x larger per triangle, so it is overestimated).
ASSET_BYTES_PER_FILE_BYTE = 6
# A leaf texture is decoded to float64 (up to 4 channels) and converted once before it is
# resampled into the atlas: about three such copies at the peak, per pixel of the file.
TEXTURE_BYTES_PER_PIXEL = 3 * 4 * 8


# Terrain and colliders. A height field's grid, per vertex (two triangles): measured here (a
# 2049 x 2049 16-bit PNG, `render` of one 32x18 frame against the flat plane, `/usr/bin/time -v`):
# +1.0 GB, 244 bytes a vertex (the numpy grid, normals, the Mitsuba mesh and its BVH). The leaves'
# colliders (set pieces with collide: true, the from_mesh bark, the terrain) are held once more by
# the simulation's collider scene: counted again at the render's figure (COLLIDER_COPIES).
TERRAIN_BYTES_PER_VERTEX = 250
COLLIDER_COPIES = 1


def memory_estimate_bytes(shot, *, workload: str = "render", assets: int = 0) -> int:
    """Peak memory of a workload ('features', 'simulate' or 'render') on the shot's leaves, from
    the figures measured above, plus ``assets`` bytes (:func:`asset_bytes`)."""
    per, base = WORKLOADS[workload]
    return shot.leaves.count * per + base + assets


def asset_bytes(loaded) -> int:
    """Memory the shot's asset files take: :data:`ASSET_BYTES_PER_FILE_BYTE` times the size on disk of
    every ``set[].file`` and ``emitters[].from_mesh.file``, plus the largest leaf texture's decoded
    copies (:data:`TEXTURE_BYTES_PER_PIXEL`; textures are read one at a time), plus the terrain and
    the colliders (:func:`collider_bytes`). A missing file counts 0; the asset checks report it."""
    from leafpipe.scene.leaftextures import texture_files, texture_pixels

    shot = loaded.shot
    pixels = [texture_pixels(p) for roles in texture_files(loaded).values() for p in roles.values()]
    files = [s.file for s in shot.set] + [e.from_mesh.file for e in shot.emitters if e.from_mesh is not None]
    return ASSET_BYTES_PER_FILE_BYTE * _file_bytes(loaded, files) \
        + TEXTURE_BYTES_PER_PIXEL * max(pixels, default=0) + collider_bytes(loaded)


def collider_bytes(loaded) -> int:
    """Memory of the terrain and of the leaves' colliders: the ground mesh (as a set piece) or the
    height field (:data:`TERRAIN_BYTES_PER_VERTEX`), plus :data:`COLLIDER_COPIES` more of everything
    leaves collide with (set pieces with ``collide: true``, from_mesh files, the terrain)."""
    from leafpipe.scene.terrain import terrain_vertex_count

    shot = loaded.shot
    ground = [shot.ground.mesh.file] if shot.ground.mesh is not None else []
    colliding = [s.file for s in shot.set if s.collide] + \
        [e.from_mesh.file for e in shot.emitters if e.from_mesh is not None]
    terrain = ASSET_BYTES_PER_FILE_BYTE * _file_bytes(loaded, ground) \
        + TERRAIN_BYTES_PER_VERTEX * terrain_vertex_count(shot, loaded.base_dir)
    return (1 + COLLIDER_COPIES) * terrain + COLLIDER_COPIES * ASSET_BYTES_PER_FILE_BYTE * _file_bytes(loaded, colliding)


def _file_bytes(loaded, files) -> int:
    """Total size on disk of ``files`` (a missing file counts 0; the asset checks report it)."""
    total = 0
    for f in files:
        try:
            total += loaded.resolve(f).stat().st_size
        except OSError:
            pass
    return total


def machine_memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 16 << 30


def count_location(loaded) -> tuple[str, int | None]:
    """(file, line) to name in an error about ``leaves.count``: its ``-D`` override (no line) if
    the command line set it (``--leaves`` too), else its line in the shot."""
    ov = [o for o in loaded.overrides if o.replace(" ", "").startswith("leaves.count=")]
    if ov:
        return f"{loaded.path} (-D {ov[-1]})", None
    return str(loaded.path), loaded.line_of("leaves", "count")


def check_resources(loaded, workload: str = "render", memory_bytes: int | None = None) -> None:
    """Values that validate but cannot work on this machine (memory) are errors too: the leaf count
    the command's workload (:data:`WORKLOADS`) cannot hold in 80% of this machine's memory."""
    shot = loaded.shot
    assets = asset_bytes(loaded)
    need = memory_estimate_bytes(shot, workload=workload, assets=assets)
    per, base = WORKLOADS[workload]
    have = memory_bytes or machine_memory_bytes()
    whose = "the worker's" if memory_bytes else "this machine's"
    if need > 0.8 * have:
        where, line = count_location(loaded)
        raise ConfigError(
            f"leaf count needs about {need / 2**30:.1f} GiB to {workload} ({per} bytes/leaf"
            f" + {base >> 20} MiB{f' + {assets >> 20} MiB of mesh assets' if assets else ''}), "
            f"more than 80% of {whose} {have / 2**30:.1f} GiB",
            file=where, line=line, key="leaves.count", got=shot.leaves.count,
            expected=f"at most {max(0, int((0.8 * have - base - assets) / per))}")
