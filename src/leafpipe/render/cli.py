"""``leafpipe render``, ``leafpipe preview`` and ``leafpipe bench frame``.

Each ``cmd_*`` reads as phases: parse, load and validate the shot (overrides applied), choose the
backend, run, write outputs atomically. Bad input (shot values, missing assets, frame specs) exits 2
with a located one-line message before any output is written.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time

from ..cli import _shot_options, command_line, emit, frames_of, init, load, register


def _render_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--res", metavar="WxH", help="override render.resolution, e.g. 1920x1080")
    p.add_argument("--spp", type=int, metavar="N", help="override render.spp")


def cmd_render(args) -> int:
    from .frame import output_path, render_frames

    # 1. load and validate the shot (+ -D, --res, --spp, --leaves); frames
    loaded = load(args)
    frames = frames_of(args, loaded.shot)
    # 2. backend, once
    init(args, loaded)
    # 3. render; each frame is written atomically
    template = output_path(loaded, args.out)
    reports = render_frames(loaded, frames, template, log_json=sys.stdout if args.log_json else None,
                            force=args.force, command_line=command_line())
    kept = len(frames) - len(reports)
    if args.log_json and kept:
        print(json.dumps({"stage": "render", "skipped_complete_frames": kept}))
    if not args.log_json:
        print(f"wrote {len(reports)} frame(s) to {template}" + (f"; kept {kept} complete frame(s)" if kept else ""),
              file=sys.stderr)
    return 0


def cmd_preview(args) -> int:
    from .preview import preview

    written = preview(args.src, args.output, exposure=args.exposure)
    print(f"wrote {len(written) - 1} preview(s) and {written[-1]}")
    return 0


def bench_frame(loaded, frame: int | None = None) -> dict:
    """Render one frame twice (the first warms the JIT kernel cache) and report the second's stages.

    Returns:
        ``{"frame", "resolution", "spp", "leaves", "build_s", "first_frame_s", "stages": {...},
        "total_s", "non_render_share", "aov_share", "peak_rss_mib"}``. ``non_render_share`` is the
        pipeline around the ray tracing (simulate, geometry, BVH update, write) over the frame total;
        ``aov_share`` is our own AOV/Cryptomatte ray pass; the rest is Mitsuba's beauty render.
    """
    from .frame import render_frames, shutter_offsets

    shot = loaded.shot
    frame = shot.frames.start if frame is None else int(frame)
    with tempfile.TemporaryDirectory(prefix="leafpipe-bench-") as tmp:
        template = f"{tmp}/{shot.name}.####.exr"
        t0 = time.perf_counter()
        first = render_frames(loaded, [frame], template, log_json=False, progress=False)[0]
        t1 = time.perf_counter()
        rep = render_frames(loaded, [frame], template, log_json=False, progress=False)[0]
    total = sum(rep.seconds.values())
    return {"frame": frame, "resolution": list(shot.render.resolution), "spp": shot.render.spp,
            "aov_spp": shot.render.aov_spp,
            "motion_blur_samples": len(shutter_offsets(shot.render.motion_blur.shutter_deg,
                                                       shot.render.motion_blur.samples)),
            "leaves": shot.leaves.count, "first_call_s": round(t1 - t0, 3),
            "first_frame_stages": {k: round(v, 4) for k, v in first.seconds.items()},
            "stages": {k: round(v, 4) for k, v in rep.seconds.items()}, "total_s": round(total, 4),
            "non_render_share": round((total - rep.seconds["render"] - rep.seconds["aov"]) / total, 4)
            if total else 0.0,
            "aov_share": round(rep.seconds["aov"] / total, 4) if total else 0.0,
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)}


def cmd_bench_frame(args) -> int:
    loaded = load(args)
    init(args, loaded)
    emit(bench_frame(loaded, args.frame), args.json)
    return 0


def _bench_subparsers(sub):
    """The ``bench`` command's sub-parsers: the simulation helper's if it made one, else ours."""
    bench = sub.choices.get("bench")
    if bench is None:
        bench = sub.add_parser("bench", help="benchmarks", allow_abbrev=False)
    for action in bench._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    return bench.add_subparsers(dest="bench_command", metavar="WHAT", required=True)


@register
def add(sub) -> None:
    p = sub.add_parser("render", help="path trace frames to multi-layer EXRs", allow_abbrev=False)
    _shot_options(p, frames=True)
    _render_options(p)
    p.add_argument("--out", metavar="DIR", help="output directory (default: outputs.exr.path)")
    p.add_argument("--force", action="store_true", help="re-render frames whose EXR is already complete (default: skip them)")
    p.add_argument("--log-json", action="store_true",
                   help="per-frame stage timings as JSON lines on stdout (default: <dir>/<shot>.render.jsonl)")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("preview", help="sRGB PNGs and a contact sheet of an EXR sequence", allow_abbrev=False)
    p.add_argument("src", help="EXR directory, or the first file of a sequence")
    p.add_argument("-o", "--output", required=True, metavar="OUT_DIR", help="directory for the PNGs")
    p.add_argument("--exposure", type=float, default=0.0, metavar="EV", help="exposure in stops")
    p.set_defaults(func=cmd_preview)

    q = _bench_subparsers(sub).add_parser("frame", help="stage breakdown of one rendered frame",
                                          allow_abbrev=False)
    _shot_options(q)
    _render_options(q)
    q.add_argument("--frame", type=int, help="frame to render (default: the shot's first)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=cmd_bench_frame)
