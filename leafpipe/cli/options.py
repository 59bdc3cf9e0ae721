"""The options and phases every command shares: one place declares ``SHOT -D --leaves --backend
--frames --res --spp``, turns them into shot overrides, loads the shot and chooses the backend."""

from __future__ import annotations

import argparse
import json
import shlex



# ----------------------------------------------------------------------------- declaring options
def shot_options(p: argparse.ArgumentParser, *, frames: bool = False, leaves: bool = True,
                 shot_optional: bool = False) -> None:
    """The shot file plus ``-D``, ``--leaves``, ``--backend`` and (``frames=True``) ``--frames``."""
    if shot_optional:
        p.add_argument("shot", nargs="?", default=None, help="shot YAML file")
    else:
        p.add_argument("shot", help="shot YAML file")
    define_option(p)
    if leaves:
        p.add_argument("--leaves", type=int, metavar="N", help="override leaves.count")
    backend_option(p)
    if frames:
        p.add_argument("--frames", metavar="SPEC", help="frames to process, e.g. 1001:1100x2,1200 (default: all)")


def define_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("-D", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                   help="override a shot field (value parsed as YAML); repeatable")


def backend_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=("llvm", "cuda"), help="Dr.Jit backend (default: the shot's, else llvm)")


def render_options(p: argparse.ArgumentParser, *, what: str = "") -> None:
    """``--res WxH`` and ``--spp N`` (``what``: where they apply, for the help text)."""
    p.add_argument("--res", metavar="WxH", help=f"override render.resolution{what}, e.g. 1920x1080")
    p.add_argument("--spp", type=int, metavar="N", help=f"override render.spp{what}")


def quiet_option(p: argparse.ArgumentParser) -> None:
    """``-q/--quiet``: no stage messages or progress line (:func:`reporting`)."""
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no stage messages or progress line on stderr (warnings and errors still print)")


def reporting(args):
    """Phase: the command's progress on stderr (:class:`leafpipe.progress.Reporter`: stage messages,
    and a frame line with an ETA), unless ``--quiet``; a context manager around the work."""
    import contextlib
    import sys

    from leafpipe import progress

    if getattr(args, "quiet", False):
        return contextlib.nullcontext()
    return progress.reporting(progress.Reporter(sys.stderr))


# ----------------------------------------------------------------------------- options -> overrides
def overrides(args) -> list[str]:
    """The shot overrides of the parsed options: ``-D`` as given, then ``--leaves``, ``--res``, ``--spp``
    (:func:`leafpipe.config.shorthand.shorthand_overrides`)."""
    from leafpipe.config.shorthand import shorthand_overrides

    return shorthand_overrides(getattr(args, "overrides", []) or [], leaves=getattr(args, "leaves", None),
                               res=getattr(args, "res", None), spp=getattr(args, "spp", None))


# ----------------------------------------------------------------------------- phases
def load(args, workload: str = "render", memory_bytes: int | None = None):
    """Phase: load and validate the shot with the command's overrides; the memory check is for the
    command's ``workload`` (config.WORKLOADS: 'features', 'simulate' or 'render') on this machine,
    or on one of ``memory_bytes``."""
    from leafpipe.config import load_shot

    return load_shot(args.shot, overrides(args), workload, memory_bytes)


def init(args, loaded=None):
    """Phase: choose the backend once (--backend wins over the shot)."""
    from leafpipe.backend import init_backend

    name = getattr(args, "backend", None) or (loaded.shot.backend if loaded else "llvm")
    return init_backend(name)


def frames_of(args, shot) -> list[int]:
    from leafpipe.frames import parse_frame_spec

    if getattr(args, "frames", None):
        return parse_frame_spec(args.frames, lo=shot.frames.start, hi=shot.frames.end)
    return list(range(shot.frames.start, shot.frames.end + 1))


def command_line(args) -> str:
    """``args`` (the argv after ``leafpipe``) as one shell-quoted line, for headers and logs."""
    return " ".join(shlex.quote(a) for a in ["leafpipe", *args.argv])


def emit(report: dict, as_json: bool) -> None:
    """Print a benchmark/report dict: one JSON object, or ``key: value`` lines."""
    if as_json:
        print(json.dumps(report))
    else:
        width = max((len(k) for k in report), default=0)
        for k, v in report.items():
            print(f"{k:>{width}}: {v}")
