"""Farm job bundles: OpenJD template structure, `openjd check`, chunk plans, injection, local runs.

The fast tests run the real `openjd run` (via farm_scripts/run_local.sh) with a stand-in for
leafpipe that records its argv, so the template, the chunking and the quoting are exercised by
OpenJD itself. test_bundle_end_to_end runs the real stages (skipped until render/cache/preview exist).
"""

from __future__ import annotations

import json
import os
import shlex
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from leafpipe.cli import farm as farm_cli
from leafpipe.farm import job, openjd, tasks
from leafpipe.cli import main
from leafpipe.errors import InputError
from leafpipe.frames import parse_frame_spec

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
OPENJD = BIN / "openjd"
LEAFPIPE = BIN / "leafpipe"
RUN_LOCAL = ROOT / "farm_scripts" / "run_local.sh"

TINY_SHOT = """\
version: 1
name: tiny
seed: 3
frames: {start: 1001, end: 1012, fps: 24}
leaves:
  count: 60
emitters:
  - {name: tree, center: [0, 3, 0], radii: [1, 0.5, 1]}
camera: {position: [0.0, 1.7, 9.5], target: [0.0, 2.6, -2.5]}
"""

# a string field of the schema with shell metacharacters in it: must arrive as one argv element
EVIL_D = "outputs.exr.path=r/x; touch {marker} ;/####.exr"     # one # run: a second is refused


def _env():
    env = dict(os.environ)
    env["PATH"] = f"{BIN}{os.pathsep}{env.get('PATH', '')}"
    env["LEAFPIPE"], env["OPENJD"] = str(LEAFPIPE), str(OPENJD)
    return env


def _bundle(tmp_path: Path, shot_dir: Path, *extra: str, frames: str | None = None,
            chunk: int = 2, shot_text: str = TINY_SHOT) -> tuple[Path, Path]:
    shot_dir.mkdir(parents=True, exist_ok=True)
    shot = shot_dir / "shot.yaml"
    shot.write_text(shot_text)
    bundle = tmp_path / "bundle"
    argv = ["farm", "openjd", str(shot), "--chunk-size", str(chunk), "-o", str(bundle),
            "--output-dir", str(tmp_path / "out"), *extra]
    if frames:
        argv += ["--frames", frames]
    assert main(argv) == 0
    return bundle, shot


def _fake_leafpipe(tmp_path: Path) -> tuple[Path, Path]:
    """An executable that appends its argv (JSON) to calls.jsonl and succeeds."""
    exe, calls = tmp_path / "fake_leafpipe", tmp_path / "calls.jsonl"
    exe.write_text(f"#!{sys.executable}\nimport json, sys\n"
                   f"open({str(calls)!r}, 'a').write(json.dumps(sys.argv[1:]) + '\\n')\n")
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    return exe, calls


def _opt(args: list[str], name: str) -> str:
    (v,) = [a.split("=", 1)[1] for a in args if a.startswith(f"--{name}=")]
    return v


# ----------------------------------------------------------------------------- template
def test_template_passes_openjd_check(tmp_path):
    bundle, _ = _bundle(tmp_path, tmp_path / "shots", "--res", "32x18", "--spp", "2", "-D", "render.aov_spp=1")
    r = subprocess.run([str(OPENJD), "check", str(bundle / "template.yaml")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "passes validation" in r.stdout


def test_host_requirements_are_the_memory_estimate(tmp_path):
    """Each heavy step asks for a worker with the memory its tasks need, as OpenJD's model reads the
    template (``openjd check`` passes it too, above): the README's figures typed in, over the 80 %
    the memory check allows, in MiB: Cache and Stitch 1400 B a leaf + 200 MiB, Render 2400 B a leaf
    + 2000 B a pixel + 320 MiB; the tiny shot has no asset files. Preview asks nothing."""
    import math

    from openjd.model import DocumentType, decode_job_template, document_string_to_object

    bundle, _ = _bundle(tmp_path, tmp_path / "shots", "--res", "32x18", "--leaves", "500", "--worker-memory", "4")
    doc = document_string_to_object(document=(bundle / "template.yaml").read_text(), document_type=DocumentType.YAML)
    template = decode_job_template(template=doc, supported_extensions=["TASK_CHUNKING"])
    got = {}
    for step in template.steps:
        req = step.hostRequirements
        got[step.name] = None if req is None else [(a.name, a.min, a.max) for a in req.amounts]
    cache = math.ceil((500 * 1400 + 200 * 2**20) / 0.8 / 2**20)
    render = math.ceil((500 * 2400 + 32 * 18 * 2000 + 320 * 2**20) / 0.8 / 2**20)
    assert got == {"Cache": [("amount.worker.memory", cache, None)], "Stitch": [("amount.worker.memory", cache, None)],
                   "Render": [("amount.worker.memory", render, None)], "Preview": None}, got


def test_template_steps_dependencies_and_chunking(tmp_path):
    bundle, shot = _bundle(tmp_path, tmp_path / "shots", "--res", "32x18", "--spp", "2", "--leaves", "60",
                           "-D", "render.aov_spp=1", frames="1001:1006,1010", chunk=3)
    t = yaml.safe_load((bundle / "template.yaml").read_text())
    assert t["specificationVersion"] == "jobtemplate-2023-09" and t["extensions"] == ["TASK_CHUNKING"]
    steps = {s["name"]: s for s in t["steps"]}
    assert list(steps) == ["Cache", "Stitch", "Render", "Preview"]
    deps = {n: [d["dependsOn"] for d in s.get("dependencies", [])] for n, s in steps.items()}
    assert deps == {"Cache": [], "Stitch": ["Cache"], "Render": [], "Preview": ["Render"]}
    assert openjd.step_order(t) == ["Cache", "Stitch", "Render", "Preview"]
    for name in ("Cache", "Render"):
        (p,) = steps[name]["parameterSpace"]["taskParameterDefinitions"]
        assert p["type"] == "CHUNK[INT]" and p["range"] == "{{Param.Frames}}"
        # fixed chunks: no adaptive targetRuntimeSeconds, contiguous ranges
        assert p["chunks"] == {"defaultTaskCount": "{{Param.ChunkSize}}", "rangeConstraint": "CONTIGUOUS"}
        args = steps[name]["script"]["actions"]["onRun"]["args"]
        assert "--overrides={{Param.Overrides}}" in args and "--chunk={{Task.Param.Frame}}" in args
    for s in t["steps"]:                       # argv lists only: no shell, no embedded scripts
        action = s["script"]["actions"]["onRun"]
        assert action["command"] == "{{Param.LeafpipeExe}}" and isinstance(action["args"], list)
        assert "embeddedFiles" not in s["script"]
    values = openjd.read_values(bundle)
    assert values["Frames"] == "1001-1006,1010" and values["ChunkSize"] == 3
    assert values["ShotFile"] == str(shot.absolute())
    assert Path(values["LeafpipeExe"]).is_file()
    assert farm_cli.parse_overrides(values["Overrides"]).argv() == [
        "--res=32x18", "--spp=2", "--leaves=60", "-Drender.aov_spp=1"]
    # PATH parameters carry no (absolute) defaults; their values are in parameter_values.yaml
    for p in t["parameterDefinitions"]:
        if p["type"] == "PATH":
            assert "default" not in p and p["name"] in values


# ----------------------------------------------------------------------------- chunks
@pytest.mark.parametrize("spec,size", [("1001:1012", 5), ("1001:1012", 1), ("1001:1012", 50),
                                       ("1001:1004,1007,1009:1012", 3), ("1001:1011x2", 4)])
def test_plan_covers_frames_once(spec, size):
    frames = parse_frame_spec(spec)
    plan = job.plan(frames, size)
    flat = [f for c in plan for f in c]
    assert flat == frames                                          # every frame exactly once, in order
    assert all(len(c) <= size and c == list(range(c[0], c[-1] + 1)) for c in plan)   # contiguous
    assert openjd.parse_openjd_range(openjd.to_openjd_range(frames)) == frames


def test_plan_cli(capsys, shot_file):
    shot = shot_file(TINY_SHOT)
    assert main(["farm", "plan", str(shot), "--chunk-size", "5"]) == 0
    assert capsys.readouterr().out.split() == ["1001:1004", "1005:1008", "1009:1012"]   # 12 frames: 3 even chunks
    assert main(["farm", "plan", str(shot), "--frames", "1001:1003,1008", "--chunk-size", "2"]) == 0
    assert capsys.readouterr().out.split() == ["1001:1002", "1003", "1008"]


def test_openjd_ranges():
    assert openjd.parse_openjd_range("1001-1003") == [1001, 1002, 1003]
    assert openjd.parse_openjd_range("1005-1005") == [1005]
    assert openjd.parse_openjd_range("-3--1,4,7-11:2") == [-3, -2, -1, 4, 7, 9, 11]
    assert openjd.to_openjd_range([-3, -2, -1, 4, 5]) == "-3--1,4-5"
    for bad in ("", "a", "5-1", "1-5:0", "1:5"):
        with pytest.raises(InputError, match="--chunk"):
            openjd.parse_openjd_range(bad)


# ----------------------------------------------------------------------------- overrides and injection
def test_overrides_parse_and_reject():
    evil = "outputs.exr.path=a b; touch /tmp/x `id` $(id)"
    words = shlex.join(["--res", "32x18", "--spp=2", "-D", evil, "--backend", "llvm", "--force"])
    assert farm_cli.parse_overrides(words).argv() == ["--res=32x18", "--spp=2", f"-D{evil}", "--backend=llvm",
                                                      "--force"]
    assert farm_cli.parse_overrides("").argv() == []
    for bad in ("--out /", "--frames 1:2", "extra", "--spp two", "-D 'unterminated", "--backend metal"):
        with pytest.raises(InputError, match="Overrides"):
            farm_cli.parse_overrides(bad)


def _task_argv(stage: str, *, chunk: str | None = None, overrides: str = "", **kw) -> list[str]:
    """What `leafpipe farm task STAGE --chunk=RANGE --overrides=WORDS ...` runs: its options parsed
    as the command parses them, then the job's task contract."""
    return job.task_argv(stage, chunk=openjd.parse_openjd_range(chunk) if chunk else None,
                         overrides=farm_cli.parse_overrides(overrides), **kw)


def test_task_argv_one_value_per_element(tmp_path):
    evil = "outputs.exr.path=r/x; touch /tmp/pwned/####.exr"
    argv = _task_argv("render", shot="a b; c/shot.yaml", out="renders", chunk="1001-1002",
                          overrides=shlex.join(["--res", "32x18", "-D", evil]))
    assert argv == ["render", os.path.abspath("a b; c/shot.yaml"), "--frames=1001:1002",
                    f"--out={os.path.abspath('renders')}", "--log-json", "--res=32x18", f"-D{evil}"]
    # cache has no --res/--spp: the same shot through -D (after the user's -D, as in the render)
    argv = _task_argv("cache", shot="s.yaml", out="c", chunk="1005-1005",
                          overrides=shlex.join(["--res", "32x18", "--spp", "2", "-D", evil, "--leaves", "7"]))
    assert argv == ["cache", os.path.abspath("s.yaml"), "--frames=1005", f"--out={os.path.abspath('c')}",
                    "--leaves=7", f"-D{evil}", "-Drender.resolution=[32, 18]", "-Drender.spp=2"]
    assert _task_argv("stitch", cache_dir="c") == ["cache", "--stitch", os.path.abspath("c")]
    assert _task_argv("preview", render_dir="r", out="p") == ["preview", os.path.abspath("r"),
                                                                  "-o", os.path.abspath("p")]
    with pytest.raises(InputError, match="--chunk is required"):
        _task_argv("render", shot="s.yaml", out="r")


def test_schema_rejects_shell_in_shot_name(tmp_path, capsys):
    marker = tmp_path / "pwned"
    shot = tmp_path / "shot.yaml"
    shot.write_text(TINY_SHOT)
    rc = main(["farm", "openjd", str(shot), "-D", f"name=x; touch {marker}", "-o", str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert rc == 2 and "name" in err and "-D" in err, err     # located: the -D override, the key
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "b").exists() and not marker.exists()


@pytest.mark.parametrize("extra", [["-D", "outputs.exr.path=r/{{Param.ShotFile}}.####.exr"],
                                   ["--output-dir", "out/{{Task.Param.Frame}}"]])
def test_format_strings_rejected(tmp_path, capsys, extra):
    shot = tmp_path / "shot.yaml"
    shot.write_text(TINY_SHOT)
    rc = main(["farm", "openjd", str(shot), "-o", str(tmp_path / "b"), *extra])
    err = capsys.readouterr().err
    assert rc == 2 and "{{" in err and "format string" in err, err
    assert not (tmp_path / "b").exists()


def test_run_local_order_chunks_and_quoting(tmp_path):
    """The real `openjd run`, a stand-in leafpipe: argv as OpenJD hands it to each task."""
    marker = tmp_path / "PWNED"
    shot_dir = tmp_path / f"shots with space; touch {marker}"
    bundle, shot = _bundle(tmp_path, shot_dir, "--res", "32x18", "--spp", "1",
                           "-D", EVIL_D.format(marker=marker), frames="1001:1005,1010", chunk=2)
    exe, calls = _fake_leafpipe(tmp_path)
    r = subprocess.run([str(RUN_LOCAL), str(bundle), "-p", f"LeafpipeExe={exe}"], env=_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    runs = [json.loads(line) for line in calls.read_text().splitlines()]
    stages = [a[2] for a in runs]
    assert stages == ["cache"] * 4 + ["stitch"] + ["render"] * 4 + ["preview"]
    want = [[1001, 1002], [1003, 1004], [1005], [1010]]
    for stage in ("cache", "render"):
        got = [openjd.parse_openjd_range(_opt(a, "chunk")) for a in runs if a[2] == stage]
        assert got == want == job.plan(parse_frame_spec("1001:1005,1010"), 2)
        for a in (a for a in runs if a[2] == stage):
            assert _opt(a, "shot") == str(shot.absolute())          # spaces and ';' in one element
            argv = _task_argv(stage, shot=_opt(a, "shot"), out=_opt(a, "out"), chunk=_opt(a, "chunk"),
                                  overrides=_opt(a, "overrides"))
            d = "-D" + EVIL_D.format(marker=marker)
            assert argv[-3:] == ({"render": ["--res=32x18", "--spp=1", d],
                                  "cache": [d, "-Drender.resolution=[32, 18]", "-Drender.spp=1"]}[stage])
    assert not marker.exists()


def test_run_local_fails_when_a_task_fails(tmp_path):
    bundle, _ = _bundle(tmp_path, tmp_path / "shots", frames="1001:1002")
    r = subprocess.run([str(RUN_LOCAL), str(bundle), "-p", "LeafpipeExe=/bin/false"], env=_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "step Cache failed" in r.stderr


def test_run_logged_tees_and_keeps_status(tmp_path):
    marker = tmp_path / "pwned"
    log = tmp_path / "logs" / "Render.1001-1002.log"
    code = "import json, sys; print(json.dumps(sys.argv[1:])); sys.exit(2)"
    evil = f"x; touch {marker}"
    assert tasks.run_logged([sys.executable, "-c", code, evil], log) == 2
    lines = log.read_text().splitlines()
    assert json.loads(lines[1]) == [evil] and not marker.exists()
    assert json.loads(lines[-1])["status"] == 2
    assert tasks.run_logged([sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)"],
                           log) == 1


def test_bad_bundle_is_input_error(tmp_path, capsys):
    assert main(["farm", "steps", str(tmp_path)]) == 2
    assert "no job template" in capsys.readouterr().err


# ----------------------------------------------------------------------------- end to end
@pytest.mark.slow
def test_bundle_end_to_end(tmp_path):
    """A tiny bundle for PART of a shot (frames 1001-1003 of 1001:1012) with farm_scripts/run_local.sh
    and the real stages: every step completes (Stitch stitches the job's range), and the EXRs are
    bit for bit those of a direct `leafpipe render` of the same frames."""
    from pxr import Usd

    from leafpipe.render.outputs.exr import read_exr

    tiny = ["--res", "32x18", "--spp", "1", "--leaves", "60", "-D", "render.aov_spp=1",
            "-D", "render.motion_blur.samples=1"]
    bundle, shot = _bundle(tmp_path, tmp_path / "shots", *tiny, chunk=2, frames="1001-1003")
    r = subprocess.run([str(RUN_LOCAL), str(bundle)], env=_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-3000:]
    direct = tmp_path / "direct"
    assert main(["render", str(shot), "--frames", "1001:1003", "--out", str(direct), *tiny]) == 0
    values = openjd.read_values(bundle)
    out, render_dir, cache_dir = (Path(values[k]) for k in ("OutputDir", "RenderDir", "CacheDir"))
    # EXRs: one per frame, readable, 32x18
    exrs = sorted(render_dir.rglob("*.exr"))
    assert [p.name for p in exrs] == ["tiny.1001.exr", "tiny.1002.exr", "tiny.1003.exr"], exrs
    for p in exrs:
        farm_px, _ = read_exr(p)
        direct_px, _ = read_exr(direct / p.name)
        assert sorted(farm_px) == sorted(direct_px) and farm_px["R"].shape == (18, 32)
        for c in farm_px:
            assert np.array_equal(farm_px[c], direct_px[c]), (p.name, c)
    # USD: two clip layers (chunks 1001:1002, 1003) and a root that opens with frames 1001..1003
    clips = sorted((cache_dir / "clips").glob("tiny.leaves.*.usd*"))
    assert [c.name.split(".")[2] for c in clips] == ["1001-1002", "1003-1003"]
    (root,) = [p for p in cache_dir.iterdir() if p.name in ("tiny.usdc", "tiny.usda")]
    stage = Usd.Stage.Open(str(root))
    assert stage and (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1001, 1003)
    positions = stage.GetPrimAtPath("/World/Leaves").GetAttribute("positions")
    assert positions.GetTimeSamples() == [1001.0, 1002.0, 1003.0]
    assert len(positions.Get(1002)) == 60
    # contact sheet and logs with the stages' JSON lines
    assert (out / "preview" / "contact_sheet.png").stat().st_size > 0
    logs = {p.name for p in (out / "logs").glob("*.log")}
    assert {"Cache.1001-1002.log", "Cache.1003-1003.log", "Stitch.log", "Render.1001-1002.log",
            "Render.1003-1003.log", "Preview.log"} <= logs
    render_log = (out / "logs" / "Render.1001-1002.log").read_text().splitlines()
    assert json.loads(render_log[-1]) == {**json.loads(render_log[-1]), "event": "farm_task_end", "status": 0}


def test_run_local_runs_what_its_dependencies_allow_and_passes_status_through(tmp_path):
    """Stitch fails with bad input (2): Render and Preview still run (they do not depend on it), and
    run_local.sh exits 2, the failed task's own status (not openjd's 1)."""
    exe, calls = tmp_path / "fake_leafpipe", tmp_path / "calls.jsonl"
    exe.write_text(f"#!{sys.executable}\nimport json, sys\n"
                   f"open({str(calls)!r}, 'a').write(json.dumps(sys.argv[1:]) + '\\n')\n"
                   "if sys.argv[3] == 'stitch':\n"
                   "    print(json.dumps({'event': 'farm_task_end', 'status': 2}))\n"
                   "    sys.exit(2)\n")
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    bundle, _ = _bundle(tmp_path, tmp_path / "shots", "--leafpipe-exe", str(exe), chunk=6)
    r = subprocess.run([str(RUN_LOCAL), str(bundle)], env=_env(), capture_output=True, text=True, timeout=600)
    assert r.returncode == 2, r.stdout[-3000:] + r.stderr[-3000:]
    stages = [json.loads(line)[2] for line in calls.read_text().splitlines()]
    assert stages == ["cache", "cache", "stitch", "render", "render", "preview"], stages
    assert "step Stitch failed (status 2)" in r.stderr
