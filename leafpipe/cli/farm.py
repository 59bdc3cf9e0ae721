"""``leafpipe farm openjd|plan|steps|params|task``: OpenJD job bundles and the tasks they run.

The bundle's tasks call ``leafpipe farm task STAGE ...``, which parses the job parameters and runs
the leafpipe command line of the task contract (:func:`leafpipe.farm.job.task_argv`) through
:func:`leafpipe.farm.tasks.run_logged`. A task's ``Overrides`` parameter may hold render overrides
only; they are parsed here with the same option declarations as the commands themselves
(:mod:`leafpipe.cli.options`) into a :class:`leafpipe.farm.job.Overrides`.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from leafpipe.cli.options import (backend_option, command_line, define_option, frames_of, load, render_options,
                                  shot_options)
from leafpipe.errors import InputError
from leafpipe.farm.job import (DEFAULT_CHUNK_SIZE, STAGES, STEP_WORKLOADS, STEPS, Overrides, farm_job, plan, task_argv,
                               worker_memory_mib)
from leafpipe.farm.openjd import (TEMPLATE_NAME, VALUES_NAME, parameter_values, parse_openjd_range, read_template,
                                  read_values, reject_format_strings, step_order, write_bundle)
from leafpipe.farm.tasks import run_logged
from leafpipe.frames import format_frame_spec


class _OverrideParser(argparse.ArgumentParser):
    def error(self, message):                       # an InputError (exit 2), never sys.exit
        raise InputError(f"Overrides: {message}")


def _override_parser() -> argparse.ArgumentParser:
    """The only options a task's ``Overrides`` may hold (render overrides, never paths)."""
    p = _OverrideParser(prog="Overrides", add_help=False, allow_abbrev=False, exit_on_error=False)
    render_options(p)
    p.add_argument("--leaves", type=int)
    define_option(p)
    backend_option(p)
    p.add_argument("--force", action="store_true")
    return p


def _override_namespace(text: str) -> argparse.Namespace:
    try:
        words = shlex.split(text or "", comments=False, posix=True)
    except ValueError as e:
        raise InputError(f"Overrides: cannot split {text!r} into words: {e}") from None
    try:
        return _override_parser().parse_args(words)
    except argparse.ArgumentError as e:
        raise InputError(f"Overrides: {e} (in {text!r}; expected --res WxH, --spp N, --leaves N, "
                         "-D key=value, --backend B, --force)") from None


def parse_overrides(text: str) -> Overrides:
    """Split the ``Overrides`` job parameter (POSIX shell words; nothing is executed or expanded);
    anything but a render override is an InputError."""
    ns = _override_namespace(text)
    return Overrides(res=ns.res, spp=ns.spp, leaves=ns.leaves, defines=tuple(ns.overrides), backend=ns.backend,
                     force=ns.force)


def cmd_openjd(args) -> int:
    # 1. load and validate the shot with the overrides (bad input: exit 2, nothing written)
    for d in args.overrides:
        reject_format_strings(f"-D {d.partition('=')[0]}", d)
    if args.worker_memory <= 0:
        raise InputError(f"--worker-memory: must be > 0 GiB (got {args.worker_memory:g})")
    loaded = load(args, memory_bytes=int(args.worker_memory * 2**30))   # the farm node's memory, not ours
    shot = loaded.shot
    frames = frames_of(args, shot)
    from leafpipe.config import memory_estimate_bytes
    from leafpipe.config.resources import asset_bytes

    assets = asset_bytes(loaded)
    need = {w: memory_estimate_bytes(shot, workload=w, assets=assets) for w in ("render", "simulate")}
    # 2. the job: absolute paths, shell-quoted overrides, no '{{' in any value
    job = farm_job(shot.name, args.shot, frames, chunk_size=args.chunk_size,
                   overrides=Overrides(res=args.res, spp=args.spp, leaves=args.leaves, defines=tuple(args.overrides),
                                       backend=args.backend, force=args.force),
                   output_dir=args.output_dir, render_dir=args.render_dir, cache_dir=args.cache_dir,
                   leafpipe_exe=args.leafpipe_exe, config_hash=loaded.config_hash(),
                   memory_mib={step: worker_memory_mib(need[w]) for step, w in STEP_WORKLOADS.items()})
    values = parameter_values(job)
    reject_format_strings("-o", str(Path(args.output).absolute()))
    parse_overrides(values["Overrides"])                      # round trip: what the tasks will parse
    # 3. write the bundle
    write_bundle(Path(args.output), job, f"# written by {json.dumps(command_line(args))}\n")
    print(f"wrote {args.output}/{TEMPLATE_NAME} and {VALUES_NAME} (shot {shot.name!r}, "
          f"{len(frames)} frames in {len(job.chunks())} chunks; steps {', '.join(STEPS)}); a task needs "
          f"~{need['render'] / 2**30:.1f} GiB to render, ~{need['simulate'] / 2**30:.1f} GiB to cache, of the "
          f"worker's {args.worker_memory:g} GiB (hostRequirements: amount.worker.memory >= "
          f"{job.memory_mib['Render']} MiB to render, {job.memory_mib['Cache']} MiB to cache)")
    return 0


def cmd_plan(args) -> int:
    loaded = load(args)
    for c in plan(frames_of(args, loaded.shot), args.chunk_size):
        print(format_frame_spec(c))
    return 0


def cmd_steps(args) -> int:
    template = read_template(args.bundle)
    deps = {s["name"]: [d["dependsOn"] for d in s.get("dependencies", [])] for s in template["steps"]}
    for name in step_order(template):
        print(f"{name} {','.join(deps[name]) or '-'}" if args.deps else name)
    return 0


def cmd_params(args) -> int:
    print(json.dumps({k: v for k, v in read_values(args.bundle).items()}, separators=(",", ":")))
    return 0


def cmd_task(args) -> int:
    chunk = parse_openjd_range(args.chunk) if args.chunk else None
    overrides = parse_overrides(args.overrides) if args.stage in ("cache", "render") else None
    argv = task_argv(args.stage, shot=args.shot, out=args.out, chunk=chunk, overrides=overrides,
                     cache_dir=args.cache_dir, render_dir=args.render_dir)
    return run_logged([sys.executable, "-m", "leafpipe", *argv], Path(args.log) if args.log else None)


def add_commands(sub) -> None:
    p = sub.add_parser("farm", help="render-farm job bundles (Open Job Description)", allow_abbrev=False)
    fsub = p.add_subparsers(dest="farm_command", metavar="ACTION", required=True)

    q = fsub.add_parser("openjd", help="write an OpenJD job bundle (template + parameter values)",
                        allow_abbrev=False)
    shot_options(q, frames=True)
    q.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK_SIZE, metavar="N",
                   help=f"frames per Cache/Render task (default {DEFAULT_CHUNK_SIZE})")
    render_options(q, what=" in every task")
    q.add_argument("--force", action="store_true", help="tasks pass --force (overwrite existing outputs)")
    q.add_argument("--worker-memory", type=float, default=16.0, metavar="GiB",
                   help="memory of the farm node the tasks run on; the shot must fit in 80%% of it (default 16)")
    q.add_argument("--output-dir", metavar="DIR", help="job output root (default ./farm_out/<shot>)")
    q.add_argument("--render-dir", metavar="DIR", help="EXR folder (default OUTPUT_DIR/render)")
    q.add_argument("--cache-dir", metavar="DIR", help="USD cache folder (default OUTPUT_DIR/cache)")
    q.add_argument("--leafpipe-exe", metavar="PATH", help="leafpipe on the workers (default: this one)")
    q.add_argument("-o", "--output", required=True, metavar="BUNDLE_DIR", help="bundle folder to write")
    q.set_defaults(func=cmd_openjd)

    q = fsub.add_parser("plan", help="print the chunks as frame specs, one per line", allow_abbrev=False)
    shot_options(q, frames=True)
    q.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK_SIZE, metavar="N")
    q.set_defaults(func=cmd_plan)

    q = fsub.add_parser("steps", help="print a bundle's step names in dependency order", allow_abbrev=False)
    q.add_argument("bundle", metavar="BUNDLE_DIR")
    q.add_argument("--deps", action="store_true", help="print 'STEP DEP1,DEP2' ('-' for none) per line")
    q.set_defaults(func=cmd_steps)

    q = fsub.add_parser("params", help="print a bundle's parameter values as one line of JSON (openjd run -p)",
                        allow_abbrev=False)
    q.add_argument("bundle", metavar="BUNDLE_DIR")
    q.set_defaults(func=cmd_params)

    q = fsub.add_parser("task", help="run one farm task (what the job template's actions call)",
                        allow_abbrev=False)
    q.add_argument("stage", choices=STAGES)
    q.add_argument("--shot", metavar="SHOT.yaml")
    q.add_argument("--out", metavar="DIR", help="cache/render: output folder; preview: sheet folder")
    q.add_argument("--chunk", metavar="RANGE", help="OpenJD range of the chunk, e.g. 1001-1010")
    q.add_argument("--overrides", default="", metavar="WORDS", help="render overrides (shell words)")
    q.add_argument("--cache-dir", metavar="DIR")
    q.add_argument("--render-dir", metavar="DIR")
    q.add_argument("--log", metavar="FILE", help="also append the task's output here")
    q.set_defaults(func=cmd_task)
