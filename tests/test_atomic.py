"""The one atomic writer: temporary names, fsync of file and directory, cleanup, stale temps."""

import os
import stat
import subprocess
import sys

import pytest

from leafpipe import atomic
from leafpipe.atomic import atomic_output, remove_stale_temps, temp_tag


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_temp_name_keeps_directory_and_suffix(tmp_path):
    final = tmp_path / "sh010.leaves.1001.usdc"
    with atomic_output(final) as tmp:
        assert tmp.parent == final.parent and tmp.suffix == ".usdc"
        assert tmp.name == f".sh010.leaves.1001.tmp-{temp_tag()}.usdc"
        tmp.write_bytes(b"layer")
    assert final.read_bytes() == b"layer" and os.listdir(tmp_path) == [final.name]


def test_unique_names_differ_within_one_process(tmp_path):
    final = tmp_path / "root.usda"
    with atomic_output(final, unique=True) as a, atomic_output(final, unique=True) as b:
        assert a != b and a.name.startswith(f".root.tmp-{temp_tag()}-") and b.suffix == ".usda"
        a.write_text("a")
        b.write_text("b")
    assert final.read_text() == "a"      # the outer block finished last
    assert os.listdir(tmp_path) == ["root.usda"]


def test_file_and_directory_are_fsynced(tmp_path, monkeypatch):
    synced = []
    real_fsync = os.fsync

    def recording_fsync(fd):
        synced.append(stat.S_ISDIR(os.fstat(fd).st_mode))
        return real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", recording_fsync)
    with atomic_output(tmp_path / "sub" / "x.json") as tmp:
        tmp.write_text("{}")
    assert synced == [False, True]       # the file before the rename, its directory after it


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_interrupt_removes_temp_and_keeps_old_file(tmp_path, error):
    final = tmp_path / "x.png"
    final.write_bytes(b"previous")
    with pytest.raises(error):
        with atomic_output(final) as tmp:
            tmp.write_bytes(b"partial")
            raise error()
    assert os.listdir(tmp_path) == ["x.png"] and final.read_bytes() == b"previous"


def test_remove_stale_temps_only_dead_writers_of_this_host(tmp_path):
    """Every dead temporary of this host in the folder goes, of whatever output; nothing else."""
    host = temp_tag().rsplit("-", 1)[0]
    dead, live = _dead_pid(), os.getppid()
    names = {f".t.0001.tmp-{host}-{dead}.exr": True, f".t.0001.tmp-{host}-{dead}-3.exr": True,
             f".t.0001.tmp-{host}-{live}.exr": False, f".t.0001.tmp-{host}-{os.getpid()}.exr": False,
             f".t.0001.tmp-otherworker-{dead}.exr": False, "t.0001.exr": False,
             # the whole folder is judged: dead temporaries of other outputs go too
             f".t.0002.tmp-{host}-{dead}.exr": True, f".t.0001.tmp-{host}-{dead}.png": True}
    for name in names:
        (tmp_path / name).write_bytes(b"x")
    removed = remove_stale_temps(tmp_path / "t.0001.exr")
    assert sorted(p.name for p in removed) == sorted(n for n, gone in names.items() if gone)
    assert sorted(os.listdir(tmp_path)) == sorted(n for n, gone in names.items() if not gone)
    assert remove_stale_temps(tmp_path / "missing" / "t.0001.exr") == []
