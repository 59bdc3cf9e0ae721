"""Frames as integers plus a rate; the USD tools' frame-spec grammar; ``####`` output paths.

A frame's identity is its integer number. Time in seconds is derived, never the reverse:
``t = (frame - frame_start + offset) / fps`` with ``fps`` a :class:`fractions.Fraction` (24, 24000/1001)
and ``offset`` an optional sub-frame offset (motion blur).

Frame specs take both grammars users type, item by item in one comma list: USD's
(``usdAppUtils.framesArgs``: ``F``, ``A:B``, ``A:BxS``) and the dash grammar of Deadline, Nuke,
fileseq and OpenJD (``A-B``, ``A-BxS``). Ranges are inclusive; S is a whole stride >= 1. Dash items
are parsed by fileseq; a USD item ``A:BxS`` is the same range as fileseq's ``A-BxS`` and is parsed
as that (usd-core ships no usdAppUtils). ``1001:1100x2,1200`` and ``1001-1100x2,1200`` are the same
frames.
"""

from __future__ import annotations

import re
from fractions import Fraction

from leafpipe.errors import InputError

_USD_RANGE = re.compile(r"^(-?\d+)\s*:\s*(-?\d+)\s*(?:x\s*(.*))?$")
_STRIDE = re.compile(r"^(-?\d+)\s*-\s*(-?\d+)\s*(?:([xy:])\s*(.*))?$")
SPEC_EXAMPLE = "1001-1100x2,1200 or 1001:1100x2,1200"
_HASHES = re.compile(r"#+")


def parse_fps(value) -> Fraction:
    """Parse a frame rate: an int, a float with an exact decimal, or 'N/D' (e.g. '24000/1001')."""
    if isinstance(value, Fraction):
        fps = value
    elif isinstance(value, bool):
        raise ValueError("expected a frame rate such as 24 or '24000/1001'")
    elif isinstance(value, int):
        fps = Fraction(value)
    elif isinstance(value, float):
        fps = Fraction(str(value))
    elif isinstance(value, str):
        try:
            fps = Fraction(value.strip())
        except (ValueError, ZeroDivisionError):
            raise ValueError("expected a frame rate such as 24 or '24000/1001'") from None
    else:
        raise ValueError("expected a frame rate such as 24 or '24000/1001'")
    if fps <= 0:
        raise ValueError("frame rate must be positive")
    return fps


def _dash_item(item: str, what: str, usd: bool = True) -> str:
    """The fileseq (dash grammar) form of one spec item, or InputError for what leafpipe refuses:
    a non-integer or non-positive stride, fileseq's ``y``/``:`` modifiers, a range ending before it
    starts."""
    given = item
    m = _USD_RANGE.match(item) if usd else None
    if m:
        a, b, step = m.group(1), m.group(2), m.group(3)
        item = f"{a}-{b}" + (f"x{step.strip()}" if step is not None else "")
    m = _STRIDE.match(item)
    if m:
        a, b, mod, step = int(m.group(1)), int(m.group(2)), m.group(3), m.group(4)
        if mod in ("y", ":"):
            raise InputError(f"{what}: {given!r}: use 'x' for a stride (e.g. 1001-1100x2)")
        if mod == "x" and not (step.isdigit() and int(step) >= 1):
            raise InputError(f"{what}: stride must be a whole number >= 1 in {given!r} (got {step!r})")
        if b < a:
            raise InputError(f"{what}: range {given!r} is empty: it ends before it starts")
    return item


def parse_frame_spec(spec: str, *, lo: int | None = None, hi: int | None = None,
                     what: str = "--frames", usd: bool = True) -> list[int]:
    """Parse a frame spec in either grammar (``1001-1100x2,1200``, ``1001:1100x2,1200``) into the
    sorted unique frames.

    ``usd=False`` takes the dash grammar only. Raises InputError naming the bad item, or a frame
    outside ``[lo, hi]`` when they are given.
    """
    import fileseq

    items = [t.strip() for t in (spec or "").split(",")]
    if not any(items):
        raise InputError(f"{what}: empty frame spec (expected e.g. {SPEC_EXAMPLE})")
    frames: set[int] = set()
    for item in items:
        if not item:
            raise InputError(f"{what}: empty item in {spec!r} (expected e.g. {SPEC_EXAMPLE})")
        try:
            got = list(fileseq.FrameSet(_dash_item(item, what, usd)))
        except fileseq.ParseException:
            raise InputError(f"{what}: bad frame spec item {item!r} (expected F, A-B, A-BxS, A:B or "
                             f"A:BxS, e.g. {SPEC_EXAMPLE})") from None
        if any(int(f) != f for f in got):
            raise InputError(f"{what}: frames must be whole numbers in {item!r}")
        frames.update(int(f) for f in got)
    out = sorted(frames)
    if lo is not None and hi is not None:
        bad = [f for f in out if f < lo or f > hi]
        if bad:
            raise InputError(f"{what}: frame {bad[0]} is outside the shot's range {lo}:{hi}")
    return out


def format_frame_spec(frames: list[int], range_sep: str = ":") -> str:
    """Inverse of :func:`parse_frame_spec` for contiguous runs (``1001:1010,1020``).

    ``range_sep="-"`` writes OpenJD range expressions instead (``1001-1010,1020``).
    """
    return ",".join(str(run[0]) if len(run) == 1 else f"{run[0]}{range_sep}{run[-1]}"
                    for run in chunks(frames))


def chunks(frames: list[int], size: int | None = None) -> list[list[int]]:
    """Runs of consecutive frames, each cut into pieces of at most ``size`` frames.

    A chunk never spans a gap (``1001:1010x2`` gives one-frame chunks); ``size=None`` keeps runs whole.
    """
    if size is not None and size < 1:
        raise InputError(f"--chunk-size: must be >= 1 (got {size})")
    out: list[list[int]] = []
    for f in sorted(set(frames)):
        if out and f == out[-1][-1] + 1 and (size is None or len(out[-1]) < size):
            out[-1].append(f)
        else:
            out.append([f])
    return out


def template_problem(template: str) -> str | None:
    """Why ``template`` is not an output path of a frame sequence, or None: it must hold exactly
    one run of ``#`` (``shot.####.exr``); a second run (``v####/shot.####.exr``) would be written
    literally, as a folder named ``v####``."""
    runs = _HASHES.findall(template)
    if not runs:
        return "has no #### frame placeholder"
    if len(runs) > 1:
        return (f"has {len(runs)} runs of '#' ({', '.join(runs)}): expected exactly one, the frame "
                "number's #### placeholder")
    return None


def frame_path(template: str, frame: int) -> str:
    """Replace the run of ``#`` in ``template`` by the zero-padded frame number.

    Raises:
        InputError: ``template`` has no run of ``#``, or more than one (:func:`template_problem`).
    """
    problem = template_problem(template)
    if problem:
        raise InputError(f"output path {template!r} {problem}")
    m = next(_HASHES.finditer(template))
    width = len(m.group(0))
    num = f"{frame:0{width}d}" if frame >= 0 else f"-{-frame:0{width}d}"
    return template[:m.start()] + num + template[m.end():]


def frame_time(frame: int, frame_start: int, fps: Fraction, offset: float = 0.0, preroll_s: float = 0.0) -> float:
    """Seconds since the shot start of ``frame`` (+ sub-frame ``offset`` in frames), plus ``preroll_s``
    (the simulation clock, which starts that long before the first frame), summed exactly: frame
    ``s + k`` with preroll ``P`` has the time of frame ``s + k + P fps`` without (P fps whole)."""
    return float(Fraction(frame - frame_start) / fps + Fraction(preroll_s)) + float(offset) / float(fps)
