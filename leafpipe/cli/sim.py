"""``leafpipe simulate``: per-frame leaf states to one ``.npz`` (:mod:`leafpipe.sim.output`)."""

from __future__ import annotations

from leafpipe.cli.options import frames_of, init, load, quiet_option, reporting, shot_options
from leafpipe.errors import InputError


def cmd_simulate(args) -> int:
    with reporting(args):
        return _simulate(args)


def _simulate(args) -> int:
    # 1. load and validate the shot, choose the backend
    loaded = load(args, "simulate")
    init(args, loaded)
    shot = loaded.shot
    frames = frames_of(args, shot)
    out = str(args.output)
    if not out.endswith(".npz"):
        raise InputError(f"-o/--output: expected a .npz file (got {out!r})")
    from leafpipe.atomic import check_destination

    check_destination(out)
    # 2. simulate frame by frame, streamed into the .npz (written atomically)
    from leafpipe.sim import LeafSim
    from leafpipe.sim.output import write_states

    sim = LeafSim(shot, base_dir=loaded.base_dir)
    write_states(sim, frames, out)
    print(f"wrote {out} ({len(frames)} frames, {sim.n} leaves)")
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("simulate", help="simulate the leaves and write per-frame states (.npz)",
                       allow_abbrev=False)
    shot_options(p, frames=True)
    p.add_argument("-o", "--output", required=True, help="output .npz")
    quiet_option(p)
    p.set_defaults(func=cmd_simulate)
