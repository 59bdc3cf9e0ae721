"""Cache tasks of two jobs in one folder, and damaged clip layers (issue 21, items 1 and 2).

Two jobs of one shot with different chunk sizes write into one cache folder (a wrangler resubmits
while the first job still runs): chunking A = 1001:1002, 1003 and chunking B = 1001, 1002, 1003.
Whatever the order or overlap of their Cache tasks (real ``python -m leafpipe cache`` processes,
sequential in the issue's order, one job after the other, all started at once, two job streams side
by side), every task exits 0 and the stitch succeeds with a stage whose every attribute sample
(every prim, every time sample, sub-frames in between) equals a one-go cache of the shot.

A damaged clip layer (truncated, or garbage in place of a crate file) is named in one line and
treated as missing: other Cache tasks and the stitch never fail on it, the stitch names the frames
it lacks (exit 2), a Cache task that covers them re-caches them, and the stitch then equals the
one-go cache. No traceback, no Python warning, complete layers of other chunks untouched.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

SHOT = """\
version: 1
name: tiny
seed: 5
frames: {start: 1001, end: 1003, fps: 24}
leaves:
  count: 24
emitters:
  - {name: tree, center: [0, 3, 0], radii: [1, 0.5, 1]}
camera:
  position: [0.0, 1.7, 9.5]
  target: [0.0, 2.6, -2.5]
  keyframes:
    - {frame: 1001, position: [0.0, 1.7, 9.5], target: [0.0, 2.6, -2.5]}
    - {frame: 1003, position: [0.5, 1.9, 9.0], target: [0.0, 2.4, -2.5]}
render:
  motion_blur: {shutter_deg: 180, samples: 3}
"""
A = ["1001:1002", "1003"]            # the first job: chunks of 2
B = ["1001", "1002", "1003"]         # the resubmission: chunks of 1
pytestmark = pytest.mark.slow


def _env() -> dict:
    return {**os.environ, "DRJIT_NUM_THREADS": "1"}


def _start(*argv: str) -> subprocess.Popen:
    """``python -W default -m leafpipe ARGV`` as a farm task runs it (warnings shown)."""
    return subprocess.Popen([sys.executable, "-W", "default", "-m", "leafpipe", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env())


def _finish(proc: subprocess.Popen) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=600)
    return proc.returncode, out, err


def _clean(rc: int, out: str, err: str, want: int = 0) -> str:
    assert rc == want, (rc, out[-2000:], err[-2000:])
    assert "Traceback" not in err and "Warning" not in err, err
    return err


def _cache(shot: Path, out: Path, spec: str) -> subprocess.Popen:
    return _start("cache", str(shot), "--frames", spec, "--out", str(out))


def _run_tasks(shot: Path, out: Path, specs) -> None:
    for spec in specs:
        _clean(*_finish(_cache(shot, out, spec)))


def _stitch(out: Path, want: int = 0) -> str:
    return _clean(*_finish(_start("cache", "--stitch", str(out))), want=want)


@pytest.fixture(scope="module")
def shot(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("shot") / "tiny.yaml"
    path.write_text(SHOT)
    return path


@pytest.fixture(scope="module")
def one_go(shot) -> dict:
    """Every attribute sample of a cache of the whole shot in one command."""
    out = shot.parent / "once"
    _clean(*_finish(_start("cache", str(shot), "--out", str(out))))
    return _samples(out / "tiny.usdc")


# ----------------------------------------------------------------------------- comparing stages
def _key(value):
    """A comparable form of an attribute value (arrays bit for bit, asset paths as authored)."""
    if value is None:
        return None
    if hasattr(value, "resolvedPath"):          # Sdf.AssetPath: resolved paths differ between folders
        return ("asset", value.path)
    try:
        arr = np.asarray(value)
    except Exception:  # noqa: BLE001 - not array-like: its text
        return ("text", str(value))
    if arr.dtype == object:
        return ("text", str(value))
    return (arr.dtype.str, arr.shape, arr.tobytes())


def _samples(root: Path) -> dict:
    """{(prim path, attribute): (time samples, {time: value})} of the composed stage, with values at
    the default time, at every time sample and at quarter frames between and around them."""
    from pxr import Usd

    stage = Usd.Stage.Open(str(root))
    assert stage is not None, root
    start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    probes = [start - 0.25] + [start + 0.25 * i for i in range(int(4 * (end - start)) + 2)]
    out = {}
    for prim in stage.Traverse():
        for attr in prim.GetAttributes():
            times = tuple(attr.GetTimeSamples())
            values = {t: _key(attr.Get(t)) for t in (*times, *probes)}
            values["default"] = _key(attr.Get())
            out[(str(prim.GetPath()), attr.GetName())] = (times, values)
    return out


def _assert_same(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    differ = [k for k in want if got[k] != want[k]]
    assert not differ, f"{len(differ)} attributes differ from the one-go cache, e.g. {differ[:5]}"


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ----------------------------------------------------------------------------- 1. two chunkings, one folder
def _issue_order(shot, out):
    """The issue's order: 1001:1001, 1001:1002, 1002:1002, 1003:1003, one after the other."""
    _run_tasks(shot, out, [B[0], A[0], B[1], A[1]])


def _one_job_then_the_other(shot, out):
    _run_tasks(shot, out, A)
    _run_tasks(shot, out, B)
    _run_tasks(shot, out, A)                      # and the first job retried after the second


def _all_at_once(shot, out):
    procs = [_cache(shot, out, spec) for spec in (*A, *B)]
    for p in procs:
        _clean(*_finish(p))


def _two_job_streams(shot, out):
    """Two ``run_local.sh``-like jobs side by side: each runs its tasks in order."""
    errors = []

    def job(specs):
        try:
            _run_tasks(shot, out, specs)
        except BaseException as e:  # noqa: BLE001 - reported by the main thread
            errors.append(e)

    threads = [threading.Thread(target=job, args=(specs,)) for specs in (B, A)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]


@pytest.mark.parametrize("interleave", [_issue_order, _one_job_then_the_other, _all_at_once, _two_job_streams],
                         ids=lambda f: f.__name__.strip("_"))
def test_two_chunkings_into_one_folder_stitch_to_a_one_go_cache(shot, one_go, tmp_path, interleave):
    out = tmp_path / "cache"
    interleave(shot, out)
    _stitch(out)
    _assert_same(_samples(out / "tiny.usdc"), one_go)
    assert not [p.name for p in (out / "clips").iterdir() if ".tmp-" in p.name]


# ----------------------------------------------------------------------------- 2. a damaged layer
def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _garbage(path: Path) -> None:
    path.write_bytes(np.random.default_rng(0).integers(0, 256, path.stat().st_size, dtype=np.uint8).tobytes())


@pytest.mark.parametrize("damage,recache", [(_truncate, A[:1]), (_garbage, B[:2])],
                         ids=["truncated-same-chunk", "garbage-other-chunking"])
def test_a_damaged_layer_is_missing_never_a_crash(shot, one_go, tmp_path, damage, recache):
    out = tmp_path / "cache"
    _run_tasks(shot, out, A)
    (damaged,) = sorted((out / "clips").glob("tiny.leaves.1001*.usd*"))
    (intact,) = sorted((out / "clips").glob("tiny.leaves.1003*.usd*"))
    kept = _sha(intact)
    damage(damaged)
    # another chunk's task runs (its layer complete: kept) and does not fail on the damaged one
    _run_tasks(shot, out, A[1:])
    assert _sha(intact) == kept
    # the stitch names the frames it lacks and the damaged layer, in one line, exit 2
    err = _stitch(out, want=2)
    (line,) = err.strip().splitlines()
    assert line.startswith("leafpipe: ") and "missing clips for frames 1001:1002" in line, line
    assert damaged.name in line, line
    assert not (out / "tiny.usdc").exists()
    # a task that covers the frames re-caches them; the stitch is the one-go cache
    _run_tasks(shot, out, recache)
    _stitch(out)
    _assert_same(_samples(out / "tiny.usdc"), one_go)
    assert _sha(intact) == kept
