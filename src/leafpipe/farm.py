"""Render-farm job bundles: an Open Job Description (2023-09) template plus its parameter values.

``leafpipe farm openjd SHOT.yaml -o BUNDLE`` validates the shot and writes a job bundle that AWS
Deadline Cloud (``deadline bundle submit BUNDLE``) and ``openjd run`` (``farm_scripts/run_local.sh``)
both run::

    BUNDLE/template.yaml          the job template (no machine paths: PATH parameters have no defaults)
    BUNDLE/parameter_values.yaml  ``parameterValues: [{name, value}]``: shot file, output folders, ...

Steps and dependencies::

    Cache  (chunked)  leafpipe cache SHOT --frames CHUNK --out CACHEDIR OVERRIDES
    Stitch            leafpipe cache --stitch CACHEDIR                  (depends on Cache)
    Render (chunked)  leafpipe render SHOT --frames CHUNK --out RENDERDIR OVERRIDES
    Preview           leafpipe preview RENDERDIR -o OUTPUTDIR/preview   (depends on Render)

Chunks use the TASK_CHUNKING extension: one ``CHUNK[INT]`` task parameter ``Frame`` over the job
parameter ``Frames`` (an OpenJD range expression, ``1001-1072``) with ``defaultTaskCount =
ChunkSize``, ``rangeConstraint: CONTIGUOUS`` and no ``targetRuntimeSeconds`` (so chunks stay fixed:
each run of consecutive frames is cut into pieces of ``ChunkSize``; :func:`plan` lists them).

Safety: no task runs a shell. Every action is ``command`` + ``args``, every value a single argv
element (``--opt=VALUE``), and the task command is ``leafpipe farm task STAGE ...``, which turns the
OpenJD chunk (``1001-1010``) into a frame spec (``1001:1010``), splits the ``Overrides`` job parameter
(POSIX shell words, parsed, never executed) and accepts only render overrides in it
(``--res --spp --leaves -D --backend --force``). Render tasks add ``--log-json``; ``leafpipe cache``
has no --res/--spp, so its tasks get them as ``-D render.resolution=[W, H]`` / ``-D render.spp=N``
(the same shot and config hash as the render). Neither passes --force unless asked: a retried chunk
skips the frames and clip layers it already completed (complete = readable and made from the same
shot, by config hash) and redoes the rest.
Values holding ``{{`` are rejected when the bundle is written, so no value can read as an OpenJD
format string. Each task tees its output (the stages'
JSON timing lines included) into ``OUTPUTDIR/logs/<Step>[.<chunk>].log``; exit status 0 done,
2 bad input, 1 run-time failure.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

from . import __version__
from .cli import _shot_options, command_line, frames_of, load, register
from .errors import InputError, LeafpipeError
from .frames import chunks, format_frame_spec, parse_ranges

TEMPLATE_NAME = "template.yaml"
VALUES_NAME = "parameter_values.yaml"
STEPS = ("Cache", "Stitch", "Render", "Preview")
DEFAULT_CHUNK_SIZE = 10

_OJD_ITEM = re.compile(r"^\s*(-?\d+)\s*(?:-\s*(-?\d+)\s*(?::\s*(-?\d+)\s*)?)?$")


# ----------------------------------------------------------------------------- frames <-> OpenJD ranges
def plan(frames: list[int], chunk_size: int) -> list[list[int]]:
    """The chunks OpenJD makes of ``frames`` (CONTIGUOUS, fixed ``chunk_size``).

    Each run of consecutive frames is cut into pieces of at most ``chunk_size`` frames; a chunk
    never spans a gap (a strided spec like ``1001:1010x2`` gives one-frame chunks).
    """
    return chunks(frames, chunk_size)


def to_openjd_range(frames: list[int]) -> str:
    """``[1001, 1002, 1003, 1010]`` -> ``"1001-1003,1010"`` (an OpenJD range expression)."""
    return format_frame_spec(frames, range_sep="-")


def parse_openjd_range(text: str) -> list[int]:
    """Parse an OpenJD range expression (``1001-1010``, ``1005-1005``, ``1-9:2,12``) into frames."""
    return parse_ranges(
        text, _OJD_ITEM, empty="--chunk: empty OpenJD range (expected e.g. 1001-1010)",
        bad_item=lambda item: f"--chunk: bad OpenJD range item {item!r} (expected N, A-B or A-B:S, e.g. 1001-1010)",
        invalid=lambda item, a, b, step: None if step >= 1 and b >= a else
        f"--chunk: range item {item!r} must be ascending with a step >= 1")


# ----------------------------------------------------------------------------- render overrides
class _OverrideParser(argparse.ArgumentParser):
    def error(self, message):                       # an InputError (exit 2), never sys.exit
        raise InputError(f"Overrides: {message}")


def _override_parser() -> argparse.ArgumentParser:
    """The only options a task's ``Overrides`` may hold (render overrides, never paths)."""
    p = _OverrideParser(prog="Overrides", add_help=False, allow_abbrev=False, exit_on_error=False)
    p.add_argument("--res", metavar="WxH")
    p.add_argument("--spp", type=int)
    p.add_argument("--leaves", type=int)
    p.add_argument("-D", dest="overrides", action="append", default=[])
    p.add_argument("--backend", choices=("llvm", "cuda"))
    p.add_argument("--force", action="store_true")
    return p


def override_argv(*, res=None, spp=None, leaves=None, defines=(), backend=None, force=False) -> list[str]:
    """Render overrides as argv elements, one value per element (``--res=32x18``, ``-Dk=v``)."""
    out = []
    if res is not None:
        out.append(f"--res={res}")
    if spp is not None:
        out.append(f"--spp={spp}")
    if leaves is not None:
        out.append(f"--leaves={leaves}")
    out += [f"-D{d}" for d in defines]       # attached form: a value starting with '-' stays a value
    if backend is not None:
        out.append(f"--backend={backend}")
    if force:
        out.append("--force")
    return out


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


def parse_overrides(text: str) -> list[str]:
    """Split the ``Overrides`` job parameter (POSIX shell words; nothing is executed or expanded)
    and return them as normalised argv elements; anything but a render override is an InputError."""
    ns = _override_namespace(text)
    return override_argv(res=ns.res, spp=ns.spp, leaves=ns.leaves, defines=ns.overrides,
                         backend=ns.backend, force=ns.force)


def cache_overrides(text: str) -> list[str]:
    """The Overrides for ``leafpipe cache``, which has no --res/--spp: they become the equivalent
    ``-D render.resolution=[W, H]`` / ``-D render.spp=N`` (after the user's -D, as in the render),
    so the cache sees the same shot (and config hash) as the render."""
    from .cli import _overrides

    ns = _override_namespace(text)
    render_d = _overrides(argparse.Namespace(overrides=[], leaves=None, res=ns.res, spp=ns.spp))
    return override_argv(leaves=ns.leaves, defines=[*ns.overrides, *render_d], backend=ns.backend,
                         force=ns.force)


def _reject_format_strings(what: str, value: str) -> str:
    if "{{" in value or "}}" in value:
        raise InputError(f"{what}: {value!r} contains '{{{{' or '}}}}', which OpenJD would read as a "
                         "format string (rename the path or change the value)")
    return value


# ----------------------------------------------------------------------------- the template
def _action(*args: str) -> dict:
    return {"command": "{{Param.LeafpipeExe}}", "args": ["farm", "task", *args]}


def _chunked(name: str, stage: str, out_param: str) -> dict:
    return {
        "name": name,
        "description": f"leafpipe {stage} of one chunk of frames (Task.Param.Frame, an OpenJD range)",
        "parameterSpace": {"taskParameterDefinitions": [{
            "name": "Frame", "type": "CHUNK[INT]", "range": "{{Param.Frames}}",
            # No targetRuntimeSeconds: adaptive chunking would merge chunks; these stay fixed.
            "chunks": {"defaultTaskCount": "{{Param.ChunkSize}}", "rangeConstraint": "CONTIGUOUS"},
        }]},
        "script": {"actions": {"onRun": _action(
            stage, "--shot={{Param.ShotFile}}", f"--out={{{{Param.{out_param}}}}}",
            "--chunk={{Task.Param.Frame}}", "--overrides={{Param.Overrides}}",
            f"--log={{{{Param.OutputDir}}}}/logs/{name}.{{{{Task.Param.Frame}}}}.log")}},
    }


def build_template(shot_name: str, *, frames: list[int], chunk_size: int, overrides: str,
                   description: str) -> dict:
    """The OpenJD 2023-09 job template (a plain dict; see the module docstring for its shape)."""
    path = {"type": "PATH"}
    return {
        "specificationVersion": "jobtemplate-2023-09",
        "extensions": ["TASK_CHUNKING"],
        "name": f"leafpipe {shot_name}",
        "description": description,
        "parameterDefinitions": [
            {"name": "ShotFile", **path, "objectType": "FILE", "dataFlow": "IN",
             "description": "The shot YAML file."},
            {"name": "Frames", "type": "STRING", "default": to_openjd_range(frames), "minLength": 1,
             "description": "Frames to process, as an OpenJD range expression (1001-1072,1080)."},
            {"name": "ChunkSize", "type": "INT", "default": chunk_size, "minValue": 1,
             "description": "Frames per Cache/Render task (consecutive frames only)."},
            {"name": "Overrides", "type": "STRING", "default": overrides,
             "description": "Render overrides for Cache and Render tasks, shell-quoted words "
                            "(--res WxH --spp N --leaves N -D key=value --backend B --force); "
                            "split, never run by a shell."},
            {"name": "OutputDir", **path, "objectType": "DIRECTORY", "dataFlow": "OUT",
             "description": "Job output root: logs/ and preview/ go here."},
            {"name": "RenderDir", **path, "objectType": "DIRECTORY", "dataFlow": "OUT",
             "description": "EXR output folder of the Render step."},
            {"name": "CacheDir", **path, "objectType": "DIRECTORY", "dataFlow": "OUT",
             "description": "USD cache folder (clips/ and the stitched root)."},
            {"name": "LeafpipeExe", **path, "objectType": "FILE",
             "description": "The leafpipe executable on the workers."},
        ],
        "steps": [
            _chunked("Cache", "cache", "CacheDir"),
            {"name": "Stitch", "description": "Stitch the Cache step's clip layers into the shot's root layer",
             "dependencies": [{"dependsOn": "Cache"}],
             "script": {"actions": {"onRun": _action(
                 "stitch", "--cache-dir={{Param.CacheDir}}", "--log={{Param.OutputDir}}/logs/Stitch.log")}}},
            _chunked("Render", "render", "RenderDir"),
            {"name": "Preview", "description": "Contact sheet of the Render step's EXRs",
             "dependencies": [{"dependsOn": "Render"}],
             "script": {"actions": {"onRun": _action(
                 "preview", "--render-dir={{Param.RenderDir}}", "--out={{Param.OutputDir}}/preview",
                 "--log={{Param.OutputDir}}/logs/Preview.log")}}},
        ],
    }


def default_leafpipe_exe() -> Path:
    """The ``leafpipe`` executable of this installation (absolute)."""
    candidates = [Path(sys.executable).parent / "leafpipe"]
    if Path(sys.argv[0]).name == "leafpipe":
        candidates.append(Path(sys.argv[0]))
    found = shutil.which("leafpipe")
    if found:
        candidates.append(Path(found))
    for c in candidates:
        if c.is_file() and os.access(c, os.X_OK):
            return c.absolute()
    raise LeafpipeError("cannot find the leafpipe executable (pass --leafpipe-exe PATH)")


def _dump(doc: dict, header: str) -> str:
    return header + yaml.safe_dump(doc, sort_keys=False, allow_unicode=False, width=100)


def write_bundle(bundle_dir: Path, template: dict, values: dict[str, object], header: str) -> None:
    """Write ``template.yaml`` and ``parameter_values.yaml`` atomically."""
    from .atomic import atomic_output

    pv = {"parameterValues": [{"name": k, "value": v} for k, v in values.items()]}
    for name, doc in ((TEMPLATE_NAME, template), (VALUES_NAME, pv)):
        with atomic_output(bundle_dir / name) as tmp:
            tmp.write_text(_dump(doc, header))


def read_template(bundle_dir: str | os.PathLike) -> dict:
    path = Path(bundle_dir) / TEMPLATE_NAME
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no job template (expected a bundle written by `leafpipe farm openjd`)") from None
    except yaml.YAMLError as e:
        raise InputError(f"{path}: not YAML: {e}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("steps"), list):
        raise InputError(f"{path}: not an OpenJD job template (no steps list)")
    return doc


def step_order(template: dict) -> list[str]:
    """Step names in dependency order (template order among steps that are ready together)."""
    deps = {s["name"]: [d["dependsOn"] for d in s.get("dependencies", [])] for s in template["steps"]}
    done: list[str] = []
    while len(done) < len(deps):
        ready = [n for n, d in deps.items() if n not in done and all(x in done for x in d)]
        if not ready:
            raise InputError(f"job template: dependency cycle or unknown step among {sorted(set(deps) - set(done))}")
        done.append(ready[0])
    return done


def read_values(bundle_dir: str | os.PathLike) -> dict[str, object]:
    path = Path(bundle_dir) / VALUES_NAME
    try:
        doc = yaml.safe_load(path.read_text())
        return {p["name"]: p["value"] for p in doc["parameterValues"]}
    except FileNotFoundError:
        raise InputError(f"{path}: missing (expected a bundle written by `leafpipe farm openjd`)") from None
    except (yaml.YAMLError, KeyError, TypeError) as e:
        raise InputError(f"{path}: expected parameterValues: [{{name, value}}, ...] ({e})") from None


# ----------------------------------------------------------------------------- tasks
def task_argv(stage: str, *, shot: str | None = None, out: str | None = None, chunk: str | None = None,
              overrides: str = "", cache_dir: str | None = None, render_dir: str | None = None) -> list[str]:
    """The leafpipe command line (after ``leafpipe``) a farm task runs, one value per element.

    Paths are made absolute so no value can start with ``-`` and read as an option. Render tasks
    pass ``--log-json``; cache tasks get --res/--spp as -D. Only an explicit --force re-does complete
    outputs.
    """
    def need(name, value):
        if not value:
            raise InputError(f"farm task {stage}: --{name} is required")
        return os.path.abspath(value)

    if stage in ("cache", "render"):
        spec = format_frame_spec(parse_openjd_range(chunk)) if chunk else None
        if spec is None:
            raise InputError(f"farm task {stage}: --chunk is required")
        argv = [stage, need("shot", shot), f"--frames={spec}", f"--out={need('out', out)}"]
        if stage == "cache":
            # no --force by default: a retried chunk skips its complete clip layers
            return argv + cache_overrides(overrides)
        # no --force by default: a retried chunk skips the frames it completed before it failed;
        # --log-json: one JSON line of stage timings per frame, into the task log
        return argv + ["--log-json"] + parse_overrides(overrides)
    if stage == "stitch":
        return ["cache", "--stitch", need("cache-dir", cache_dir)]
    if stage == "preview":
        return ["preview", need("render-dir", render_dir), "-o", need("out", out)]
    raise InputError(f"farm task: unknown stage {stage!r} (expected cache, stitch, render or preview)")


def run_logged(cmd: list[str], log: Path | None) -> int:
    """Run ``cmd`` (an argv list, no shell); tee its stdout+stderr into ``log``; return its status.

    Status 0 (done) and 2 (bad input) pass through; anything else (a run-time failure, a child
    interrupted (130/143) or killed by a signal) is 1. SIGTERM/SIGINT are passed on to the child.
    """
    fh = None
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        fh = open(log, "a", encoding="utf-8", errors="replace")
    t0 = time.monotonic()

    def emit(line: str) -> None:
        sys.stdout.write(line)
        sys.stdout.flush()
        if fh:
            fh.write(line)
            fh.flush()

    emit(json.dumps({"event": "farm_task_start", "argv": cmd, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}) + "\n")
    try:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    except OSError as e:
        emit(f"leafpipe: error: cannot start {cmd[0]}: {e}\n")
        if fh:
            fh.close()
        return 1
    previous = {s: signal.signal(s, lambda sig, _f: proc.send_signal(sig)) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        for raw in iter(proc.stdout.readline, b""):
            emit(raw.decode("utf-8", errors="replace"))
        rc = proc.wait()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    status = rc if rc in (0, 2) else 1
    emit(json.dumps({"event": "farm_task_end", "status": status, "returncode": rc,
                     "wall_s": round(time.monotonic() - t0, 3)}) + "\n")
    if rc < 0:
        emit(f"leafpipe: error: task killed by signal {-rc}\n")
    if fh:
        fh.close()
    return status


# ----------------------------------------------------------------------------- commands
def cmd_openjd(args) -> int:
    # 1. load and validate the shot with the overrides (bad input: exit 2, nothing written)
    for d in args.overrides:
        _reject_format_strings(f"-D {d.partition('=')[0]}", d)
    loaded = load(args)
    shot = loaded.shot
    frames = frames_of(args, shot)
    chunks = plan(frames, args.chunk_size)
    # 2. the values that enter the bundle: absolute paths, shell-quoted overrides, no '{{'
    out_dir = Path(args.output_dir or Path("farm_out") / shot.name).absolute()
    values: dict[str, object] = {
        "ShotFile": str(Path(args.shot).absolute()),
        "Frames": to_openjd_range(frames),
        "ChunkSize": args.chunk_size,
        "Overrides": shlex.join(override_argv(res=args.res, spp=args.spp, leaves=args.leaves,
                                              defines=args.overrides, backend=args.backend,
                                              force=args.force)),
        "OutputDir": str(out_dir),
        "RenderDir": str(Path(args.render_dir).absolute() if args.render_dir else out_dir / "render"),
        "CacheDir": str(Path(args.cache_dir).absolute() if args.cache_dir else out_dir / "cache"),
        "LeafpipeExe": str(Path(args.leafpipe_exe).absolute() if args.leafpipe_exe else default_leafpipe_exe()),
    }
    for k, v in values.items():
        _reject_format_strings(k, str(v))
    _reject_format_strings("-o", str(Path(args.output).absolute()))
    parse_overrides(values["Overrides"])                      # round trip: what the tasks will parse
    # 3. write the bundle
    description = (f"leafpipe {__version__}: shot {shot.name}, frames {values['Frames']}, "
                   f"{len(chunks)} chunks of <= {args.chunk_size}, config sha256 {loaded.config_hash()[:16]}")
    template = build_template(shot.name, frames=frames, chunk_size=args.chunk_size,
                              overrides=values["Overrides"], description=description)
    header = f"# written by {json.dumps(command_line())}\n"
    write_bundle(Path(args.output), template, values, header)
    print(f"wrote {args.output}/{TEMPLATE_NAME} and {VALUES_NAME} (shot {shot.name!r}, "
          f"{len(frames)} frames in {len(chunks)} chunks; steps {', '.join(STEPS)})")
    return 0


def cmd_plan(args) -> int:
    loaded = load(args)
    for c in plan(frames_of(args, loaded.shot), args.chunk_size):
        print(format_frame_spec(c))
    return 0


def cmd_steps(args) -> int:
    print("\n".join(step_order(read_template(args.bundle))))
    return 0


def cmd_params(args) -> int:
    print(json.dumps({k: v for k, v in read_values(args.bundle).items()}, separators=(",", ":")))
    return 0


def cmd_task(args) -> int:
    argv = task_argv(args.stage, shot=args.shot, out=args.out, chunk=args.chunk, overrides=args.overrides,
                     cache_dir=args.cache_dir, render_dir=args.render_dir)
    return run_logged([sys.executable, "-m", "leafpipe", *argv], Path(args.log) if args.log else None)


@register
def add(sub) -> None:
    p = sub.add_parser("farm", help="render-farm job bundles (Open Job Description)", allow_abbrev=False)
    fsub = p.add_subparsers(dest="farm_command", metavar="ACTION", required=True)

    q = fsub.add_parser("openjd", help="write an OpenJD job bundle (template + parameter values)",
                        allow_abbrev=False)
    _shot_options(q, frames=True)
    q.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK_SIZE, metavar="N",
                   help=f"frames per Cache/Render task (default {DEFAULT_CHUNK_SIZE})")
    q.add_argument("--res", metavar="WxH", help="override render.resolution in every task")
    q.add_argument("--spp", type=int, metavar="N", help="override render.spp in every task")
    q.add_argument("--force", action="store_true", help="tasks pass --force (overwrite existing outputs)")
    q.add_argument("--output-dir", metavar="DIR", help="job output root (default ./farm_out/<shot>)")
    q.add_argument("--render-dir", metavar="DIR", help="EXR folder (default OUTPUT_DIR/render)")
    q.add_argument("--cache-dir", metavar="DIR", help="USD cache folder (default OUTPUT_DIR/cache)")
    q.add_argument("--leafpipe-exe", metavar="PATH", help="leafpipe on the workers (default: this one)")
    q.add_argument("-o", "--output", required=True, metavar="BUNDLE_DIR", help="bundle folder to write")
    q.set_defaults(func=cmd_openjd)

    q = fsub.add_parser("plan", help="print the chunks as frame specs, one per line", allow_abbrev=False)
    _shot_options(q, frames=True)
    q.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK_SIZE, metavar="N")
    q.set_defaults(func=cmd_plan)

    q = fsub.add_parser("steps", help="print a bundle's step names in dependency order", allow_abbrev=False)
    q.add_argument("bundle", metavar="BUNDLE_DIR")
    q.set_defaults(func=cmd_steps)

    q = fsub.add_parser("params", help="print a bundle's parameter values as one line of JSON (openjd run -p)",
                        allow_abbrev=False)
    q.add_argument("bundle", metavar="BUNDLE_DIR")
    q.set_defaults(func=cmd_params)

    q = fsub.add_parser("task", help="run one farm task (what the job template's actions call)",
                        allow_abbrev=False)
    q.add_argument("stage", choices=("cache", "stitch", "render", "preview"))
    q.add_argument("--shot", metavar="SHOT.yaml")
    q.add_argument("--out", metavar="DIR", help="cache/render: output folder; preview: sheet folder")
    q.add_argument("--chunk", metavar="RANGE", help="OpenJD range of the chunk, e.g. 1001-1010")
    q.add_argument("--overrides", default="", metavar="WORDS", help="render overrides (shell words)")
    q.add_argument("--cache-dir", metavar="DIR")
    q.add_argument("--render-dir", metavar="DIR")
    q.add_argument("--log", metavar="FILE", help="also append the task's output here")
    q.set_defaults(func=cmd_task)
