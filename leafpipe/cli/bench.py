"""``leafpipe bench table2|sim|motion|frame|quality``: the benchmarks (:mod:`leafpipe.bench`), never
part of the tests. Each prints one JSON object with ``--json``, else ``key: value`` lines."""

from __future__ import annotations

from leafpipe.cli.options import backend_option, define_option, emit, init, load, render_options, shot_options
from leafpipe.errors import InputError


# ----------------------------------------------------------------------------- shared phases
def default_shot() -> str:
    """scenes/default.yaml of the current directory, else of the checkout leafpipe runs from."""
    from pathlib import Path

    import leafpipe

    for p in (Path("scenes/default.yaml"), Path(leafpipe.__file__).resolve().parents[1] / "scenes" / "default.yaml"):
        if p.is_file():
            return str(p)
    raise InputError("bench sim: no shot given and no scenes/default.yaml found; pass a shot file")


def falling_shot(args):
    """The shot as the simulation benchmarks run it: every leaf falls, from the simulation start
    (:func:`leafpipe.bench.every_leaf_falls`); ``args.overrides`` gains those overrides."""
    from leafpipe.bench import every_leaf_falls

    args.overrides = list(args.overrides) + every_leaf_falls(load(args, "simulate").shot)
    return load(args, "simulate")


def _bench_frame_of(args, shot) -> int | None:
    """``--frame``, refused (exit 2) outside the shot's range like any --frames."""
    if args.frame is None:
        return None
    from leafpipe.frames import parse_frame_spec

    return parse_frame_spec(str(args.frame), lo=shot.frames.start, hi=shot.frames.end, what="--frame")[0]


# ----------------------------------------------------------------------------- simulation
def cmd_bench_table2(args) -> int:
    """The paper's Table 2 side by side (see leafpipe.bench.table2)."""
    args.shot = args.shot or default_shot()
    items = args.counts.split(",") if args.counts else None
    if items is not None and not all(c.strip().isdigit() and int(c) > 0 for c in items):
        raise InputError(f"--counts: expected positive leaf counts separated by commas (got {args.counts!r})")
    if args.frames <= 0:
        raise InputError(f"--frames: must be > 0 (got {args.frames})")
    load(args, "features")                      # the shot and -D are checked here, before any child runs
    from leafpipe.bench.table2 import COUNTS, format_table, plot, run_table2

    counts = [int(c) for c in items] if items else COUNTS
    report = run_table2(args.shot, list(args.overrides), counts, frames=args.frames)
    if args.plot:
        plot(report, args.plot)
    if args.json:
        emit(report, True)
    else:
        print(format_table(report))
    return 0


def cmd_bench_sim(args) -> int:
    args.shot = args.shot or default_shot()
    if args.frames <= 0:
        raise InputError(f"--frames: must be > 0 (got {args.frames})")
    # the same phases as every command: load (with --leaves, -D), then the backend
    loaded = falling_shot(args)
    init(args, loaded)
    from leafpipe.bench.sim import run_bench

    res = run_bench(loaded, args.leaves, args.frames, numpy_leaves=args.numpy_leaves, warm_s=args.start_s)
    emit(res, args.json)
    return 0


def cmd_bench_motion(args) -> int:
    if args.seconds <= 0:
        raise InputError(f"--seconds: must be > 0 (got {args.seconds})")
    from leafpipe.bench.motion import CALM, run_motion

    if args.still_air:
        return _bench_still_air(args)
    loaded = falling_shot(args)
    init(args, loaded)
    calm_args = type(args)(**{**vars(args), "overrides": list(args.overrides) + list(CALM)})
    calm = load(calm_args, "simulate")
    res = run_motion(loaded.shot, calm.shot, loaded.base_dir, args.seconds, args.plot)
    emit(res, args.json)
    return 0


def _bench_still_air(args) -> int:
    """``bench motion --still-air``: the shot's leaves in the still-air experiment
    (:mod:`leafpipe.bench.still_air`)."""
    from leafpipe.bench.still_air import run_still_air, still_air_raw
    from leafpipe.config.loader import validate_dict

    loaded = load(args, "simulate")
    shot = validate_dict(still_air_raw(loaded.raw, args.leaves), file=str(loaded.path))
    init(args, loaded)
    emit(run_still_air(shot, loaded.base_dir, args.plot), args.json)
    return 0


# ----------------------------------------------------------------------------- rendering
def cmd_bench_frame(args) -> int:
    loaded = load(args)
    init(args, loaded)
    from leafpipe.bench.frame import bench_frame

    emit(bench_frame(loaded, _bench_frame_of(args, loaded.shot)), args.json)
    return 0


def cmd_bench_quality(args) -> int:
    loaded = load(args)
    init(args, loaded)
    from leafpipe.bench.quality import bench_quality

    for name in ("ref_spp", "max_spp", "target_spp"):
        if getattr(args, name) < 1:
            raise InputError(f"--{name.replace('_', '-')}: must be >= 1 (got {getattr(args, name)})")
    if args.plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise InputError("--plot: needs matplotlib (pip install 'leafpipe[plot]')") from None
    report = bench_quality(loaded, _bench_frame_of(args, loaded.shot), ref_spp=args.ref_spp, max_spp=args.max_spp,
                           target_spp=args.target_spp, target=args.target, levers=_levers(args.levers))
    if args.plot:
        from leafpipe.bench.quality import plot

        plot(report, args.plot)
    emit(report, args.json)
    return 0


def _levers(text: str) -> tuple[str, ...]:
    """``--levers``: comma-separated lever names (:func:`leafpipe.bench.levers.atoms_of`), or ``none``."""
    from leafpipe.bench.levers import atoms_of

    names = tuple(x.strip() for x in text.split(",") if x.strip())
    if names == ("none",):
        return ()
    for x in names:
        try:
            atoms_of(x)
        except ValueError as e:
            raise InputError(f"--levers: {e}") from None
    return names


def cmd_bench_look(args) -> int:
    """How the set reads in a rendered frame (see leafpipe.bench.look)."""
    from pathlib import Path

    from leafpipe.bench.look import format_figures, object_figures

    if not Path(args.exr).is_file():
        raise InputError(f"{args.exr}: no such EXR file")
    report = object_figures(args.exr)
    if args.json:
        emit(report, True)
    else:
        print(format_figures(report))
    return 0


# ----------------------------------------------------------------------------- the parser
def add_commands(sub) -> None:
    bench = sub.add_parser("bench", help="benchmarks (never part of the tests)", allow_abbrev=False)
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="ACTION", required=True)
    _add_sim(bench_sub)
    _add_render(bench_sub)


def _add_sim(bench_sub) -> None:
    q = bench_sub.add_parser("table2", help="the paper's Table 2: stored trajectories (approach 1) vs leafpipe",
                             allow_abbrev=False)
    q.add_argument("shot", nargs="?", default=None, help="shot YAML (default: scenes/default.yaml of this checkout)")
    define_option(q)
    q.add_argument("--counts", metavar="N,N,...", help="leaf counts (default 1000,10000,50000,100000,1000000)")
    q.add_argument("--frames", type=int, default=24, help="frames timed per row (default 24)")
    q.add_argument("--json", action="store_true", help="print one JSON object (default: a Markdown table)")
    q.add_argument("--plot", metavar="PNG", help="write the log-log plot of ms/frame and bytes/leaf")
    q.set_defaults(func=cmd_bench_table2)

    q = bench_sub.add_parser("sim", help="simulation: Dr.Jit vs numpy, bandwidth, compile time",
                             allow_abbrev=False)
    q.add_argument("shot", nargs="?", default=None,
                   help="shot YAML (default: the default shot, scenes/default.yaml of this checkout)")
    define_option(q)
    q.add_argument("--leaves", type=int, default=1_000_000, help="leaf count (default 1000000)")
    q.add_argument("--frames", type=int, default=24, help="frames timed (default 24)")
    q.add_argument("--start-s", type=float, default=1.0, help="seconds into the shot the timing starts")
    q.add_argument("--numpy-leaves", type=int, default=100_000,
                   help="leaves the numpy baseline runs (scaled per leaf to --leaves)")
    backend_option(q)
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=cmd_bench_sim)
    r = bench_sub.add_parser("motion", help="motion figures (frequency, acceleration, orientation, wind) "
                             "from the simulated arrays, wind on vs calm", allow_abbrev=False)
    r.add_argument("shot", help="shot YAML")
    define_option(r)
    r.add_argument("--leaves", type=int, default=6000, help="leaf count (default 6000)")
    r.add_argument("--seconds", type=float, default=15.0, help="seconds simulated from the first frame (default 15)")
    r.add_argument("--plot", metavar="DIR", default=None, help="write PNG plots here (needs matplotlib)")
    r.add_argument("--still-air", action="store_true",
                   help="the still-air experiment: the shot's leaves (5-10 cm) released from rest in calm air, "
                   "their first 1 m of drop against measured falls (descent speed, sideways travel, path length)")
    backend_option(r)
    r.add_argument("--json", action="store_true", help="print one JSON object")
    r.set_defaults(func=cmd_bench_motion)


def _add_render(bench_sub) -> None:
    q = bench_sub.add_parser("frame", help="stage breakdown of one rendered frame", allow_abbrev=False)
    shot_options(q)
    render_options(q)
    q.add_argument("--frame", type=int, help="frame to render (default: the shot's first)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=cmd_bench_frame)

    q = bench_sub.add_parser("quality", allow_abbrev=False,
                             help="relMSE against seconds, raw and denoised, vs a high-spp reference")
    shot_options(q)
    q.add_argument("--res", metavar="WxH", help="override render.resolution, e.g. 320x180")
    q.add_argument("--frame", type=int, help="frame to render (default: the shot's first)")
    q.add_argument("--ref-spp", type=int, default=1024, metavar="N",
                   help="spp of the reference (default 1024)")
    q.add_argument("--max-spp", type=int, default=256, metavar="N",
                   help="the sweep is spp 1, 2, 4 ... up to N (default 256)")
    q.add_argument("--target-spp", type=int, default=16, metavar="N",
                   help="target relMSE = the raw beauty's at N spp (default 16)")
    q.add_argument("--target", type=float, metavar="RELMSE", help="target relMSE (overrides --target-spp)")
    q.add_argument("--levers", default="plain,simplify,adaptive,filter,sobol,denoise,all", metavar="LIST",
                   help="cost levers compared: plain, simplify, adaptive, filter, sobol, denoise, all, or "
                        "several joined by + (sobol+adaptive+denoise); default: each alone and all; none: only "
                        "the raw/denoised sweep. The JSON's speedup is then the best lever's")
    q.add_argument("--plot", metavar="PNG", help="also write the log-log plot of relMSE against seconds")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=cmd_bench_quality)

    q = bench_sub.add_parser("look", allow_abbrev=False,
                             help="per object of a rendered EXR (Cryptomatte): pixels, fraction exactly 0, "
                             "mean luminance; bark over ground")
    q.add_argument("exr", help="a frame leafpipe rendered (beauty and CryptoObject layers)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=cmd_bench_look)
