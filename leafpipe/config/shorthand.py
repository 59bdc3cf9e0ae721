"""The command line's shorthands as shot overrides: ``--leaves N``, ``--res WxH`` and ``--spp N`` are
``leaves.count=N``, ``render.resolution=[W, H]`` and ``render.spp=N`` (shared by the commands and
the farm tasks, so a cache task sees the same shot as the render task it goes with)."""

from __future__ import annotations

from collections.abc import Iterable

from leafpipe.errors import InputError


def res_override(res: str) -> str:
    """``1920x1080`` -> ``render.resolution=[1920, 1080]``.

    Raises:
        InputError: not WIDTHxHEIGHT of positive integers.
    """
    w, sep, h = res.lower().partition("x")
    if not (sep and w.isdigit() and h.isdigit() and int(w) > 0 and int(h) > 0):
        raise InputError(f"--res: expected WIDTHxHEIGHT such as 1920x1080 (got {res!r})")
    return f"render.resolution=[{int(w)}, {int(h)}]"


def shorthand_overrides(defines: Iterable[str] = (), *, leaves: int | None = None, res: str | None = None,
                        spp: int | None = None) -> list[str]:
    """The shot overrides: ``defines`` (``-D``) as given, then ``--leaves``, ``--res``, ``--spp``.

    Raises:
        InputError: a non-positive count, a malformed resolution (named by option).
    """
    ov = list(defines)
    if leaves is not None:
        if leaves <= 0:
            raise InputError(f"--leaves: must be > 0 (got {leaves})")
        ov.append(f"leaves.count={leaves}")
    if res:
        ov.append(res_override(res))
    if spp is not None:
        if spp <= 0:
            raise InputError(f"--spp: must be > 0 (got {spp})")
        ov.append(f"render.spp={spp}")
    return ov
