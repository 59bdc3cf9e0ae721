"""One atomic writer for every output: a temporary name beside the final path, renamed when complete.

Every leafpipe writer (EXR frames, PNG previews, .npz datasets, JSON side-cars, farm bundles, USD
layers) goes through :func:`atomic_output`, so there is one temporary-name scheme::

    dir/.STEM.tmp-HOST-PID.SUFFIX        (or .STEM.tmp-HOST-PID-N.SUFFIX with ``unique=True``)

Same directory as the final path (the rename is atomic), same suffix (format plugins such as USD's
``Sdf.Layer.Export`` and Mitsuba's ``Bitmap.write`` choose the format from it), tagged with the
host and PID of the writer (:func:`temp_tag`) so that :func:`remove_stale_temps` can remove the
leftovers of killed writers of this machine and nothing else.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
from collections.abc import Iterator
from pathlib import Path

_SERIAL = itertools.count()


def temp_tag() -> str:
    """``HOST-PID`` of this writer, part of every temporary name.

    The host matters on shared farm disks: stale-temp cleanup must only ever judge PIDs of its own
    machine (a PID that is dead here may be a live writer on another worker).
    """
    import socket

    host = re.sub(r"[^A-Za-z0-9]", "", socket.gethostname().split(".")[0]) or "host"
    return f"{host}-{os.getpid()}"


def temp_name(final: str | os.PathLike, serial: int | None = None) -> Path:
    """``dir/.stem.tmp-HOST-PID.suffix`` (``...-HOST-PID-SERIAL.suffix`` when ``serial`` is given)."""
    final = Path(final)
    tag = temp_tag() if serial is None else f"{temp_tag()}-{serial}"
    return final.with_name(f".{final.stem}.tmp-{tag}{final.suffix}")


def _fsync(path: Path) -> None:
    """Flush ``path`` (a file or a directory) to disk; file systems that cannot are ignored."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # e.g. a directory on a file system without directory fsync
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(final: str | os.PathLike, *, unique: bool = False) -> Iterator[Path]:
    """Yield a temporary path to write; move it onto ``final`` when the block succeeds.

    On success the temporary file is fsynced, renamed onto ``final`` with :func:`os.replace` and
    the directory fsynced, so after a crash ``final`` is either the old file or the whole new one.
    On any exception (``KeyboardInterrupt`` included) the temporary file is removed, ``final`` is
    left as it was and the exception propagates. The parent directory is created if missing.

    Args:
        final: the path the output must appear at.
        unique: add a per-process serial number to the temporary name, for writers that may
            have two temporary files of one final path alive in one process (e.g. a USD layer of
            a failed write that stays registered while its traceback lives).

    Yields:
        The temporary path (``pathlib.Path``), which has ``final``'s suffix.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(final, next(_SERIAL) if unique else None)
    try:
        tmp.unlink(missing_ok=True)  # left by a dead writer whose PID this process now has
        yield tmp
        _fsync(tmp)
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    _fsync(final.parent)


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

    Knows the one temporary name of :func:`atomic_output`, ``.stem.tmp-HOST-PID[-N].suffix``. Only
    files of this host whose PID is not a live process are removed (a killed task's leftovers);
    other hosts' files, live writers' files and the final path are never touched.

    Returns:
        The removed paths.
    """
    final = Path(final)
    if not final.parent.is_dir():
        return []
    host = temp_tag().rsplit("-", 1)[0]
    pattern = re.compile(rf"^\.{re.escape(final.stem)}\.tmp-([A-Za-z0-9]+)-(\d+)(?:-\d+)?"
                         rf"{re.escape(final.suffix)}$")
    removed = []
    for entry in os.scandir(final.parent):
        m = pattern.match(entry.name)
        if not m or not entry.is_file(follow_symlinks=False):
            continue
        if m.group(1) == host and not _pid_alive(int(m.group(2))):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
            removed.append(Path(entry.path))
    return removed
