"""Frames as integers plus a rate; the USD tools' frame-spec grammar; ``####`` output paths.

A frame's identity is its integer number. Time in seconds is derived, never the reverse:
``t = (frame - frame_start + offset) / fps`` with ``fps`` a :class:`fractions.Fraction` (24, 24000/1001)
and ``offset`` an optional sub-frame offset (motion blur).

Frame specs follow ``usdAppUtils.framesArgs``: comma-separated items, each ``F`` or ``A:B`` or
``A:BxS`` (inclusive range with stride S), e.g. ``1001:1100x2,1200``.
"""

from __future__ import annotations

import re
from fractions import Fraction

from leafpipe.errors import InputError

_ITEM = re.compile(r"^\s*(-?\d+)\s*(?::\s*(-?\d+)\s*(?:x\s*(\d+)\s*)?)?$")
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


def parse_ranges(text: str, item_re: re.Pattern, *, empty: str, bad_item, invalid) -> list[int]:
    """Comma-separated integer ranges: the parser under both frame grammars (USD and OpenJD).

    ``item_re`` matches one item with groups (first, last, step), the last two optional;
    ``empty`` is the message for an empty text; ``bad_item(item)`` and ``invalid(item, a, b, step)``
    give the message for an unparsable item and for a bad range (``invalid`` returns None if fine).
    Returns the sorted unique frames.
    """
    frames: set[int] = set()
    if not text or not text.strip():
        raise InputError(empty)
    for item in text.split(","):
        m = item_re.match(item)
        if not m:
            raise InputError(bad_item(item.strip()))
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        step = int(m.group(3)) if m.group(3) is not None else 1
        problem = invalid(item.strip(), a, b, step)
        if problem:
            raise InputError(problem)
        frames.update(range(a, b + 1, step))
    return sorted(frames)


def parse_frame_spec(spec: str, *, lo: int | None = None, hi: int | None = None) -> list[int]:
    """Parse ``1001:1100x2,1200`` into a sorted list of unique frames.

    Raises InputError naming the bad item, or a frame outside ``[lo, hi]`` when they are given.
    """
    def invalid(item, a, b, step):
        if step < 1:
            return f"--frames: stride must be >= 1 in {item!r}"
        if b < a:
            return f"--frames: range {item!r} ends before it starts"
        return None

    out = parse_ranges(spec, _ITEM, empty="--frames: empty frame spec (expected e.g. 1001:1100x2,1200)",
                       bad_item=lambda item: f"--frames: bad frame spec item {item!r} "
                                             "(expected F, A:B or A:BxS, e.g. 1001:1100x2,1200)",
                       invalid=invalid)
    if lo is not None and hi is not None:
        bad = [f for f in out if f < lo or f > hi]
        if bad:
            raise InputError(f"--frames: frame {bad[0]} is outside the shot's range {lo}:{hi}")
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


def frame_path(template: str, frame: int) -> str:
    """Replace the last run of ``#`` in ``template`` by the zero-padded frame number."""
    runs = list(_HASHES.finditer(template))
    if not runs:
        raise InputError(f"output path {template!r} has no #### frame placeholder")
    m = runs[-1]
    width = len(m.group(0))
    num = f"{frame:0{width}d}" if frame >= 0 else f"-{-frame:0{width}d}"
    return template[:m.start()] + num + template[m.end():]


def frame_time(frame: int, frame_start: int, fps: Fraction, offset: float = 0.0) -> float:
    """Seconds since the shot start of ``frame`` (+ sub-frame ``offset`` in frames)."""
    return float(Fraction(frame - frame_start) / fps) + float(offset) / float(fps)
