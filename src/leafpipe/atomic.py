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
