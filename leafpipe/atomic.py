"""One atomic writer for every output: a temporary name beside the final path, renamed when complete.

Every leafpipe writer (EXR frames, PNG previews, .npz datasets, JSON side-cars, farm bundles, USD
layers, MP4 movies) goes through :func:`atomic_output`, and every scratch folder (the memory-mapped
arrays of ``simulate``, the benchmarks' EXRs) is a :func:`scratch_dir`, so there is one
temporary-name scheme::

    dir/.STEM.tmp-HOST-PID.SUFFIX          a file being written (atomic_output)
    dir/.STEM.tmp-HOST-PID-N.SUFFIX        the same with ``unique=True`` (N: a per-process serial)
    dir/.STEM.tmp-HOST-PID-N.scratch/      a scratch folder (scratch_dir)

Same directory as the final path (the rename is atomic), same suffix (format plugins such as USD's
``Sdf.Layer.Export`` choose the format from it), tagged with the host and PID of the writer
(:func:`temp_tag`) so that :func:`remove_stale_temps` can remove the leftovers of killed writers of
this machine and nothing else. Every :func:`atomic_output` and :func:`scratch_dir` runs it on its
folder (once per folder and process), so a killed run's leftovers go with the next run into the
same folder.

Failures are one line: an :class:`OSError` while the output is written (a full disk, a quota, an
I/O error, a read-only file system, a parent that is a file) becomes a
:class:`~leafpipe.errors.LeafpipeError` ``cannot write FINAL: REASON`` (exit status 1), with the
temporary removed and ``FINAL`` untouched; :func:`check_destination` says the same about an output
that cannot be written at all, before any work is done.
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path

from leafpipe.errors import LeafpipeError

_SERIAL = itertools.count()
#: Every temporary name of the scheme: (stem, host, pid); the serial and suffix are optional.
_TEMP = re.compile(r"^\.(?P<stem>.+)\.tmp-(?P<host>[A-Za-z0-9]+)-(?P<pid>\d+)(?:-\d+)?(?:\.[^.]*)?$")
SCRATCH_SUFFIX = ".scratch"
_CLEANED: set[str] = set()           # folders whose dead temporaries this process has removed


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


def _fsync(path: Path, *, directory: bool = False) -> None:
    """Flush ``path`` (a file or a directory) to disk. A file's fsync failure (EIO, ENOSPC, EDQUOT:
    where network and delayed-allocation file systems report a full disk) raises; a file system
    that cannot fsync (EINVAL, ENOTSUP), or any failure on a directory, is ignored."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return                      # e.g. a file this process may not read back: nothing to flush
    try:
        os.fsync(fd)
    except OSError as e:
        if not directory and e.errno not in (errno.EINVAL, errno.ENOTSUP):
            raise
    finally:
        os.close(fd)


def _file_in_the_way(final: Path) -> Path | None:
    """The nearest existing ancestor of ``final`` when it is not a directory (a file, a device)."""
    for parent in final.parents:
        if parent.exists():
            return None if parent.is_dir() else parent
    return None


def _reason(e: OSError, tmp: Path | None = None) -> str:
    reason = e.strerror or str(e) or type(e).__name__
    if e.filename and tmp is not None and Path(os.fsdecode(e.filename)) != tmp:
        reason += f": {os.fsdecode(e.filename)}"
    return reason


def _make_parent(final: Path) -> None:
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        blocker = _file_in_the_way(final)
        if blocker is not None:
            raise LeafpipeError(f"cannot write {final}: {blocker} is a file") from None
        raise LeafpipeError(f"cannot write {final}: {_reason(e)}: {final.parent}") from None


def check_destination(final: str | os.PathLike) -> None:
    """Refuse, before any work, an output path that cannot be written: one that is a directory, one
    under a file, or one whose nearest existing folder refuses a new file (read-only, no
    permission: a temporary of the scheme is created there and removed again).

    Raises:
        LeafpipeError: ``cannot write FINAL: DIR is a file`` (or ``...: it is a directory``,
            ``...: DIR is not writable (REASON)``); a run-time failure (exit status 1), as the
            same file system found by the write itself.
    """
    final = Path(final)
    if final.is_dir():
        raise LeafpipeError(f"cannot write {final}: it is a directory")
    blocker = _file_in_the_way(final)
    if blocker is not None:
        raise LeafpipeError(f"cannot write {final}: {blocker} is a file")
    folder = next(p for p in final.parents if p.exists())
    probe = temp_name(folder / final.name, next(_SERIAL))
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except OSError as e:
        raise LeafpipeError(f"cannot write {final}: {folder} is not writable ({e.strerror or e})") from None
    with contextlib.suppress(OSError):
        os.unlink(probe)


@contextlib.contextmanager
def atomic_output(final: str | os.PathLike, *, unique: bool = False) -> Iterator[Path]:
    """Yield a temporary path to write; move it onto ``final`` when the block succeeds.

    On success the temporary file is fsynced, renamed onto ``final`` with :func:`os.replace` and
    the directory fsynced, so after a crash ``final`` is either the old file or the whole new one.
    On any exception (``KeyboardInterrupt`` included) the temporary file is removed, ``final`` is
    left as it was and the exception propagates; an :class:`OSError` (the disk is full, the folder
    read-only...) propagates as one line, :class:`~leafpipe.errors.LeafpipeError`
    ``cannot write FINAL: REASON``. The parent directory is created if missing, and the dead
    writers' temporaries in it are removed (:func:`remove_stale_temps`, once per process).

    Args:
        final: the path the output must appear at.
        unique: add a per-process serial number to the temporary name, for writers that may
            have two temporary files of one final path alive in one process (e.g. a USD layer of
            a failed write that stays registered while its traceback lives).

    Yields:
        The temporary path (``pathlib.Path``), which has ``final``'s suffix.
    """
    final = Path(final)
    _make_parent(final)
    _remove_stale_once(final.parent)
    tmp = temp_name(final, next(_SERIAL) if unique else None)
    try:
        tmp.unlink(missing_ok=True)  # left by a dead writer whose PID this process now has
        yield tmp
        _fsync(tmp)
        os.replace(tmp, final)
    except BaseException as e:
        with contextlib.suppress(OSError):
            tmp.unlink()
        if isinstance(e, OSError):
            raise LeafpipeError(f"cannot write {final}: {_reason(e, tmp)}") from e
        raise
    _fsync(final.parent, directory=True)


@contextlib.contextmanager
def scratch_dir(beside: str | os.PathLike) -> Iterator[Path]:
    """A private folder for a writer's intermediate files, ``dir/.STEM.tmp-HOST-PID-N.scratch/``
    beside the output ``beside`` (``dir/STEM.SUFFIX``), removed with its content when the block
    ends, however it ends; a killed writer's folder goes with the next run into ``dir``
    (:func:`remove_stale_temps`).

    Yields:
        The folder (``pathlib.Path``), empty.
    """
    beside = Path(beside)
    _make_parent(beside)
    _remove_stale_once(beside.parent)
    path = beside.with_name(f".{beside.stem}.tmp-{temp_tag()}-{next(_SERIAL)}{SCRATCH_SUFFIX}")
    try:
        path.mkdir()
    except OSError as e:
        raise LeafpipeError(f"cannot write {beside}: {_reason(e)}: {path}") from None
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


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


def _remove_stale_once(folder: Path) -> None:
    key = os.path.abspath(folder)
    if key not in _CLEANED:
        remove_stale_temps(folder)
        _CLEANED.add(key)


def remove_stale_temps(where: str | os.PathLike) -> list[Path]:
    """Remove the temporaries left in a folder by writers on this machine that died mid-write.

    ``where`` is the folder, or a path in it (an output's final path). Every name of the scheme
    (module docstring) is judged: temporary files and scratch folders, whatever output they were
    for. Only those of this host whose PID is not a live process are removed (a killed task's
    leftovers); other hosts' temporaries, live writers' ones and anything else are never touched.

    Returns:
        The removed paths.
    """
    where = Path(where)
    folder = where if where.is_dir() else where.parent
    if not folder.is_dir():
        return []
    host = temp_tag().rsplit("-", 1)[0]
    removed = []
    with os.scandir(folder) as entries:
        for entry in entries:
            m = _TEMP.match(entry.name)
            if not m or m.group("host") != host or _pid_alive(int(m.group("pid"))):
                continue
            if entry.is_dir(follow_symlinks=False):
                if not entry.name.endswith(SCRATCH_SUFFIX):
                    continue
                shutil.rmtree(entry.path, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(entry.path)
            removed.append(Path(entry.path))
    return removed
