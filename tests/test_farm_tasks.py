"""Tasks that survive the farm: resumable after SIGKILL, idempotent, chunking-independent, clear exits.

Everything runs the real leafpipe (subprocesses where a process boundary matters: kills, exit
status, farm tasks) on a tiny shot with motion blur on (shutter 180, 3 sub-frames), so sub-frame
states, the first frame's shutter opening before the shot start included, are exercised.
Pixels and USD samples are compared bit for bit (np.array_equal), no tolerances.
"""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from leafpipe.atomic import temp_tag

from leafpipe.cli import main
from leafpipe.render.outputs.exr import read_exr
from leafpipe.render.frame import STAGES

SHOT = """\
version: 1
name: tiny
seed: 3
frames: {start: 1, end: 6, fps: 24}
leaves:
  count: 60
emitters:
  - {name: tree, center: [0, 3, 0], radii: [1, 0.5, 1]}
camera:
  position: [0.0, 1.7, 9.5]
  target: [0.0, 2.6, -2.5]
  keyframes:
    - {frame: 1, position: [0.0, 1.7, 9.5], target: [0.0, 2.6, -2.5]}
    - {frame: 30, position: [2.0, 2.2, 8.0], target: [0.0, 2.4, -2.5]}
set:
  - {name: rock, file: rock.obj, translate: [0.8, 0.0, 1.0], scale: 0.6}
render:
  motion_blur: {shutter_deg: 180, samples: 3}
"""
# A box: the OBJ set piece of the shot (a keyframed camera and an OBJ set piece once gave a 1-ulp
# rerun difference, from Mitsuba's threads adding film samples in a varying order).
ROCK_OBJ = "\n".join(["v 0 0 0", "v 1 0 0", "v 1 1 0", "v 0 1 0", "v 0 0 1", "v 1 0 1", "v 1 1 1", "v 0 1 1",
                       "f 1 2 3 4", "f 5 8 7 6", "f 1 5 6 2", "f 2 6 7 3", "f 3 7 8 4", "f 4 8 5 1"]) + "\n"
TINY = ["--res", "48x27", "--spp", "3", "--leaves", "60", "-D", "render.aov_spp=1"]
FRAMES = range(1, 7)


def _leafpipe(*argv: str) -> list[str]:
    return [sys.executable, "-m", "leafpipe", *argv]


def _run(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(_leafpipe(*argv), capture_output=True, text=True, timeout=timeout)


def _render_argv(shot: Path, out: Path, frames: str, *extra: str) -> list[str]:
    return ["render", str(shot), "--frames", frames, "--out", str(out), *TINY, *extra]


def _exrs(d: Path) -> dict[int, Path]:
    return {int(p.name.split(".")[1]): p for p in sorted(d.glob("tiny.*.exr"))}


def _config_hash(shot: Path) -> str:
    from leafpipe.config import load_shot

    # the same overrides the CLI builds from TINY (the --res/--spp/--leaves flags come after -D)
    return load_shot(shot, ["render.aov_spp=1", "leaves.count=60", "render.resolution=[48, 27]",
                            "render.spp=3"]).config_hash()


def _assert_same_pixels(a: Path, b: Path) -> None:
    ca, _ = read_exr(a)
    cb, _ = read_exr(b)
    assert sorted(ca) == sorted(cb)
    for name in ca:
        assert ca[name].dtype == cb[name].dtype and np.array_equal(ca[name], cb[name]), (a, b, name)


@pytest.fixture(scope="module")
def shot(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("shot") / "shot.yaml"
    p.write_text(SHOT)
    (p.parent / "rock.obj").write_text(ROCK_OBJ)
    return p


@pytest.fixture(scope="module")
def reference(shot, tmp_path_factory) -> Path:
    """A clean, uninterrupted render of frames 1:6 in one process."""
    out = tmp_path_factory.mktemp("ref")
    r = _run(*_render_argv(shot, out, "1:6"))
    assert r.returncode == 0, r.stderr
    assert sorted(_exrs(out)) == list(FRAMES)
    return out


# ----------------------------------------------------------------------------- 1. resumable
def _kill_when(proc: subprocess.Popen, ready, extra_s: float, deadline_s: float = 60) -> None:
    """Poll until ``ready()``, wait ``extra_s`` more, then SIGKILL ``proc`` (if still running)."""
    t_end = time.monotonic() + deadline_s
    while not ready() and proc.poll() is None and time.monotonic() < t_end:
        time.sleep(0.002)
    time.sleep(extra_s)
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)


@pytest.mark.slow
def test_killed_render_leaves_no_partial_frame_and_resumes_bit_identical(shot, reference, tmp_path):
    out = tmp_path / "work"
    out.mkdir()
    want_hash = _config_hash(shot)
    argv = _leafpipe(*_render_argv(shot, out, "1:6"))
    killed = []
    # Kill at four moments: as soon as the first frame lands; a few ms after the next one lands
    # (inside the following frame's work); at a pseudo-random delay after another one; and at a
    # fixed delay into a run (most likely still starting up). The first three poll the directory.
    jitter = random.Random(7).uniform(0.0, 0.08)
    plans = [(lambda n0: len(_exrs(out)) >= 1, 0.0),
             (lambda n0: len(_exrs(out)) >= n0 + 1, 0.03),
             (lambda n0: len(_exrs(out)) >= n0 + 1, jitter),
             (lambda n0: True, 0.8)]
    for i, (ready, extra) in enumerate(plans):
        n0 = len(_exrs(out))
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        _kill_when(proc, lambda ready=ready, n0=n0: ready(n0), extra)
        killed.append((proc.pid, proc.returncode))
        # Every final path is whole: it reads back completely, with this shot's config hash.
        for f, p in _exrs(out).items():
            ch, hd = read_exr(p)
            assert hd["leafpipe/configHash"] == want_hash and hd["leafpipe/frame"] == f, (i, p)
            assert ch["R"].shape == (27, 48) and len(ch) > 4
    assert any(rc == -signal.SIGKILL for _, rc in killed) and len(_exrs(out)) < 6  # work was cut short
    # Leftovers a killed writer can leave: a temp file of a dead PID (planted, as a SIGKILL rarely
    # lands inside the write itself), and a truncated file at a final path (e.g. a broken copy).
    dead = _dead_pid()
    host = temp_tag().rsplit("-", 1)[0]
    (out / f".tiny.0002.tmp-{host}-{dead}.exr").write_bytes(b"\x76\x2f\x31\x01partial")
    other_host = out / f".tiny.0003.tmp-otherworker-{dead}.exr"   # a live writer elsewhere on a shared disk
    other_host.write_bytes(b"in progress")
    complete = _exrs(reference)[6].read_bytes()
    (out / "tiny.0006.exr").write_bytes(complete[: len(complete) // 2])

    r = _run(*_render_argv(shot, out, "1:6"))
    assert r.returncode == 0, r.stderr
    assert sorted(_exrs(out)) == list(FRAMES)
    for f in FRAMES:
        _assert_same_pixels(_exrs(out)[f], _exrs(reference)[f])
    leftovers = [p.name for p in out.iterdir() if ".tmp-" in p.name]
    assert not any(p.endswith(tuple(f".tmp-{host}-{pid}.exr" for pid in [dead, *(k for k, _ in killed)])) for p in leftovers), leftovers
    assert other_host.exists()       # never judged by a PID of this machine


@pytest.mark.slow
def test_killed_cache_task_resumes_to_the_same_samples(tmp_path, capsys, llvm):
    """A farm Cache task (30 frames, 3000 leaves) SIGKILLed at three moments (start-up, simulating,
    writing), then retried: no partial layer at a final path, and every frame's samples through
    the root equal a clean one-go cache."""
    shot = tmp_path / "long.yaml"
    shot.write_text(LONG_SHOT)
    (tmp_path / "rock.obj").write_text(ROCK_OBJ)
    assert main(["cache", str(shot), "--out", str(tmp_path / "once"), "--leaves", "3000"]) == 0
    want = _samples_through(tmp_path / "once" / "tiny.usdc", range(1, 31))
    out = tmp_path / "work"
    task = _leafpipe("farm", "task", "cache", f"--shot={shot}", f"--out={out}", "--chunk=1-30",
                     "--overrides=--leaves 3000")
    killed = []
    for delay in (1.0, 1.8, 2.6):
        proc = subprocess.Popen(task, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        _kill_when(proc, lambda: True, delay)
        killed.append(proc.returncode)
        for p in (out / "clips").glob("tiny.leaves.*.usdc") if (out / "clips").is_dir() else []:
            from pxr import Sdf

            assert Sdf.Layer.OpenAsAnonymous(str(p)) is not None, p      # a final path is whole
    assert -signal.SIGKILL in killed, killed
    r = subprocess.run(task, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-2000:]
    assert main(["cache", "--stitch", str(out)]) == 0
    assert not [p.name for p in (out / "clips").iterdir() if ".tmp-" in p.name]
    _same(_samples_through(out / "tiny.usdc", range(1, 31)), want)
    capsys.readouterr()


@pytest.mark.slow
def test_ctrl_c_exits_130_and_leaves_nothing(shot, tmp_path):
    """SIGINT (Ctrl-C) mid-render: exit 130, one 'interrupted' line, no temporary file left."""
    out = tmp_path / "r"
    proc = subprocess.Popen(_leafpipe("render", str(shot), "--out", str(out), "--res", "160x90", "--spp", "2"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(out.glob(".*tmp*")) and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "leafpipe: interrupted"
    assert not [p.name for p in out.iterdir() if ".tmp-" in p.name]


def _dead_pid() -> int:
    """The PID of a process that has exited (and been reaped)."""
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


# ----------------------------------------------------------------------------- 2. idempotent
@pytest.mark.slow
def test_rerun_renders_nothing_force_redoes_changed_shot_invalidates(shot, tmp_path, capsys, llvm):
    out = tmp_path / "r"
    argv = _render_argv(shot, out, "2:3")
    assert main(argv) == 0
    capsys.readouterr()
    stamps = {f: p.stat().st_mtime_ns for f, p in _exrs(out).items()}
    assert sorted(stamps) == [2, 3]
    assert main(argv) == 0
    assert "wrote 0 frame(s)" in (err := capsys.readouterr().err) and "kept 2 complete frame(s)" in err, err
    assert {f: p.stat().st_mtime_ns for f, p in _exrs(out).items()} == stamps
    assert main([*argv, "--force"]) == 0
    assert "kept" not in capsys.readouterr().err
    forced = {f: p.stat().st_mtime_ns for f, p in _exrs(out).items()}
    assert all(forced[f] != stamps[f] for f in stamps)
    assert main([*argv, "-D", "seed=11"]) == 0
    assert "kept" not in capsys.readouterr().err
    assert all(p.stat().st_mtime_ns != forced[f] for f, p in _exrs(out).items())
    assert read_exr(_exrs(out)[2])[1]["leafpipe/seed"] == "11"


def test_cache_rerun_skips_force_rewrites_changed_shot_invalidates(shot, tmp_path, capsys, llvm):
    out = tmp_path / "c"
    clip = out / "clips" / "tiny.leaves.0001-0003.usdc"
    argv = ["cache", str(shot), "--frames", "1:3", "--out", str(out), "--leaves", "60"]
    assert main(argv) == 0
    capsys.readouterr()
    stamp = clip.stat().st_mtime_ns
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[0])["skipped"] == "complete"
    assert clip.stat().st_mtime_ns == stamp
    assert main([*argv, "--force"]) == 0
    assert "skipped" not in capsys.readouterr().out and clip.stat().st_mtime_ns != stamp
    stamp = clip.stat().st_mtime_ns
    assert main([*argv, "-D", "seed=11"]) == 0
    assert "skipped" not in capsys.readouterr().out and clip.stat().st_mtime_ns != stamp


# ----------------------------------------------------------------------------- 3. deterministic
@pytest.mark.slow
def test_render_chunking_does_not_change_pixels(shot, reference, tmp_path, capsys, llvm):
    """Chunks of 1 (in this process), of 3 (each its own process) and a rerun of the whole range
    give the reference's pixels bit for bit, with a keyframed camera and an OBJ set piece."""
    singles, thirds, rerun = tmp_path / "singles", tmp_path / "thirds", tmp_path / "rerun"
    r = _run(*_render_argv(shot, rerun, "1:6"))
    assert r.returncode == 0, r.stderr
    for f in FRAMES:                                  # one frame per call (this process)
        assert main(_render_argv(shot, singles, f"{f}")) == 0
    for spec in ("1:3", "4:6"):                       # two chunks, each its own process
        r = _run(*_render_argv(shot, thirds, spec))
        assert r.returncode == 0, r.stderr
    capsys.readouterr()
    for f in FRAMES:                                  # reference: the whole range in one process
        _assert_same_pixels(_exrs(singles)[f], _exrs(reference)[f])
        _assert_same_pixels(_exrs(thirds)[f], _exrs(reference)[f])
        _assert_same_pixels(_exrs(rerun)[f], _exrs(reference)[f])


@pytest.mark.slow
def test_cache_chunking_does_not_change_samples(shot, tmp_path, capsys, llvm):
    from leafpipe.usd.read import read_sample

    roots = {}
    for name, specs in (("singles", [f"{f}" for f in FRAMES]), ("thirds", ["1:3", "4:6"]), ("whole", [None])):
        out = tmp_path / name
        for spec in specs:
            argv = ["cache", str(shot), "--out", str(out), "--leaves", "60"]
            assert main(argv + (["--frames", spec] if spec else [])) == 0
        if specs != [None]:
            assert main(["cache", "--stitch", str(out)]) == 0
        roots[name] = out / "tiny.usdc"
    capsys.readouterr()
    for f in FRAMES:
        ids_w, s_w = read_sample(roots["whole"], f)
        for name in ("singles", "thirds"):
            ids, s = read_sample(roots[name], f)
            assert np.array_equal(ids, ids_w)
            for field in ("positions", "orientations", "velocities", "angular_velocities"):
                assert np.array_equal(getattr(s, field), getattr(s_w, field)), (name, f, field)


LONG_SHOT = SHOT.replace("frames: {start: 1, end: 6, fps: 24}", "frames: {start: 1, end: 30, fps: 24}")


def _samples_through(root: Path, frames) -> dict:
    from leafpipe.usd.read import read_sample

    out = {}
    for f in frames:
        ids, s = read_sample(root, f)
        out[f] = (ids, s.positions, s.orientations, s.velocities, s.angular_velocities)
    return out


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for f in a:
        for x, y in zip(a[f], b[f], strict=True):
            assert np.array_equal(x, y), f


@pytest.mark.slow
def test_rechunked_cache_into_one_folder_matches_a_one_go_cache(tmp_path, capsys, llvm):
    """Chunks of 24, then 10, then 7 into one folder: every stitch succeeds, no stale root survives
    a re-chunk, and every frame's samples through the root equal those of a one-go cache. A chunk
    replaces the older layers that hold its frames (the current job's layers win)."""
    from leafpipe.usd.clips import clip_path

    shot = tmp_path / "long.yaml"
    shot.write_text(LONG_SHOT)
    (tmp_path / "rock.obj").write_text(ROCK_OBJ)
    base = ["--leaves", "60"]
    assert main(["cache", str(shot), "--out", str(tmp_path / "once"), *base]) == 0
    want = _samples_through(tmp_path / "once" / "tiny.usdc", range(1, 31))
    out = tmp_path / "rechunked"
    for size in (24, 10, 7):
        runs = [(a, min(a + size - 1, 30)) for a in range(1, 31, size)]
        for i, (a, b) in enumerate(runs):
            assert main(["cache", str(shot), "--out", str(out), "--frames", f"{a}-{b}", *base]) == 0
            if i == 0:   # the first chunk of a new chunking removed the root stitched before it
                assert not (out / "tiny.usdc").exists()
        assert main(["cache", "--stitch", str(out)]) == 0
        layers = sorted(p.name for p in (out / "clips").glob("tiny.leaves.*.usdc"))
        assert layers == sorted(clip_path(out, "tiny", a, b).name for a, b in runs), (size, layers)
        _same(_samples_through(out / "tiny.usdc", range(1, 31)), want)
    capsys.readouterr()


@pytest.mark.slow
def test_stale_root_is_refused_and_a_job_part_stitches_its_range(tmp_path, capsys, llvm):
    """A root over a layer rewritten behind leafpipe's back is refused when opened through
    leafpipe (its manifest of layer hashes); --stitch --frames writes a root of exactly those frames."""
    import shutil

    from leafpipe.errors import InputError
    from leafpipe.usd.read import read_sample

    shot = tmp_path / "long.yaml"
    shot.write_text(LONG_SHOT)
    (tmp_path / "rock.obj").write_text(ROCK_OBJ)
    out = tmp_path / "c"
    for spec in ("1-4", "5-8"):
        assert main(["cache", str(shot), "--out", str(out), "--frames", spec, "--leaves", "60"]) == 0
    assert main(["cache", "--stitch", str(out)]) == 2                      # the shot is 1-30: missing
    assert "missing clips for frames 9:30" in capsys.readouterr().err
    assert main(["cache", "--stitch", str(out), "--frames", "1-8"]) == 0
    from pxr import Usd

    stage = Usd.Stage.Open(str(out / "tiny.usdc"))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1, 8)
    read_sample(out / "tiny.usdc", 4)
    stage = None
    # a layer changed behind the root's back (copied over from another cache): refused
    other = tmp_path / "o"
    assert main(["cache", str(shot), "--out", str(other), "--frames", "1-4", "--leaves", "60",
                 "-D", "seed=4"]) == 0
    shutil.copy(other / "clips" / "tiny.leaves.0001-0004.usdc", out / "clips" / "tiny.leaves.0001-0004.usdc")
    with pytest.raises(InputError, match="stale root: its clip layer clips/tiny.leaves.0001-0004.usdc was rewritten"):
        read_sample(out / "tiny.usdc", 4)
    capsys.readouterr()


# ----------------------------------------------------------------------------- 4. exit status, logs
@pytest.mark.slow
def test_exit_status_bad_input_2_runtime_failure_1(shot, tmp_path):
    out = tmp_path / "r"
    r = _run("render", str(shot), "--frames", "1", "--out", str(out), "-D", "render.spp=abc")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert str(shot) in lines[0] and "render.spp" in lines[0] and "expected an integer" in lines[0]
    assert not out.exists()

    blocker = tmp_path / "somefile"
    blocker.write_text("a regular file, not a directory\n")
    for argv in (_render_argv(shot, blocker / "sub", "1"),
                 ["cache", str(shot), "--frames", "1", "--out", str(blocker / "sub"), "--leaves", "60"]):
        r = _run(*argv)
        assert r.returncode == 1, (argv[0], r.stderr)
        assert "Traceback" not in r.stderr, r.stderr
        last = r.stderr.strip().splitlines()[-1]
        assert last.startswith("leafpipe: error: cannot write ") and f"{blocker} is a file" in last, last


@pytest.mark.slow
def test_farm_task_log_has_per_frame_stage_timings(shot, tmp_path):
    out, log = tmp_path / "render", tmp_path / "logs" / "Render.1-2.log"
    task = ["farm", "task", "render", f"--shot={shot}", f"--out={out}", "--chunk=1-2",
            "--overrides=--res 32x18 --spp 1 --leaves 60 -D render.aov_spp=1", f"--log={log}"]
    r = _run(*task)
    assert r.returncode == 0, r.stdout
    lines = [json.loads(s) for s in log.read_text().splitlines() if s.startswith("{")]
    per_frame = [d for d in lines if "frame" in d]
    assert [d["frame"] for d in per_frame] == [1, 2]
    for d in per_frame:
        assert set(STAGES) <= set(d) and all(isinstance(d[k], float) and d[k] >= 0 for k in STAGES)
    assert lines[-1]["event"] == "farm_task_end" and lines[-1]["status"] == 0
    # the retried task (same log, appended) keeps both frames
    assert _run(*task).returncode == 0
    again = [json.loads(s) for s in log.read_text().splitlines() if s.startswith("{")][len(lines):]
    assert {"stage": "render", "skipped_complete_frames": 2} in again
    # bad input through the farm: the task's status is 2 and the log names the bad key
    bad = [a if not a.startswith("--overrides") else "--overrides=-D render.spp=abc" for a in task]
    bad[-1] = f"--log={tmp_path / 'logs' / 'bad.log'}"
    r = _run(*bad)
    assert r.returncode == 2 and "render.spp" in (tmp_path / "logs" / "bad.log").read_text()


@pytest.mark.slow
def test_sigterm_unwinds_cleanly(tmp_path):
    """SIGTERM (a farm cancelling a task) unwinds like Ctrl-C: exit 143, no temporary files left."""
    shot = tmp_path / "s.yaml"
    shot.write_text(SHOT.replace("end: 6", "end: 40"))
    (shot.parent / "rock.obj").write_text(ROCK_OBJ)
    out = tmp_path / "r"
    proc = subprocess.Popen([sys.executable, "-m", "leafpipe", "render", str(shot), "--out", str(out),
                             "--res", "160x90", "--spp", "2", "--leaves", "200"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(out.glob(".*tmp*")) and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1].startswith("leafpipe: terminated (SIGTERM)")
    assert not [p.name for p in out.iterdir() if ".tmp-" in p.name]
    for p in out.glob("*.exr"):
        read_exr(p)                                   # every final path is whole


@pytest.mark.slow
def test_default_shot_reruns_bit_identical(tmp_path):
    """Frame 1040 of the default shot as `make render` makes it, rendered twice in two processes:
    bit-identical. (Before the render took one sample per pixel per Mitsuba call with a box filter,
    2 of 2 reruns here differed by 1 half-float ulp in 3 pixels: Mitsuba's threads add a pixel's
    film samples in an order that varies from run to run.)"""
    from conftest import SCENES

    outs = [tmp_path / f"r{k}" for k in (1, 2)]
    procs = [subprocess.Popen(_leafpipe("render", str(SCENES / "default.yaml"), "--frames", "1040",
                                        "--out", str(o)), stderr=subprocess.PIPE, text=True) for o in outs]
    for p in procs:
        assert p.wait(timeout=300) == 0, p.stderr.read()
    _assert_same_pixels(outs[0] / "garden.1040.exr", outs[1] / "garden.1040.exr")
