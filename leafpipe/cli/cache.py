"""``leafpipe cache`` and ``leafpipe cache --stitch``: USD caches of the simulated leaves.

Each invocation simulates the requested frames and writes one value-clip layer per contiguous run
of frames (``DIR/clips/<shot>.leaves.####.usdc``, named by its first frame), so farm chunks write in
parallel; ``leafpipe cache --stitch DIR`` composes them under the shot's root layer
``DIR/<shot>.usdc``. Without ``--frames`` the whole shot is written and stitched in one go, which
gives the same stage as any chunking. The cache directory also holds ``leafpipe_cache.json`` (the
shot and overrides that made it, so ``--stitch`` needs no other argument) and the leaf textures.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from leafpipe import __version__
from leafpipe.atomic import atomic_output, check_destination, remove_stale_temps
from leafpipe.cli.options import command_line, frames_of, init, load, overrides, shot_options
from leafpipe.errors import InputError, LeafpipeError
from leafpipe.frames import chunks, format_frame_spec
from leafpipe.usd.from_sim import (cache_dir_of, cache_meta, camera_samples, instancer_samples, instancer_static,
                                   write_textures)

SIDE_CAR = "leafpipe_cache.json"


def _clip_is_current(path: Path, loaded, run: list[int]) -> bool:
    """A chunk layer made from the same shot (config hash) with exactly these frames."""
    if not path.exists():
        return False
    try:
        from pxr import Sdf

        layer = Sdf.Layer.OpenAsAnonymous(str(path)) or Sdf.Layer.FindOrOpen(str(path))
        data = dict(layer.customLayerData).get("leafpipe", {})
        return (data.get("configHash") == loaded.config_hash() and int(data.get("chunkStart", -1)) == run[0]
                and int(data.get("chunkEnd", -1)) == run[-1])
    except Exception:  # noqa: BLE001 - an unreadable layer is not current
        return False


def cmd_cache(args) -> int:
    if args.stitch:
        return cmd_stitch(args)
    if not args.shot:
        raise InputError("cache: give a shot file, or --stitch DIR")
    # 1. load and validate the shot, choose the backend
    loaded = load(args, "simulate")
    shot = loaded.shot
    frames = frames_of(args, shot)
    out = cache_dir_of(loaded, args.out)
    check_destination(out / SIDE_CAR)
    suffix = "." + (args.format or shot.outputs.usd.format)
    init(args, loaded)
    # 2. simulate and write one clip layer per contiguous run of frames
    from leafpipe.sim import LeafSim
    from leafpipe.usd.layers import clip_path, retire_overlapping
    from leafpipe.usd.stitch import stitch

    sim = LeafSim(shot, base_dir=loaded.base_dir)
    static = instancer_static(sim)
    meta = cache_meta(loaded, command_line(args))
    write_textures(out)
    side = {"shot": str(Path(args.shot).resolve()), "overrides": overrides(args), "format": suffix[1:],
            "config_hash": loaded.config_hash(), "leafpipe_version": __version__}
    with atomic_output(out / SIDE_CAR) as tmp:
        tmp.write_text(json.dumps(side, indent=2) + "\n")
    for run in chunks(frames):
        path = clip_path(out, shot.name, run[0], suffix)
        if not args.force and _clip_is_current(path, loaded, run):
            print(json.dumps({"stage": "cache", "clip": str(path), "skipped": "complete"}))
        else:
            _write_chunk(path, run, sim, static, meta, shot)
        # this chunk is the truth for its frames: layers of an earlier chunking that hold them go
        for old in retire_overlapping(path, shot.name, run[0], run[-1]):
            print(json.dumps({"stage": "cache", "replaced": str(old)}))
    # 3. a whole-shot run stitches immediately
    if not args.frames:
        root = stitch(out, meta, static, root_format=suffix[1:])
        print(json.dumps({"stage": "stitch", "root": str(root)}))
    return 0


def _write_chunk(path: Path, run: list[int], sim, static, meta, shot) -> None:
    """One chunk's clip layer; the shot's stitched root goes first (it must never point at a
    layer written after it)."""
    from leafpipe.usd.layers import remove_roots, write_clip_layer

    for root in remove_roots(path.parent.parent, shot.name):
        print(json.dumps({"stage": "cache", "invalidated_root": str(root)}))
    remove_stale_temps(path)  # left by a killed earlier run of this chunk
    sim_s: list[float] = []
    t0 = time.perf_counter()
    write_clip_layer(path, instancer_samples(sim, run, sim_s), static, meta, camera_samples(shot, run))
    total = time.perf_counter() - t0
    print(json.dumps({"stage": "cache", "clip": str(path), "frames": f"{run[0]}:{run[-1]}",
                      "simulate_s": round(sum(sim_s), 4), "write_s": round(total - sum(sim_s), 4),
                      "bytes": path.stat().st_size}))


def cmd_stitch(args) -> int:
    from leafpipe.config import load_shot

    out = Path(args.stitch)
    side_path = out / SIDE_CAR
    if not side_path.exists():
        raise InputError(f"{side_path}: not a leafpipe cache directory (no {SIDE_CAR}; run `leafpipe cache` first)")
    try:
        side = json.loads(side_path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{side_path}: unreadable ({e})") from None
    shot_path = args.shot or side["shot"]
    loaded = load_shot(shot_path, side.get("overrides", []), "features")
    if loaded.config_hash() != side.get("config_hash"):
        raise InputError(f"{side_path}: the shot {shot_path} changed since the clips were written "
                         "(config hash differs); rerun `leafpipe cache` for it")
    init(args, loaded)
    from leafpipe.sim import LeafSim
    from leafpipe.usd.stitch import stitch
    from leafpipe.usd.validate import validate

    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir)
    frames = frames_of(args, loaded.shot)          # the job's frames (default: the whole shot)
    root = stitch(out, cache_meta(loaded, command_line(args)), instancer_static(sim),
                  root_format=side.get("format", "usdc"), frames=frames)
    problems = validate(root)
    if problems:
        raise LeafpipeError(f"{root}: USD validation failed: {problems[0]}")
    print(json.dumps({"stage": "stitch", "root": str(root), "frames": format_frame_spec(frames),
                      "validation_errors": 0}))
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("cache", help="write USD caches (per-chunk clip layers; --stitch composes them)",
                       allow_abbrev=False)
    shot_options(p, frames=True, shot_optional=True)
    p.set_defaults(func=cmd_cache)
    p.add_argument("--out", metavar="DIR", help="cache directory (default: outputs.usd.dir)")
    p.add_argument("--format", choices=("usdc", "usda"), help="layer format (default: outputs.usd.format)")
    p.add_argument("--force", action="store_true", help="rewrite clip layers that are already complete")
    p.add_argument("--stitch", metavar="DIR", help="compose the clip layers in DIR under the shot's root layer")
