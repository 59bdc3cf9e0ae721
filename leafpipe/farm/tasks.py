"""The farm task runner: run one leafpipe command as a child, tee its output into the task log,
pass signals on, and map its exit status (0 done, 2 bad input, 1 anything else)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path


def run_logged(cmd: list[str], log: Path | None) -> int:
    """Run ``cmd`` (an argv list, no shell); tee its stdout+stderr into ``log``; return its status.

    Status 0 (done) and 2 (bad input) pass through; anything else (a run-time failure, a child
    interrupted (130/143) or killed by a signal) is 1. SIGTERM/SIGINT are passed on to the child.
    """
    fh = None
    if log is not None:
        log.parent.mkdir(parents=True, exist_ok=True)
        fh = open(log, "a", encoding="utf-8", errors="replace")
    t0 = time.monotonic()

    def emit(line: str) -> None:
        sys.stdout.write(line)
        sys.stdout.flush()
        if fh:
            fh.write(line)
            fh.flush()

    emit(json.dumps({"event": "farm_task_start", "argv": cmd, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}) + "\n")
    try:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    except OSError as e:
        emit(f"leafpipe: error: cannot start {cmd[0]}: {e}\n")
        if fh:
            fh.close()
        return 1
    previous = {s: signal.signal(s, lambda sig, _f: proc.send_signal(sig)) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        assert proc.stdout is not None                # Popen(stdout=PIPE)
        for raw in iter(proc.stdout.readline, b""):
            emit(raw.decode("utf-8", errors="replace"))
        rc = proc.wait()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    status = rc if rc in (0, 2) else 1
    emit(json.dumps({"event": "farm_task_end", "status": status, "returncode": rc,
                     "wall_s": round(time.monotonic() - t0, 3)}) + "\n")
    if rc < 0:
        emit(f"leafpipe: error: task killed by signal {-rc}\n")
    if fh:
        fh.close()
    return status
