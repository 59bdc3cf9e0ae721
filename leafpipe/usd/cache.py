"""A shot's USD cache folder: :func:`cache_frames` (simulate and write chunk layers, as
:func:`leafpipe.render.frame.render_frames` renders frames), the side-car that records which shot
made the folder, and :func:`stitch_cache` (the root over the folder's layers).

Each call of :func:`cache_frames` writes one value-clip layer per contiguous run of its frames,
named by its frame range (:func:`leafpipe.usd.clips.clip_path`), so farm chunks write in parallel
and two jobs of other chunk sizes can share the folder: a layer is removed only once newer complete
layers hold all its frames (:mod:`leafpipe.usd.clips`). :func:`stitch_cache` composes the newest
complete layer of each frame under the shot's root layer ``DIR/<shot>.usdc``. Caching the whole shot in one call
and stitching gives the same stage as any chunking. The folder also holds ``leafpipe_cache.json``
(:data:`SIDE_CAR`: the shot and overrides that made it, so a stitch needs no other argument) and the
leaf textures.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from leafpipe import __version__, progress
from leafpipe.atomic import atomic_output, check_destination, remove_stale_temps
from leafpipe.errors import InputError, LeafpipeError
from leafpipe.frames import chunks
from leafpipe.usd.clips import clip_path, read_clip, retire_covered, unusable
from leafpipe.usd.from_sim import (cache_dir_of, cache_meta, camera_samples, instancer_samples, instancer_static,
                                   write_textures)
from leafpipe.usd.layers import remove_roots, write_clip_layer

SIDE_CAR = "leafpipe_cache.json"

Event = Callable[[dict], None]


def _quiet(event: dict) -> None:
    """The default ``on_event``: report nothing."""


def cache_frames(loaded, frames: Sequence[int], out_dir: str | os.PathLike | None = None, *,
                 layer_format: str | None = None, force: bool = False, command_line: str = "",
                 stitch_root: bool = False, on_event: Event | None = None) -> Path:
    """Simulate ``frames`` of the shot and write one clip layer per contiguous run of them.

    Args:
        loaded: a :class:`leafpipe.config.LoadedShot` (its overrides applied); the backend is chosen.
        frames: integer frames.
        out_dir: the cache folder (default: the shot's ``outputs.usd.dir``).
        layer_format: ``usdc`` or ``usda`` (default: the shot's ``outputs.usd.format``).
        force: rewrite layers that are already complete (else those are kept: a layer counts as
            complete when it reads back with the shot's config hash, leaf count and a sample at
            each frame of its name; a damaged one is reported and rewritten).
        command_line: stamped into every layer.
        stitch_root: also write the shot's root over the folder's layers (the whole shot at once).
        on_event: ``callback(dict)`` for each layer written, kept, replaced or found damaged, and
            the root (the JSON lines ``leafpipe cache`` prints).

    Returns:
        The cache folder.
    """
    from leafpipe.sim import LeafSim
    from leafpipe.usd.stitch import stitch

    emit = on_event or _quiet
    shot = loaded.shot
    out = cache_dir_of(loaded, None if out_dir is None else str(out_dir))
    suffix = "." + (layer_format or shot.outputs.usd.format)
    check_destination(out / SIDE_CAR)          # an unwritable folder is refused before any work
    # 1. the simulation, the shot's facts, the textures and the side-car, once
    sim = LeafSim(shot, base_dir=loaded.base_dir)
    static = instancer_static(sim)
    meta = cache_meta(loaded, command_line)
    write_textures(out)
    write_side_car(out, loaded, suffix[1:])
    # 2. one clip layer per contiguous run of frames (kept when complete), then the layers its
    #    frames make redundant: those whose every frame a newer complete layer holds
    progress.frames_started("cache", len(frames))
    for run in chunks(list(frames)):
        path = clip_path(out, shot.name, run[0], run[-1], suffix)
        if not force and _clip_is_current(path, meta, static, emit):
            emit({"stage": "cache", "clip": str(path), "skipped": "complete"})
            progress.frames_skipped(len(run))
        else:
            _write_chunk(path, run, sim, static, meta, shot, emit, loaded.base_dir)
        for old in retire_covered(path, shot.name, meta.config_hash, int(static.leaf_id.shape[0]),
                                  before_removal=lambda: _remove_roots(out, shot.name, emit),
                                  on_damaged=lambda clip: _report_damaged(clip, emit)):
            emit({"stage": "cache", "replaced": str(old)})
    progress.frames_ended()
    # 3. the whole shot in one go: the root too
    if stitch_root:
        with progress.stage("stitch", "the root layer over the clip layers"):
            root = stitch(out, meta, static, root_format=suffix[1:])
        emit({"stage": "stitch", "root": str(root)})
    return out


def _clip_is_current(path: Path, meta, static, emit: Event) -> bool:
    """A complete chunk layer of this shot (config hash, leaf count) with exactly the frames of its
    name; a damaged one is reported (and rewritten)."""
    clip = read_clip(path, meta.shot_name)
    if clip is None:
        return False
    if clip.damaged:
        _report_damaged(clip, emit)
    return unusable(clip, meta.shot_name, meta.config_hash, int(static.leaf_id.shape[0])) is None


def _report_damaged(clip, emit: Event) -> None:
    emit({"stage": "cache", "damaged": str(clip.path), "reason": clip.problem})


def _remove_roots(out: Path, shot_name: str, emit: Event) -> None:
    """The shot's stitched root goes before any of its clip layers is rewritten or removed (it must
    never point at a layer written after it, or at none)."""
    for root in remove_roots(out, shot_name):
        emit({"stage": "cache", "invalidated_root": str(root)})


def _write_chunk(path: Path, run: list[int], sim, static, meta, shot, emit: Event, base_dir=None) -> None:
    """One chunk's clip layer, the stitched root removed first."""
    _remove_roots(path.parent.parent, shot.name, emit)
    remove_stale_temps(path)  # left by a killed earlier run of this chunk
    sim_s: list[float] = []
    t0 = time.perf_counter()
    write_clip_layer(path, instancer_samples(sim, run, sim_s), static, meta, camera_samples(shot, run, base_dir))
    total = time.perf_counter() - t0
    emit({"stage": "cache", "clip": str(path), "frames": f"{run[0]}:{run[-1]}",
          "simulate_s": round(sum(sim_s), 4), "write_s": round(total - sum(sim_s), 4),
          "bytes": path.stat().st_size})


# ----------------------------------------------------------------------------- the side-car
def write_side_car(out: Path, loaded, layer_format: str) -> Path:
    """``out/leafpipe_cache.json``: the shot file, overrides, layer format and config hash."""
    side = {"shot": str(Path(loaded.path).resolve()), "overrides": list(loaded.overrides), "format": layer_format,
            "config_hash": loaded.config_hash(), "leafpipe_version": __version__}
    with atomic_output(out / SIDE_CAR) as tmp:
        tmp.write_text(json.dumps(side, indent=2) + "\n")
    return out / SIDE_CAR


def load_cache(out_dir: str | os.PathLike, shot: str | None = None):
    """The shot that made the cache folder ``out_dir`` (its side-car's, or ``shot`` with the
    side-car's overrides), checked to be unchanged since.

    Returns:
        ``(loaded, layer_format)``: the :class:`leafpipe.config.LoadedShot` and the layers' format.

    Raises:
        InputError: no or an unreadable side-car; the shot changed (config hash differs).
    """
    from leafpipe.config import load_shot

    side_path = Path(out_dir) / SIDE_CAR
    if not side_path.exists():
        raise InputError(f"{side_path}: not a leafpipe cache directory (no {SIDE_CAR}; run `leafpipe cache` first)")
    try:
        side = json.loads(side_path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{side_path}: unreadable ({e})") from None
    shot_path = shot or side["shot"]
    loaded = load_shot(shot_path, side.get("overrides", []), "features")
    if loaded.config_hash() != side.get("config_hash"):
        raise InputError(f"{side_path}: the shot {shot_path} changed since the clips were written "
                         "(config hash differs); rerun `leafpipe cache` for it")
    return loaded, side.get("format", "usdc")


# ----------------------------------------------------------------------------- stitching
def stitch_cache(loaded, out_dir: str | os.PathLike, frames: Sequence[int], *, root_format: str = "usdc",
                 command_line: str = "", on_damaged=None) -> Path:
    """The root of the cache folder ``out_dir`` over its clip layers (the newest complete one of
    each frame), covering exactly ``frames``, checked with UsdValidation (the backend is chosen: the
    per-leaf constants come from the simulation). ``on_damaged(clip)`` is told of each damaged
    layer that was passed over.

    Raises:
        InputError: frames no complete layer holds, named with the layers that hold them but
            cannot give them (:func:`leafpipe.usd.stitch.select_clips`).
        LeafpipeError: the root fails validation.
    """
    from leafpipe.sim import LeafSim
    from leafpipe.usd.stitch import stitch
    from leafpipe.usd.validate import validate

    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir)
    root = stitch(Path(out_dir), cache_meta(loaded, command_line), instancer_static(sim),
                  root_format=root_format, frames=frames, on_damaged=on_damaged)
    problems = validate(root)
    if problems:
        raise LeafpipeError(f"{root}: USD validation failed: {problems[0]}")
    return root
