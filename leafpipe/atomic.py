"""Outputs are written to a temporary name beside the final path and renamed when complete."""

from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path


def temp_tag() -> str:
    """``HOST-PID`` of this writer, part of every temporary name.

    The host matters on shared farm disks: stale-temp cleanup must only ever judge PIDs of its own
    machine (a PID that is dead here may be a live writer on another worker).
    """
    import socket

    host = re.sub(r"[^A-Za-z0-9]", "", socket.gethostname().split(".")[0]) or "host"
    return f"{host}-{os.getpid()}"


def temp_name(final: Path) -> Path:
    """``dir/.stem.tmp-HOST-PID.suffix``: same directory (atomic rename), same suffix (format plugins)."""
    final = Path(final)
    return final.with_name(f".{final.stem}.tmp-{temp_tag()}{final.suffix}")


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

    Knows the temporary names of every leafpipe writer, all tagged ``HOST-PID`` (:func:`temp_tag`):
    ``.name.tmp-TAG`` (EXR frames), ``.stem.tmp-TAG.suffix`` (:func:`atomic_output`) and
    ``.stem.tmp-TAG-N.suffix`` (USD layers). Only files of this host whose PID is not a live process
    are removed (a killed task's leftovers); other hosts' files and the final path are never touched.
    Returns the removed paths.
    """
    final = Path(final)
    if not final.parent.is_dir():
        return []
    host = temp_tag().rsplit("-", 1)[0]
    pattern = re.compile(rf"^\.(?:{re.escape(final.name)}\.tmp-([A-Za-z0-9]+)-(\d+)|"
                         rf"{re.escape(final.stem)}\.tmp-([A-Za-z0-9]+)-(\d+)(?:-\d+)?{re.escape(final.suffix)})$")
    removed = []
    for entry in os.scandir(final.parent):
        m = pattern.match(entry.name)
        if not m or not entry.is_file(follow_symlinks=False):
            continue
        owner, pid = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
        if owner == host and not _pid_alive(int(pid)):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
            removed.append(Path(entry.path))
    return removed
