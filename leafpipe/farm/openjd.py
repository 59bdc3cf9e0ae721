"""Render-farm job bundles: an Open Job Description (2023-09) template plus its parameter values.

``leafpipe farm openjd SHOT.yaml -o BUNDLE`` validates the shot and writes a job bundle that AWS
Deadline Cloud (``deadline bundle submit BUNDLE``) and ``openjd run`` (``farm_scripts/run_local.sh``)
both run::

    BUNDLE/template.yaml          the job template (no machine paths: PATH parameters have no defaults)
    BUNDLE/parameter_values.yaml  ``parameterValues: [{name, value}]``: shot file, output folders, ...

The job (:class:`leafpipe.farm.job.FarmJob`: steps, values, chunks and the task contract) is the
farm's; this module adapts it. Each job value is a job parameter of the same name; the steps are
OpenJD steps with their dependencies (Stitch on Cache, Preview on Render).

Chunks use the TASK_CHUNKING extension: one ``CHUNK[INT]`` task parameter ``Frame`` over the job
parameter ``Frames`` (an OpenJD range expression, ``1001-1072``) with ``defaultTaskCount =
ChunkSize``, ``rangeConstraint: CONTIGUOUS`` and no ``targetRuntimeSeconds`` (so chunks stay fixed:
each run of consecutive frames is cut into pieces of ``ChunkSize``, as :func:`leafpipe.farm.job.plan`
lists them).

Safety: no task runs a shell. Every action is ``command`` + ``args``, every value a single argv
element (``--opt=VALUE``), and the task command is ``leafpipe farm task STAGE ...``, which turns the
OpenJD chunk (``1001-1010``) into a frame spec (``1001:1010``), splits the ``Overrides`` job parameter
(POSIX shell words, parsed, never executed) and accepts only render overrides in it
(``--res --spp --leaves -D --backend --force``). Render tasks add ``--log-json``; ``leafpipe cache``
has no --res/--spp, so its tasks get them as ``-D render.resolution=[W, H]`` / ``-D render.spp=N``
(the same shot and config hash as the render). Neither passes --force unless asked: a retried chunk
skips the frames and clip layers it already completed (complete = readable and made from the same
shot, by config hash) and redoes the rest.
Memory: the Cache, Stitch and Render steps carry ``hostRequirements`` with the amount
``amount.worker.memory`` (MiB) at least what their tasks need (the resource estimate of
:mod:`leafpipe.config.resources` for the shot, its overrides and assets, over the 80 % share the
memory check allows: :func:`leafpipe.farm.job.worker_memory_mib`), so a scheduler places them on
workers that hold them; ``--worker-memory`` is the farm's worker size the shot is checked against.
Values holding ``{{`` are rejected when the bundle is written, so no value can read as an OpenJD
format string. Each task tees its output (the stages'
JSON timing lines included) into ``OUTPUTDIR/logs/<Step>[.<chunk>].log``; exit status 0 done,
2 bad input, 1 run-time failure.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import yaml

from leafpipe.errors import InputError
from leafpipe.farm.job import PARAMETERS, FarmJob
from leafpipe.frames import format_frame_spec, parse_frame_spec

TEMPLATE_NAME = "template.yaml"
VALUES_NAME = "parameter_values.yaml"


# ----------------------------------------------------------------------------- frames <-> OpenJD ranges
def to_openjd_range(frames: list[int]) -> str:
    """``[1001, 1002, 1003, 1010]`` -> ``"1001-1003,1010"`` (an OpenJD range expression)."""
    return format_frame_spec(frames, range_sep="-")


def parse_openjd_range(text: str) -> list[int]:
    """Parse an OpenJD range expression (``1001-1010``, ``1005-1005``, ``1-9:2,12``) into frames.

    OpenJD writes a step as ``A-B:S``; that is fileseq's ``A-BxS``."""
    items = [re.sub(r"^\s*(-?\d+)\s*-\s*(-?\d+)\s*:\s*(\d+)\s*$", r"\1-\2x\3", t) for t in (text or "").split(",")]
    return parse_frame_spec(",".join(items), what="--chunk", usd=False)


def reject_format_strings(what: str, value: str) -> str:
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


def host_requirements(job: FarmJob, step: dict) -> dict:
    """``step`` with OpenJD ``hostRequirements`` when the job knows its tasks' memory: the amount
    ``amount.worker.memory`` (MiB, the 2023-09 unit) at least :attr:`FarmJob.memory_mib` of it."""
    mib = job.memory_mib.get(step["name"])
    if mib is None:
        return step
    return {**step, "hostRequirements": {"amounts": [{"name": "amount.worker.memory", "min": int(mib)}]}}


def build_template(job: FarmJob) -> dict:
    """The OpenJD 2023-09 job template of ``job`` (a plain dict; see the module docstring for its
    shape): its values are the parameters' defaults where the template has them; steps whose
    memory the job knows carry ``hostRequirements`` (:func:`host_requirements`)."""
    template = _template(job)
    template["steps"] = [host_requirements(job, s) for s in template["steps"]]
    return template


def _template(job: FarmJob) -> dict:
    path = {"type": "PATH"}
    values = job.values()
    return {
        "specificationVersion": "jobtemplate-2023-09",
        "extensions": ["TASK_CHUNKING"],
        "name": f"leafpipe {job.shot_name}",
        "description": job.description(),
        "parameterDefinitions": [
            {"name": "ShotFile", **path, "objectType": "FILE", "dataFlow": "IN",
             "description": "The shot YAML file."},
            {"name": "Frames", "type": "STRING", "default": values["Frames"], "minLength": 1,
             "description": "Frames to process, as an OpenJD range expression (1001-1072,1080)."},
            {"name": "ChunkSize", "type": "INT", "default": values["ChunkSize"], "minValue": 1,
             "description": "Frames per Cache/Render task (consecutive frames only)."},
            {"name": "Overrides", "type": "STRING", "default": values["Overrides"],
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
                 "stitch", "--cache-dir={{Param.CacheDir}}", "--chunk={{Param.Frames}}",
                 "--log={{Param.OutputDir}}/logs/Stitch.log")}}},
            _chunked("Render", "render", "RenderDir"),
            {"name": "Preview", "description": "Contact sheet of the Render step's EXRs",
             "dependencies": [{"dependsOn": "Render"}],
             "script": {"actions": {"onRun": _action(
                 "preview", "--render-dir={{Param.RenderDir}}", "--out={{Param.OutputDir}}/preview",
                 "--log={{Param.OutputDir}}/logs/Preview.log")}}},
        ],
    }


def _dump(doc: dict, header: str) -> str:
    return header + yaml.safe_dump(doc, sort_keys=False, allow_unicode=False, width=100)


def parameter_values(job: FarmJob) -> dict[str, object]:
    """The job's values as OpenJD parameter values, refused when one holds ``{{`` or ``}}``."""
    values = job.values()
    for k, v in values.items():
        reject_format_strings(k, str(v))
    return values


def write_bundle(bundle_dir: Path, job: FarmJob, header: str) -> None:
    """Write ``template.yaml`` and ``parameter_values.yaml`` of ``job`` atomically (nothing is
    written when a value holds ``{{``)."""
    from leafpipe.atomic import atomic_output

    values = parameter_values(job)
    template = build_template(job)
    pv = {"parameterValues": [{"name": k, "value": values[k]} for k in PARAMETERS]}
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
