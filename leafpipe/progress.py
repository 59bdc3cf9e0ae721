"""Progress a person can read: what a long command is doing, and when it will be done.

Stage modules report through the plain functions here (:func:`stage`, :func:`frames_started`,
:func:`frame_started`, :func:`frame_done`, :func:`frames_skipped`, :func:`frames_ended`); each builds
one small event and hands it to the sinks installed with :func:`reporting`. Without a sink (a
library call, a test, ``--quiet``) nothing is printed and nothing is measured, so a stage module
needs nothing but this module (the standard library only) to run alone.

The command line installs a :class:`Reporter` on stderr for ``render``, ``flipbook``,
``simulate`` and ``cache``. Every line it writes starts ``leafpipe: [M:SS]`` (the time since the
command started), so a farm log reads as a timeline::

    leafpipe: [0:01] loading assets: 3 tree meshes, the motion dataset ...
    leafpipe: [0:02] loading assets done in 1.1 s
    leafpipe: [0:02] pre-roll seek: 2400 wind steps (20.0 s of simulation) ...
    leafpipe: [0:10] render frame 1001 done (1/72, 4.1 s, ETA 4:47): renders/garden/garden.1001.exr

On a terminal a stage's line gets its ``done in`` appended in place, and the frames are one line
with a bar and the ETA, rewritten as each frame starts and ends. The ETA (:func:`eta_seconds`)
leaves the first frame out once a second one is done: it compiles the kernels, so it is the
slowest and would skew the mean.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TextIO


# ----------------------------------------------------------------------------- events
@dataclass(frozen=True)
class StageStarted:
    name: str
    detail: str = ""


@dataclass(frozen=True)
class StageEnded:
    name: str
    failed: bool = False


@dataclass(frozen=True)
class FramesStarted:
    what: str          # the verb of the loop: render, simulate, cache, movie
    total: int


@dataclass(frozen=True)
class FrameStarted:
    frame: int


@dataclass(frozen=True)
class FrameDone:
    frame: int
    path: str = ""


@dataclass(frozen=True)
class FramesSkipped:
    count: int         # frames of the loop's total that need no work after all (complete chunks)


@dataclass(frozen=True)
class FramesEnded:
    pass


Event = StageStarted | StageEnded | FramesStarted | FrameStarted | FrameDone | FramesSkipped | FramesEnded
Sink = Callable[[Event], None]
_sinks: list[Sink] = []


def emit(event: Event) -> None:
    """Hand ``event`` to every installed sink (none: nothing happens)."""
    for sink in tuple(_sinks):
        sink(event)


@contextlib.contextmanager
def reporting(sink: Sink) -> Iterator[Sink]:
    """Install ``sink`` for the block (nested blocks add sinks; each is removed when its block ends)."""
    _sinks.append(sink)
    try:
        yield sink
    finally:
        _sinks.remove(sink)


@contextlib.contextmanager
def muted() -> Iterator[None]:
    """No sink hears the events of the block (a library call that should stay quiet inside a
    reported command)."""
    saved = list(_sinks)
    _sinks.clear()
    try:
        yield
    finally:
        _sinks[:] = saved


# ----------------------------------------------------------------------------- what stages call
@contextlib.contextmanager
def stage(name: str, detail: str = "") -> Iterator[None]:
    """Report the block as one stage of work: its start (``name: detail``) and its end."""
    emit(StageStarted(name, detail))
    failed = True
    try:
        yield
        failed = False
    finally:
        emit(StageEnded(name, failed))


def frames_started(what: str, total: int) -> None:
    emit(FramesStarted(what, int(total)))


def frame_started(frame: int) -> None:
    emit(FrameStarted(int(frame)))


def frame_done(frame: int, path: str = "") -> None:
    emit(FrameDone(int(frame), str(path)))


def frames_skipped(count: int) -> None:
    emit(FramesSkipped(int(count)))


def frames_ended() -> None:
    emit(FramesEnded())


# ----------------------------------------------------------------------------- arithmetic
def eta_seconds(total: int, done: int, started: float, first_done: float, now: float) -> float:
    """Seconds left for ``total - done`` frames, at the pace of the frames done so far.

    ``started``: when the loop began; ``first_done``: when its first frame ended; ``now``: when
    frame ``done`` ended. One frame done: its time for each frame left; more: the mean of the
    frames after the first, ``(now - first_done) / (done - 1)`` for each frame left.
    """
    left = max(int(total) - int(done), 0)
    if done <= 0:
        return float("nan")
    per = (now - started) if done == 1 else (now - first_done) / (done - 1)
    return per * left


def clock_text(seconds: float) -> str:
    """``M:SS`` (``H:MM:SS`` from an hour), whole seconds rounded down; ``--:--`` when unknown."""
    if seconds != seconds or seconds < 0:        # NaN
        return "--:--"
    s = int(seconds)
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


# ----------------------------------------------------------------------------- the stderr sink
@dataclass
class _Loop:
    what: str
    total: int
    started: float
    done: int = 0
    first_done: float = 0.0
    last_done: float = 0.0
    current: int | None = None


class Reporter:
    """The sink the command line installs: stage and frame lines on ``stream`` (stderr).

    Args:
        stream: where the lines go.
        tty: a terminal (stages finish on their own line, frames are one line rewritten in place);
            default: ``stream.isatty()``. Else one line per event, for logs.
        clock: seconds, monotonic (tests pass a fake one).
        bar_width: characters of the terminal's bar.
    """

    def __init__(self, stream: TextIO | None = None, *, tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic, bar_width: int = 20):
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty()) if tty is None and isatty is not None else bool(tty)
        self.clock = clock
        self.t0 = clock()
        self.bar_width = int(bar_width)
        self._stages: list[tuple[str, float]] = []     # the open stages: (name, start)
        self._loop: _Loop | None = None
        self._open = ""          # the terminal's unfinished line ("" when the cursor is at a line start)
        self._open_stage: str | None = None            # the stage whose start is that line

    # -- output
    def _prefix(self, now: float) -> str:
        return f"leafpipe: [{clock_text(now - self.t0)}] "

    def _line(self, text: str) -> None:
        """A finished line (on a terminal, after ending whatever line was open)."""
        if self._open:
            self.stream.write("\n")
        self.stream.write(text + "\n")
        self.stream.flush()
        self._open, self._open_stage = "", None

    def _in_place(self, text: str, after_open: str = "") -> None:
        """The terminal's open line replaced by ``text`` (no newline); ``after_open="\\n"`` keeps the
        open line and starts a new one."""
        self.stream.write((after_open if self._open else "") + "\r\x1b[2K" + text)
        self.stream.flush()
        self._open, self._open_stage = text, None

    # -- events
    def __call__(self, event: Event) -> None:
        now = self.clock()
        if isinstance(event, StageStarted):
            self._stage_started(event, now)
        elif isinstance(event, StageEnded):
            self._stage_ended(event, now)
        elif isinstance(event, FramesStarted):
            self._loop = _Loop(event.what, event.total, now)
            self._line(f"{self._prefix(now)}{event.what}: {event.total} frame(s)")
        elif self._loop is not None:
            self._frame_event(self._loop, event, now)

    def _stage_started(self, event: StageStarted, now: float) -> None:
        text = f"{self._prefix(now)}{event.name}" + (f": {event.detail}" if event.detail else "") + " ..."
        self._stages.append((event.name, now))
        if self.tty:
            self._in_place(text, after_open="\n")
            self._open_stage = event.name
        else:
            self._line(text)

    def _stage_ended(self, event: StageEnded, now: float) -> None:
        i = max((k for k, (name, _) in enumerate(self._stages) if name == event.name), default=None)
        started = now if i is None else self._stages.pop(i)[1]
        took = f"{'failed after' if event.failed else 'done in'} {now - started:.1f} s"
        if self.tty and self._open and self._open_stage == event.name:
            self.stream.write(f" {took}\n")         # the stage's own line, still open: finish it
            self.stream.flush()
            self._open, self._open_stage = "", None
        else:
            self._line(f"{self._prefix(now)}{event.name} {took}")

    def _frame_event(self, loop: _Loop, event: Event, now: float) -> None:
        if isinstance(event, FramesSkipped):
            loop.total = max(loop.total - event.count, loop.done)
        elif isinstance(event, FrameStarted):
            loop.current = event.frame
            if self.tty:
                self._in_place(self._bar(loop, now))
            elif loop.done == 0:                 # a log: the first frame (it compiles the kernels) is long
                self._line(f"{self._prefix(now)}{loop.what} frame {event.frame} started "
                           "(the first compiles the kernels)")
        elif isinstance(event, FrameDone):
            loop.done += 1
            loop.first_done = now if loop.done == 1 else loop.first_done
            took, loop.last_done = now - (loop.last_done if loop.done > 1 else loop.started), now
            loop.current = None
            if self.tty:
                self._in_place(self._bar(loop, now))
            else:
                eta = eta_seconds(loop.total, loop.done, loop.started, loop.first_done, now)
                where = f": {event.path}" if event.path else ""
                self._line(f"{self._prefix(now)}{loop.what} frame {event.frame} done ({loop.done}/{loop.total}, "
                           f"{took:.1f} s, ETA {clock_text(eta)}){where}")
        elif isinstance(event, FramesEnded):
            spent = now - loop.started
            per = f" ({spent / loop.done:.1f} s a frame)" if loop.done else ""
            self._line(f"{self._prefix(now)}{loop.what}: {loop.done} frame(s) in {clock_text(spent)}{per}")
            self._loop = None

    def _bar(self, loop: _Loop, now: float) -> str:
        """The terminal's frame line: bar, count, the frame being worked on, last frame's time, ETA."""
        share = loop.done / loop.total if loop.total else 1.0
        fill = int(round(share * self.bar_width))
        bar = "#" * fill + "-" * (self.bar_width - fill)
        doing = f", frame {loop.current}" if loop.current is not None else ""
        if loop.done:
            eta = eta_seconds(loop.total, loop.done, loop.started, loop.first_done, loop.last_done)
            eta -= now - loop.last_done          # the time spent since on the frame in hand
            tail = f", ETA {clock_text(max(eta, 0.0))}"
        else:
            tail = ", ETA --:--"
        return (f"{self._prefix(now)}{loop.what} [{bar}] {loop.done}/{loop.total} ({100 * share:.0f} %)"
                f"{doing}{tail}")
