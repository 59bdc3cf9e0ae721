"""Outputs are written to a temporary name beside the final path and renamed when complete."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


def temp_name(final: Path) -> Path:
    """``dir/.name.tmp-PID.suffix``: same directory (atomic rename) and same suffix (format plugins)."""
    final = Path(final)
    return final.with_name(f".{final.stem}.tmp-{os.getpid()}{final.suffix}")


@contextlib.contextmanager
def atomic_output(final: str | os.PathLike):
    """Yield a temporary path; rename it to ``final`` if the block succeeds, else remove it."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(final)
    try:
        yield tmp
        if tmp.exists():
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True  # someone else's process (or not a PID we can ask about): leave its file alone
    return True


def remove_stale_temps(final: str | os.PathLike) -> list[Path]:
    """Remove temporary files of ``final`` left by writers on this machine that died mid-write.

    Knows the temporary names of every leafpipe writer: ``.name.tmp-PID`` (EXR frames),
    ``.stem.tmp-PID.suffix`` (:func:`atomic_output`) and ``.stem.tmp-PID-N.suffix`` (USD layers).
    Only files whose PID is not a live process here are removed (a killed task's leftovers); the
    final path itself is never touched. Returns the removed paths.
    """
    import re

    final = Path(final)
    if not final.parent.is_dir():
        return []
    pattern = re.compile(rf"^\.(?:{re.escape(final.name)}\.tmp-(\d+)|"
                         rf"{re.escape(final.stem)}\.tmp-(\d+)(?:-\d+)?{re.escape(final.suffix)})$")
    removed = []
    for entry in os.scandir(final.parent):
        m = pattern.match(entry.name)
        if not m or not entry.is_file(follow_symlinks=False):
            continue
        if not _pid_alive(int(m.group(1) or m.group(2))):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
            removed.append(Path(entry.path))
    return removed
