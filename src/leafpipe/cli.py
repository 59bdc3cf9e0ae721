"""The ``leafpipe`` command line.

Each subcommand's ``main`` reads as numbered phases: parse, load and validate the shot, choose the
backend, run the stage, write outputs atomically. Bad input prints one located line and exits 2;
a run-time failure exits 1 with the reason on the last line.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from . import __version__
from .errors import InputError, LeafpipeError


# ----------------------------------------------------------------------------- shared options
def _shot_options(p: argparse.ArgumentParser, *, frames: bool = False, leaves: bool = True) -> None:
    p.add_argument("shot", help="shot YAML file")
    p.add_argument("-D", dest="overrides", action="append", default=[], metavar="KEY.PATH=VALUE",
                   help="override a shot field (value parsed as YAML); repeatable")
    if leaves:
        p.add_argument("--leaves", type=int, metavar="N", help="override leaves.count")
    p.add_argument("--backend", choices=("llvm", "cuda"), help="Dr.Jit backend (default: the shot's, else llvm)")
    if frames:
        p.add_argument("--frames", metavar="SPEC", help="frames to process, e.g. 1001:1100x2,1200 (default: all)")


def _overrides(args) -> list[str]:
    ov = list(getattr(args, "overrides", []) or [])
    if getattr(args, "leaves", None) is not None:
        if args.leaves <= 0:
            raise InputError(f"--leaves: must be > 0 (got {args.leaves})")
        ov.append(f"leaves.count={args.leaves}")
    res = getattr(args, "res", None)
    if res:
        w, sep, h = res.lower().partition("x")
        if not (sep and w.isdigit() and h.isdigit() and int(w) > 0 and int(h) > 0):
            raise InputError(f"--res: expected WIDTHxHEIGHT such as 1920x1080 (got {res!r})")
        ov.append(f"render.resolution=[{int(w)}, {int(h)}]")
    if getattr(args, "spp", None) is not None:
        if args.spp <= 0:
            raise InputError(f"--spp: must be > 0 (got {args.spp})")
        ov.append(f"render.spp={args.spp}")
    return ov


def load(args, workload: str = "render"):
    """Phase: load and validate the shot with the command's overrides; the memory check is for the
    command's ``workload`` (config.WORKLOADS: 'features', 'simulate' or 'render')."""
    from .config import load_shot

    return load_shot(args.shot, _overrides(args), workload)


def init(args, loaded=None):
    """Phase: choose the backend once (--backend wins over the shot)."""
    from .backend import init_backend

    name = getattr(args, "backend", None) or (loaded.shot.backend if loaded else "llvm")
    return init_backend(name)


def frames_of(args, shot) -> list[int]:
    from .frames import parse_frame_spec

    if getattr(args, "frames", None):
        return parse_frame_spec(args.frames, lo=shot.frames.start, hi=shot.frames.end)
    return list(range(shot.frames.start, shot.frames.end + 1))


_argv: list[str] | None = None


def command_line() -> str:
    """The command line of this run (the argv given to :func:`main`), shell-quoted."""
    args = _argv if _argv is not None else sys.argv[1:]
    return " ".join(shlex.quote(a) for a in ["leafpipe"] + list(args))


def emit(report: dict, as_json: bool) -> None:
    """Print a benchmark/report dict: one JSON object, or ``key: value`` lines."""
    if as_json:
        print(json.dumps(report))
    else:
        width = max((len(k) for k in report), default=0)
        for k, v in report.items():
            print(f"{k:>{width}}: {v}")


# ----------------------------------------------------------------------------- commands
def cmd_validate(args) -> int:
    loaded = load(args)
    shot = loaded.shot
    from .config import memory_estimate_bytes

    mib = {w: memory_estimate_bytes(shot, workload=w) / 2**20 for w in ("render", "simulate")}
    print(f"{args.shot}: ok (shot {shot.name!r}, frames {shot.frames.start}:{shot.frames.end} at "
          f"{shot.frames.rate} fps, {shot.leaves.count} leaves, ~{mib['render']:.0f} MiB to render, "
          f"~{mib['simulate']:.0f} MiB to simulate or cache)")
    return 0


def cmd_docs(args) -> int:
    from .atomic import atomic_output
    from .docs import generate

    text = generate()
    if args.check:
        current = Path(args.out).read_text() if Path(args.out).exists() else ""
        if current != text:
            raise LeafpipeError(f"{args.out} is out of date: run `leafpipe docs --out {args.out}`")
        print(f"{args.out}: up to date")
        return 0
    with atomic_output(args.out) as tmp:
        tmp.write_text(text)
    print(f"wrote {args.out}")
    return 0


def cmd_dataset_build(args) -> int:
    from .dataset import build_command

    out = build_command(Path(args.out))
    print(f"wrote {out}")
    return 0


def cmd_dataset_info(args) -> int:
    from .dataset import PRIMITIVES, load_dataset

    ds = load_dataset(args.path)
    print(json.dumps({"version": ds.version, "rate_hz": ds.rate_hz, "primitives": list(PRIMITIVES),
                      "variants": int(ds.samples.shape[1]), "samples": int(ds.samples.shape[2]),
                      "record_duration_s": ds.record_duration_s}, indent=2))
    return 0


def cmd_features(args) -> int:
    loaded = load(args, "features")
    init(args, loaded)
    import numpy as np

    from .dataset import load_shot_dataset
    from .features import compute_features

    shot = loaded.shot
    ds = load_shot_dataset(shot, loaded.base_dir)
    feats = compute_features(shot.seed, np.arange(shot.leaves.count, dtype=np.uint32), shot.features,
                             n_variants=int(ds.samples.shape[1]))
    feats.to_npz(args.output)
    print(f"wrote {args.output} ({shot.leaves.count} leaves)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="leafpipe", allow_abbrev=False,
        description="Falling leaves for film: simulate (Li et al. 2015 on Dr.Jit), path trace (Mitsuba 3) "
                    "to multi-layer EXRs, cache to USD, and split shots into render-farm jobs.",
        epilog="Every command takes --help. Bad input: one located line, exit status 2.")
    parser.add_argument("--version", action="version", version=f"leafpipe {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("validate", help="check a shot file", allow_abbrev=False)
    _shot_options(p)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("docs", help="generate the shot-config reference", allow_abbrev=False)
    p.add_argument("--out", default="docs/config-reference.md", help="output Markdown file")
    p.add_argument("--check", action="store_true", help="fail if the file is out of date instead of writing")
    p.set_defaults(func=cmd_docs)

    p = sub.add_parser("dataset", help="primitive-motion dataset", allow_abbrev=False)
    dsub = p.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    q = dsub.add_parser("build", help="generate the six-primitive motion dataset", allow_abbrev=False)
    q.add_argument("--out", default="dataset", help="output directory (default: dataset/)")
    q.set_defaults(func=cmd_dataset_build)
    q = dsub.add_parser("info", help="describe a dataset file", allow_abbrev=False)
    q.add_argument("path", nargs="?", default=None, help="dataset file (default: the shipped one)")
    q.set_defaults(func=cmd_dataset_info)

    p = sub.add_parser("features", help="write per-leaf trajectory features", allow_abbrev=False)
    _shot_options(p)
    p.add_argument("-o", "--output", required=True, help="output .npz")
    p.set_defaults(func=cmd_features)

    for register in _REGISTRARS:
        register(sub)
    return parser


_REGISTRARS: list = []


def register(fn):
    """Decorator for modules that add subcommands (simulation, render, cache, farm)."""
    _REGISTRARS.append(fn)
    return fn


def _load_plugins() -> None:
    import importlib

    for name in ("leafpipe.sim.cli", "leafpipe.render.cli", "leafpipe.usdcli", "leafpipe.farm"):
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name != name and not name.startswith(e.name or "\0"):
                raise


class Terminated(KeyboardInterrupt):
    """SIGTERM (a farm cancelling the task): unwinds like Ctrl-C, so temporary outputs are removed."""


def _on_sigterm(signum, frame):
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    # 1. parse arguments (unknown or mistyped flags are errors, never swallowed)
    global _argv
    _argv = list(sys.argv[1:] if argv is None else argv)
    _load_plugins()
    parser = build_parser()
    args = parser.parse_args(argv)
    # 2. run the command; map errors to exit status (SIGTERM unwinds like Ctrl-C: writers clean up)
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(args.func(args) or 0)
    except InputError as e:
        print(f"leafpipe: {e}", file=sys.stderr)
        return 2
    except LeafpipeError as e:
        print(f"leafpipe: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # file system at run time (unwritable or non-directory output...): one line
        where = f": {e.filename}" if e.filename else ""
        print(f"leafpipe: error: {e.strerror or e}{where}", file=sys.stderr)
        return 1
    except Terminated:
        print("leafpipe: terminated (SIGTERM); no partial output left", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("leafpipe: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
