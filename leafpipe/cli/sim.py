"""``leafpipe simulate`` and ``leafpipe bench sim``."""

from __future__ import annotations

import errno
import os

import numpy as np

from leafpipe.cli.options import backend_option, define_option, emit, frames_of, init, load, shot_options
from leafpipe.errors import InputError

def cmd_simulate(args) -> int:
    # 1. load and validate the shot, choose the backend
    loaded = load(args, "simulate")
    init(args, loaded)
    shot = loaded.shot
    frames = frames_of(args, shot)
    out = str(args.output)
    if not out.endswith(".npz"):
        raise InputError(f"-o/--output: expected a .npz file (got {out!r})")
    from leafpipe.atomic import atomic_output, check_destination, scratch_dir

    check_destination(out)
    # 2. simulate, frame by frame (the simulation keeps only the last grid state)
    from leafpipe.sim import LeafSim

    sim = LeafSim(shot, base_dir=loaded.base_dir)
    n, f = sim.n, len(frames)
    # 3. stream frame by frame into memory-mapped .npy members (memory holds one frame, not F),
    #    then pack them into the .npz, written atomically; the scratch folder beside it is of the
    #    atomic scheme, so a killed run's (gigabytes at a million leaves) goes with the next run
    import zipfile
    from pathlib import Path

    layout = {"positions": ((f, n, 3), np.float32), "orientations": ((f, n, 4), np.float32),
              "velocities": ((f, n, 3), np.float32), "angular_velocities": ((f, n, 3), np.float32),
              "landed": ((f, n), bool)}
    with atomic_output(out) as tmp, scratch_dir(out) as scratch:
        maps = {k: _allocated_memmap(scratch / f"{k}.npy", shape, dt) for k, (shape, dt) in layout.items()}
        leaf_id = np.zeros(n, np.uint32)
        for i, fr in enumerate(frames):
            host = sim.to_numpy(sim.state_at(fr))
            leaf_id = host["leaf_id"]
            for k, m in maps.items():
                m[i] = host[k]
        for m in maps.values():
            m.flush()
        del maps
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as z:
            for name, arr in (("frames", np.asarray(frames, np.int64)), ("leaf_id", leaf_id)):
                with z.open(f"{name}.npy", "w") as fh:
                    np.lib.format.write_array(fh, np.ascontiguousarray(arr))
            for k in layout:
                z.write(Path(scratch) / f"{k}.npy", arcname=f"{k}.npy")
    print(f"wrote {out} ({f} frames, {n} leaves)")
    return 0


def _allocated_memmap(path, shape, dtype) -> np.memmap:
    """A ``.npy`` file mapped for writing, its blocks allocated up front: on a full disk a mapped
    page that cannot be allocated kills the process (SIGBUS) when it is written; allocated here,
    the disk's refusal is an ``OSError`` (ENOSPC) before the simulation starts."""
    arr = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)
    if hasattr(os, "posix_fallocate") and arr.nbytes:
        fd = os.open(path, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, os.fstat(fd).st_size)
        except OSError as e:
            if e.errno not in (errno.EINVAL, errno.EOPNOTSUPP):   # a file system that cannot: as before
                raise
        finally:
            os.close(fd)
    return arr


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

    loaded = falling_shot(args)
    init(args, loaded)
    calm_args = type(args)(**{**vars(args), "overrides": list(args.overrides) + list(CALM)})
    calm = load(calm_args, "simulate")
    res = run_motion(loaded.shot, calm.shot, loaded.base_dir, args.seconds, args.plot)
    emit(res, args.json)
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("simulate", help="simulate the leaves and write per-frame states (.npz)",
                       allow_abbrev=False)
    shot_options(p, frames=True)
    p.add_argument("-o", "--output", required=True, help="output .npz")
    p.set_defaults(func=cmd_simulate)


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


def add_bench(bench_sub) -> None:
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
    backend_option(r)
    r.add_argument("--json", action="store_true", help="print one JSON object")
    r.set_defaults(func=cmd_bench_motion)
