"""Progress a person can read (:mod:`leafpipe.progress`): stage messages from the start of a long
command, a frame line with an ETA, stderr only, ``--quiet``.

The ETA is checked against its closed form with a fake clock: the first frame takes ``a`` seconds
(it compiles the kernels), every later one ``b``; after ``k`` of ``n`` frames the ETA is ``a (n - 1)``
for ``k = 1`` and ``b (n - k)`` from ``k = 2`` on.
"""

from __future__ import annotations

import io
import re

import pytest

from conftest import MINIMAL_SHOT, leafpipe
from leafpipe import progress


class FakeClock:
    """Seconds that move only when told."""

    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def _run_loop(reporter, clock, n: int, a: float, b: float, stage_s: float = 7.0) -> None:
    """One stage of ``stage_s`` seconds, then ``n`` frames (1001...) of ``a`` then ``b`` seconds each."""
    with progress.reporting(reporter):
        with progress.stage("pre-roll seek", "480 wind steps"):
            clock.t += stage_s
        progress.frames_started("render", n)
        for k in range(n):
            progress.frame_started(1001 + k)
            clock.t += a if k == 0 else b
            progress.frame_done(1001 + k, f"out/s.{1001 + k}.exr")
        progress.frames_ended()


@pytest.mark.parametrize("n,a,b", [(10, 30.0, 4.0), (72, 95.0, 3.5), (3, 2.0, 2.0)])
def test_eta_is_the_closed_form(n, a, b):
    """``eta_seconds`` after each frame of a loop whose first frame takes a and the others b."""
    t0 = 50.0
    first = t0 + a
    for k in range(1, n + 1):
        now = t0 + a + (k - 1) * b
        want = a * (n - 1) if k == 1 else b * (n - k)
        assert progress.eta_seconds(n, k, t0, first, now) == pytest.approx(want, rel=1e-12, abs=1e-9)


def test_clock_text():
    assert [progress.clock_text(s) for s in (0, 59.9, 61, 3599, 3600, 7384)] == \
        ["0:00", "0:59", "1:01", "59:59", "1:00:00", "2:03:04"]
    assert progress.clock_text(float("nan")) == "--:--"


def test_log_lines_one_a_frame_with_the_eta():
    """Not a terminal (a farm log): the stage's start and end, then one line a frame with its
    time and the ETA of the closed form, each stamped with the time since the command started."""
    clock, out = FakeClock(), io.StringIO()
    n, a, b = 5, 40.0, 6.0
    _run_loop(progress.Reporter(out, tty=False, clock=clock), clock, n, a, b)
    lines = out.getvalue().splitlines()
    assert lines[0] == "leafpipe: [0:00] pre-roll seek: 480 wind steps ..."
    assert lines[1] == "leafpipe: [0:07] pre-roll seek done in 7.0 s"
    assert lines[2] == f"leafpipe: [0:07] render: {n} frame(s)"
    assert lines.pop(3) == "leafpipe: [0:07] render frame 1001 started (the first compiles the kernels)"
    frames = lines[3:3 + n]
    for k, line in enumerate(frames, start=1):
        took = a if k == 1 else b
        eta = a * (n - 1) if k == 1 else b * (n - k)
        when = 7 + a + (k - 1) * b
        assert line == (f"leafpipe: [{progress.clock_text(when)}] render frame {1000 + k} done ({k}/{n}, "
                        f"{took:.1f} s, ETA {progress.clock_text(eta)}): out/s.{1000 + k}.exr"), line
    spent = a + (n - 1) * b
    assert lines[3 + n] == (f"leafpipe: [{progress.clock_text(7 + spent)}] render: {n} frame(s) in "
                            f"{progress.clock_text(spent)} ({spent / n:.1f} s a frame)")
    assert len(lines) == 4 + n and "\r" not in out.getvalue()


def test_terminal_line_is_rewritten_in_place():
    """A terminal: the stage's line gets its time appended, the frames are one line rewritten
    (carriage return, erase) with a bar and the ETA, finished by a newline and the summary."""
    clock, out = FakeClock(), io.StringIO()
    n, a, b = 4, 20.0, 5.0
    _run_loop(progress.Reporter(out, tty=True, clock=clock, bar_width=8), clock, n, a, b)
    text = out.getvalue()
    rows = text.split("\n")
    assert rows[0] == "\r\x1b[2Kleafpipe: [0:00] pre-roll seek: 480 wind steps ... done in 7.0 s"
    assert rows[1] == "leafpipe: [0:07] render: 4 frame(s)"
    updates = rows[2].split("\r\x1b[2K")[1:]            # the frame line, every version of it
    assert len(updates) == 2 * n                         # as each frame starts and as it ends
    assert updates[0] == "leafpipe: [0:07] render [--------] 0/4 (0 %), frame 1001, ETA --:--"
    assert updates[1] == "leafpipe: [0:27] render [##------] 1/4 (25 %), ETA 1:00"       # a (n - 1)
    assert updates[3] == "leafpipe: [0:32] render [####----] 2/4 (50 %), ETA 0:10"       # b (n - 2)
    assert updates[-1] == "leafpipe: [0:42] render [########] 4/4 (100 %), ETA 0:00"
    assert rows[3] == "leafpipe: [0:42] render: 4 frame(s) in 0:35 (8.8 s a frame)" and rows[4] == ""


def test_a_failed_stage_says_so_and_skipped_frames_leave_the_total():
    clock, out = FakeClock(), io.StringIO()
    with progress.reporting(progress.Reporter(out, tty=False, clock=clock)):
        with pytest.raises(ValueError), progress.stage("scene and BVH build"):
            clock.t += 2.5
            raise ValueError("bad mesh")
        progress.frames_started("cache", 10)
        progress.frames_skipped(4)
        progress.frame_started(1)
        clock.t += 3.0
        progress.frame_done(1)
    lines = out.getvalue().splitlines()
    assert lines[1] == "leafpipe: [0:02] scene and BVH build failed after 2.5 s"
    assert lines[4] == "leafpipe: [0:05] cache frame 1 done (1/6, 3.0 s, ETA 0:15)"


def test_no_sink_no_output_and_muted(capsys):
    """Without a sink the events go nowhere; ``muted`` silences an installed one."""
    progress.frames_started("render", 2)
    with progress.stage("loading assets"):
        pass
    out = io.StringIO()
    with progress.reporting(progress.Reporter(out, tty=False)), progress.muted():
        progress.frames_started("render", 2)
        progress.frame_done(1)
    assert out.getvalue() == "" and capsys.readouterr() == ("", "")


def test_render_reports_its_stages_and_frames_on_stderr(shot_file, tmp_path):
    """``leafpipe render`` (stderr not a terminal): the stages from the start (assets, the pre-roll
    seek, the scene and BVH build), then one line a frame with an ETA, nothing of it on stdout;
    ``--quiet``: only the closing line."""
    shot = shot_file(MINIMAL_SHOT + "simulation: {preroll_s: 3}\n")
    args = ["render", str(shot), "--res", "32x18", "--spp", "1", "--frames", "1:3", "--out", str(tmp_path / "r")]
    rc, out, err = leafpipe(*args)
    assert rc == 0 and out == "", (out, err)
    stamp = r"leafpipe: \[\d+:\d\d\] "
    want = [rf"{stamp}loading assets: the motion dataset \.\.\.", rf"{stamp}loading assets done in \d+\.\d s",
            rf"{stamp}leaf streams: 50 leaves \(.*\) \.\.\.", rf"{stamp}leaf streams done in \d+\.\d s",
            rf"{stamp}pre-roll seek: 72 wind steps \(3\.0 s of simulation\) \.\.\.", rf"{stamp}pre-roll seek done in",
            rf"{stamp}scene and BVH build: 50 leaves, .* 32x18 at 1 spp \.\.\.", rf"{stamp}scene and BVH build done",
            rf"{stamp}render: 3 frame\(s\)", rf"{stamp}render frame 1 started"]
    lines = err.splitlines()
    for pattern, line in zip(want, lines, strict=False):
        assert re.match(pattern, line), (pattern, err)
    frames = [ln for ln in lines if " render frame " in ln and " done (" in ln]
    pattern = rf"{stamp}render frame (\d+) done \((\d)/3, \d+\.\d s, ETA \d+:\d\d\): .*(tiny\.\d+\.exr)$"
    want = [(f"{k}", f"{k}", f"tiny.000{k}.exr") for k in (1, 2, 3)]
    assert [re.match(pattern, ln).groups() for ln in frames] == want, err
    assert lines[-1].startswith("wrote 3 frame(s)")
    rc, out, err = leafpipe(*args, "--force", "--quiet")
    assert rc == 0 and err.splitlines() == [f"wrote 3 frame(s) to {tmp_path / 'r'}/tiny.####.exr"], err


def test_terminal_nested_stages_keep_their_lines():
    """A stage inside a stage on a terminal: the outer line is kept (not overwritten), the inner one
    finishes in place, the outer one's end is a line of its own."""
    clock, out = FakeClock(), io.StringIO()
    with progress.reporting(progress.Reporter(out, tty=True, clock=clock)):
        with progress.stage("leaf streams", "50 leaves"):
            clock.t += 1.0
            with progress.stage("loading assets"):
                clock.t += 2.0
            clock.t += 3.0
    assert out.getvalue().split("\n") == [
        "\r\x1b[2Kleafpipe: [0:00] leaf streams: 50 leaves ...",
        "\r\x1b[2Kleafpipe: [0:01] loading assets ... done in 2.0 s",
        "leafpipe: [0:06] leaf streams done in 6.0 s", ""]


@pytest.mark.parametrize("command", ["simulate", "cache"])
def test_simulate_and_cache_report_a_line_a_frame(shot_file, tmp_path, command):
    """``simulate`` and ``cache`` report their stages and one line a frame with an ETA, on stderr
    (``cache`` keeps its JSON events on stdout)."""
    shot = shot_file(MINIMAL_SHOT)
    out = ["-o", str(tmp_path / "s.npz")] if command == "simulate" else ["--out", str(tmp_path / "c")]
    rc, stdout, err = leafpipe(command, str(shot), "--frames", "2:4", *out)
    assert rc == 0, err
    stamp = r"leafpipe: \[\d+:\d\d\] "
    assert re.search(rf"^{stamp}leaf streams: 50 leaves", err, re.M), err
    done = re.findall(rf"^{stamp}{command} frame (\d) done \((\d)/3, \d+\.\d s, ETA \d+:\d\d\)$", err, re.M)
    assert done == [("2", "1"), ("3", "2"), ("4", "3")], err
    assert "leafpipe: [" not in stdout
