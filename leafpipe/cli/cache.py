"""``leafpipe cache`` and ``leafpipe cache --stitch``: USD caches of the simulated leaves
(:mod:`leafpipe.usd.cache`: one value-clip layer per contiguous run of frames, so farm chunks write
in parallel; ``--stitch DIR`` composes them under the shot's root layer). Without ``--frames`` the
whole shot is written and stitched in one go, which gives the same stage as any chunking.
"""

from __future__ import annotations

import json
import sys

from leafpipe.cli.options import command_line, frames_of, init, load, quiet_option, reporting, shot_options
from leafpipe.errors import InputError
from leafpipe.frames import format_frame_spec


def _print_event(event: dict) -> None:
    print(json.dumps(event))


def _warn_damaged(clip) -> None:
    print(f"leafpipe: warning: {clip.path}: damaged clip layer ({clip.problem}); passed over, other layers "
          "hold its frames", file=sys.stderr)


def cmd_cache(args) -> int:
    if args.stitch:
        return cmd_stitch(args)
    with reporting(args):
        return _cache(args)


def _cache(args) -> int:
    if not args.shot:
        raise InputError("cache: give a shot file, or --stitch DIR")
    # 1. load and validate the shot, choose the backend
    loaded = load(args, "simulate")
    frames = frames_of(args, loaded.shot)
    from leafpipe.scene.usdcamera import check_usd_camera

    check_usd_camera(loaded)            # the camera the cache writes back, before any work
    init(args, loaded)
    # 2. simulate and write the clip layers; a whole-shot run stitches immediately
    from leafpipe.usd.cache import cache_frames

    cache_frames(loaded, frames, args.out, layer_format=args.format, force=args.force,
                 command_line=command_line(args), stitch_root=not args.frames, on_event=_print_event)
    return 0


def cmd_stitch(args) -> int:
    # 1. the shot that made the folder (its side-car), the frames, the backend
    from leafpipe.usd.cache import load_cache, stitch_cache

    loaded, layer_format = load_cache(args.stitch, args.shot)
    init(args, loaded)
    frames = frames_of(args, loaded.shot)          # the job's frames (default: the whole shot)
    # 2. the root over the layers, validated
    root = stitch_cache(loaded, args.stitch, frames, root_format=layer_format, command_line=command_line(args),
                        on_damaged=_warn_damaged)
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
    quiet_option(p)
