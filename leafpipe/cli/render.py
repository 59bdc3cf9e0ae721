"""``leafpipe render``, ``leafpipe preview``, ``leafpipe comp`` and ``leafpipe flipbook``.

Each ``cmd_*`` reads as phases: parse, load and validate the shot (overrides applied), choose the
backend, run, write outputs atomically. Bad input (shot values, missing assets, frame specs) exits 2
with a located one-line message before any output is written.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from leafpipe.cli.options import (command_line, frames_of, init, load, quiet_option, render_options, reporting,
                                  shot_options)
from leafpipe.errors import InputError


def cmd_render(args) -> int:
    with reporting(args):
        return _render(args)


def _render(args) -> int:
    from leafpipe.render.frame import output_path, render_frames

    # 1. load and validate the shot (+ -D, --res, --spp, --leaves); frames
    loaded = load(args)
    frames = frames_of(args, loaded.shot)
    # 2. backend, once
    init(args, loaded)
    # 3. render; each frame is written atomically (the destination checked first)
    from leafpipe.atomic import check_destination
    from leafpipe.frames import frame_path

    template = output_path(loaded, args.out)
    if frames:
        check_destination(frame_path(template, frames[0]))
    reports = render_frames(loaded, frames, template, log_json=sys.stdout if args.log_json else None,
                            force=args.force, command_line=command_line(args))
    kept = len(frames) - len(reports)
    if args.log_json and kept:
        print(json.dumps({"stage": "render", "skipped_complete_frames": kept}))
    if not args.log_json:
        print(f"wrote {len(reports)} frame(s) to {template}" + (f"; kept {kept} complete frame(s)" if kept else ""),
              file=sys.stderr)
    return 0


def cmd_preview(args) -> int:
    from leafpipe.render.outputs.preview import preview

    if not args.output and not args.movie:
        raise InputError("preview: give -o OUT_DIR (PNGs and a contact sheet) and/or --movie OUT.mp4")
    if args.movie and not str(args.movie).lower().endswith(".mp4"):
        raise InputError(f"--movie: expected an .mp4 file (got {args.movie!r})")
    from leafpipe.atomic import check_destination

    for dest in ([Path(args.output) / "contact_sheet.png"] if args.output else []) + ([args.movie] if args.movie else []):
        check_destination(dest)          # before any frame is read
    if args.output:
        written = preview(args.src, args.output, exposure=args.exposure, layer="beauty" if args.raw else "auto",
                          view=args.view)
        print(f"wrote {len(written) - 1} preview(s) and {written[-1]}")
    if args.movie:
        from leafpipe.render.flipbook import movie_from_exrs

        path, n = movie_from_exrs(args.src, args.movie, exposure=args.exposure,
                                  layer="beauty" if args.raw else "auto", view=args.view)
        print(f"wrote {path} ({n} frames)")
    return 0


def cmd_comp(args) -> int:
    """The leaves over a plate: beauty + (1 - A) x plate x shadow, as sRGB PNGs (render.outputs.comp)."""
    from leafpipe.atomic import check_destination
    from leafpipe.render.outputs.comp import comp

    check_destination(Path(args.output) / "comp.png")       # before any frame is read
    written = comp(args.src, args.plate, args.output, exposure=args.exposure)
    print(f"wrote {len(written)} comp(s) to {args.output}")
    return 0


def cmd_flipbook(args) -> int:
    """Phases: load the shot with the review settings (the user's -D, --res win), backend, render
    straight into the movie."""
    with reporting(args):
        return _flipbook(args)


def _flipbook(args) -> int:
    from leafpipe.render.flipbook import DEFAULT_RES, REVIEW_OVERRIDES, flipbook

    out = args.output or f"{args.shot_name_hint}.mp4"
    if not str(out).lower().endswith(".mp4"):
        raise InputError(f"-o/--output: expected an .mp4 file (got {out!r})")
    args.res = args.res or DEFAULT_RES
    args.overrides = [*REVIEW_OVERRIDES, *args.overrides]
    loaded = load(args)
    frames = frames_of(args, loaded.shot)
    if out == f"{args.shot_name_hint}.mp4":
        out = f"{loaded.shot.name}.mp4"
    from leafpipe.atomic import check_destination

    check_destination(out)               # before any frame is rendered
    init(args, loaded)
    path = flipbook(loaded, frames, out, exposure=args.exposure, view=args.view, command_line=command_line(args))
    print(f"wrote {path} ({len(frames)} frames)", file=sys.stderr)
    return 0


def _view_options(p) -> None:
    """--exposure and --view (default: the EXR header's, i.e. the shot's outputs.preview)."""
    p.add_argument("--exposure", type=float, default=None, metavar="EV",
                   help="exposure in stops (default: the shot's outputs.preview.exposure_ev, else 0)")
    p.add_argument("--view", choices=("aces", "standard"), default=None,
                   help="view transform: aces (OpenColorIO ACES 1.0 SDR Video) or standard (sRGB, clipped); "
                        "default: the shot's outputs.preview.view, else aces")


def add_commands(sub) -> None:
    p = sub.add_parser("render", help="path trace frames to multi-layer EXRs", allow_abbrev=False)
    shot_options(p, frames=True)
    render_options(p)
    p.add_argument("--out", metavar="DIR", help="output directory (default: outputs.exr.path)")
    p.add_argument("--force", action="store_true", help="re-render frames whose EXR is already complete (default: skip them)")
    p.add_argument("--log-json", action="store_true",
                   help="per-frame stage timings as JSON lines on stdout (default: <dir>/<shot>.render.jsonl)")
    quiet_option(p)
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("preview", help="sRGB PNGs and a contact sheet (and/or a movie) of an EXR sequence",
                       allow_abbrev=False)
    p.add_argument("src", help="EXR directory, or the first file of a sequence")
    p.add_argument("-o", "--output", metavar="OUT_DIR", help="directory for the PNGs and contact_sheet.png")
    p.add_argument("--movie", metavar="OUT.mp4", help="also (or only) an H.264 movie, frame numbers burnt in")
    _view_options(p)
    p.add_argument("--raw", action="store_true",
                   help="show the raw beauty (default: the denoised layer where the EXR has one)")
    p.set_defaults(func=cmd_preview)

    p = sub.add_parser("comp", help="the leaves over a plate: beauty + (1 - A) x plate x shadow, as sRGB PNGs",
                       allow_abbrev=False)
    p.add_argument("src", help="EXR directory, or the first file of a sequence")
    p.add_argument("--plate", required=True, metavar="PLATE",
                   help="the plate: an sRGB PNG (or a linear EXR) for every frame, or a path with #### for each frame's")
    p.add_argument("-o", "--output", required=True, metavar="OUT_DIR", help="directory for <name>.comp.png")
    p.add_argument("--exposure", type=float, default=None, metavar="EV",
                   help="exposure of the CG against the plate, stops (default: the shot's outputs.preview.exposure_ev)")
    p.set_defaults(func=cmd_comp)

    p = sub.add_parser("flipbook", help="fast motion review: direct lighting, low spp, straight to an H.264 movie",
                       allow_abbrev=False)
    shot_options(p, frames=True)
    render_options(p)
    p.add_argument("-o", "--output", metavar="OUT.mp4", help="movie file (default: ./<shot>.mp4)")
    _view_options(p)
    quiet_option(p)
    p.set_defaults(func=cmd_flipbook, shot_name_hint="<shot>")
