"""Nothing lost when runs are killed, disks fill or outputs cannot be written (issue 21, items 3, 4, 8).

Every case runs the real command in a child process (``python -m leafpipe``, warnings shown) and
checks what a wrangler sees: the exit status, exactly one ``leafpipe: ...`` line on stderr (no
traceback, no Python warning), no temporary left behind, nothing partial at a final path, and the
complete outputs of an earlier run untouched.

A full disk is made with ``RLIMIT_FSIZE`` in the child (``resource.setrlimit`` before ``exec``,
``SIGXFSZ`` ignored): every write that would grow a file past the limit fails with ``EFBIG``
("File too large") in the real libraries (OpenEXR, Mitsuba's encoder, pxr's crate writer, PyAV,
zipfile), through the same error paths as ``ENOSPC``. It needs no root and no mount, so it runs
in CI; the limit is per file, so small side files (a JSON side-car) still fit where a test wants
the big output to be the one that fails. The limit also applies to Dr.Jit's kernel cache in
``~/.drjit``, whose complaints (``jit_kernel_write(): ...``) are left out of the one-line check: on
a real full output disk the cache is elsewhere. Where this machine lets the tests mount a tmpfs,
:func:`test_a_really_full_disk` repeats the two cases that only a real ``ENOSPC`` shows (a memory
map written on a full disk is SIGBUS, not an error; Mitsuba's PNG stream loses its last flush).
"""

from __future__ import annotations

import ast
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import MINIMAL_SHOT, ROOT, leafpipe, refused
from leafpipe.atomic import remove_stale_temps, temp_tag

RES = ("--res", "32x18", "--spp", "1")


def _host() -> str:
    return temp_tag().rsplit("-", 1)[0]


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _limited(limit: int, *args: str) -> tuple[int, str, str]:
    """``leafpipe ARGS`` whose every file may grow to ``limit`` bytes only (a full disk)."""
    def full_disk():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    r = subprocess.run([sys.executable, "-W", "default", "-m", "leafpipe", *args], capture_output=True,
                       text=True, timeout=300, preexec_fn=full_disk)
    return r.returncode, r.stdout, r.stderr


def _one_error(rc: int, err: str, final: Path) -> str:
    """Exit 1 and one line ``leafpipe: error: cannot write FINAL...: REASON`` (``final`` or a path
    under it; Dr.Jit's kernel-cache complaints and the progress lines before it, ``leafpipe: [M:SS] ...``,
    aside)."""
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith(("jit_kernel_write()", "leafpipe: ["))]
    assert rc == 1, (rc, err)
    assert len(lines) == 1 and lines[0].startswith(f"leafpipe: error: cannot write {final}"), err
    assert "Traceback" not in err and "Warning" not in err and ".tmp-" not in lines[0], err
    return lines[0]


def _temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if p.name.startswith("."))


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """One shot and the complete outputs of a first run: an EXR sequence, a .npz, a USD cache."""
    d = tmp_path_factory.mktemp("made")
    shot = d / "tiny.yaml"
    shot.write_text(MINIMAL_SHOT)
    for argv in (("render", str(shot), "--out", str(d / "exr"), "--frames", "1:2", *RES),
                 ("simulate", str(shot), "--frames", "1:4", "--leaves", "400", "-o", str(d / "sim" / "out.npz")),
                 ("cache", str(shot), "--leaves", "400", "--out", str(d / "cache"))):
        rc, out, err = leafpipe(*argv)
        assert rc == 0, err
    return d


# ----------------------------------------------------------------------------- 3. killed runs
def test_a_killed_simulate_leaves_nothing_after_the_next_run(made, tmp_path):
    """SIGKILL a ``simulate`` while it streams into its scratch arrays: its scratch folder (GBs at
    a million leaves) stays, as nothing can run at a SIGKILL; the next run into the same folder
    (another output) removes it and a dead writer's temporary of another output, and keeps what
    a live writer or another host has there. Bug it catches: a scratch folder outside the one
    temporary scheme (``tempfile``'s random name, no PID), which no rerun ever removes."""
    out = tmp_path / "sims"
    out.mkdir()
    live = out / f".keep.tmp-{_host()}-{os.getpid()}-0.scratch"        # this test is alive
    live.mkdir()
    elsewhere = out / f".keep.tmp-otherworker-{_dead_pid()}.npz"        # another host's PID
    elsewhere.write_bytes(b"a writer on another worker")
    dead_file = out / f".old.tmp-{_host()}-{_dead_pid()}.npz"
    dead_file.write_bytes(b"partial")
    argv = [sys.executable, "-m", "leafpipe", "simulate", str(made / "tiny.yaml"), "-D", "frames.end=2000",
            "--frames", "1:2000", "--leaves", "200", "-o", str(out / "long.npz")]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    before = {live.name}
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        scratch = [p for p in out.iterdir() if p.is_dir() and p.name not in before]
        if scratch and any(scratch[0].iterdir()):
            break
        time.sleep(0.05)
    assert proc.poll() is None, "simulate ended before its scratch folder was seen"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    left = sorted(p.name for p in out.iterdir() if p.is_dir() and p.name not in before)
    assert left, "the killed run left no scratch folder (the test did not kill it mid-write)"

    rc, _, err = leafpipe("simulate", str(made / "tiny.yaml"), "--frames", "1:2", "-o", str(out / "short.npz"))
    assert rc == 0, err
    assert sorted(p.name for p in out.iterdir()) == sorted([live.name, elsewhere.name, "short.npz"]), left


def test_stale_scratch_folders_are_judged_like_files(tmp_path):
    """The clean-up knows the scratch folders of the scheme: a dead writer's goes with its
    content, a live one's (this process) and another host's stay, and a folder outside the scheme
    (no ``.scratch``) is never removed."""
    host, dead = _host(), _dead_pid()
    gone = tmp_path / f".out.tmp-{host}-{dead}-4.scratch"
    kept = [tmp_path / f".out.tmp-{host}-{os.getpid()}-1.scratch", tmp_path / f".out.tmp-elsewhere-{dead}-0.scratch",
            tmp_path / f".out.tmp-{host}-{dead}-2.folder", tmp_path / "results"]
    for d in (gone, *kept):
        d.mkdir()
        (d / "positions.npy").write_bytes(b"\x93NUMPY")
    removed = remove_stale_temps(tmp_path / "out.npz")
    assert removed == [gone] and not gone.exists()
    assert all((d / "positions.npy").exists() for d in kept)


def _tempfile_calls(path: Path) -> list[str]:
    calls = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "tempfile" \
                and node.attr in ("TemporaryDirectory", "mkdtemp", "mkstemp", "NamedTemporaryFile", "TemporaryFile",
                                  "SpooledTemporaryFile"):
            calls.append(f"{path.relative_to(ROOT)}:{node.lineno}: tempfile.{node.attr}")
    return calls


def test_every_temporary_is_of_the_one_scheme():
    """No module makes a temporary of its own (``tempfile``'s names carry no PID, so no clean-up
    can tell a killed run's from a live one's): scratch folders are ``atomic.scratch_dir``."""
    calls = [c for p in sorted((ROOT / "leafpipe").rglob("*.py")) for c in _tempfile_calls(p)]
    assert calls == []


# ----------------------------------------------------------------------------- 4. full disks
def test_full_disk_render_keeps_the_complete_frames(made):
    """``render --force`` over a complete sequence on a full disk: one line naming the EXR, the
    earlier frames intact, no temporary."""
    before = _snapshot(made / "exr")
    rc, _, err = _limited(4096, "render", str(made / "tiny.yaml"), "--out", str(made / "exr"), "--frames", "1:2",
                          "--force", *RES)
    _one_error(rc, err, made / "exr" / "tiny.0001.exr")
    after = _snapshot(made / "exr")
    assert {k: v for k, v in after.items() if k.endswith(".exr")} == {k: v for k, v in before.items()
                                                                      if k.endswith(".exr")}
    assert _temporaries(made / "exr") == []


def test_full_disk_preview_pngs(made, tmp_path):
    """PNG previews on a full disk: one line (not Mitsuba's traceback) naming the PNG, and no PNG
    at all (not one cut short at a final path, which Mitsuba's stream leaves without an error)."""
    out = tmp_path / "preview"
    rc, _, err = _limited(64, "preview", str(made / "exr"), "-o", str(out))
    _one_error(rc, err, out / "tiny.0001.png")
    assert not out.exists() or list(out.iterdir()) == []


def test_full_disk_preview_movie(made, tmp_path):
    """``preview --movie`` on a full disk: one line naming the movie (not its temporary name)."""
    movie = tmp_path / "review.mp4"
    rc, _, err = _limited(64, "preview", str(made / "exr"), "--movie", str(movie))
    _one_error(rc, err, movie)
    assert list(tmp_path.iterdir()) == []


def test_full_disk_simulate_keeps_the_complete_npz(made):
    """``simulate`` over a complete .npz on a full disk: one line, the old file intact, neither its
    temporary nor its scratch folder left."""
    out = made / "sim" / "out.npz"
    before = out.read_bytes()
    rc, _, err = _limited(4096, "simulate", str(made / "tiny.yaml"), "--frames", "1:4", "--leaves", "400",
                          "-o", str(out))
    _one_error(rc, err, out)
    assert out.read_bytes() == before and sorted(p.name for p in out.parent.iterdir()) == ["out.npz"]


def test_full_disk_stitch_and_cache_keep_the_complete_cache(made):
    """``cache --stitch`` and ``cache --force`` on a full disk: one line naming the layer (not
    pxr's traceback), no temporary. The stitch leaves the complete root as it was; the cache
    leaves the complete clip layers and textures as they were (the root it removes on purpose
    before rewriting a chunk, with the clips' manifest: a root never points at a layer written
    after it)."""
    cache = made / "cache"
    before = _snapshot(cache)
    rc, _, err = _limited(1024, "cache", "--stitch", str(cache))
    line = _one_error(rc, err, cache)
    assert line.split(": ")[2].endswith((".usdc", ".usda")), line
    assert _snapshot(cache) == before and _temporaries(cache) == []
    rc, _, err = _limited(2048, "cache", str(made / "tiny.yaml"), "--leaves", "400", "--out", str(cache),
                          "--frames", "1:4", "--force")
    _one_error(rc, err, cache / "clips" / "tiny.leaves.0001-0004.usdc")
    after = _snapshot(cache)
    kept = [k for k in before if k.startswith("textures") or ".leaves." in k]       # clip layers, textures
    assert kept and all(after[k] == before[k] for k in kept)
    assert _temporaries(cache) == []


def test_full_disk_farm_bundle(made, tmp_path):
    """The farm bundle's templates (JSON/YAML) on a full disk: one line naming the file."""
    bundle = tmp_path / "bundle"
    rc, _, err = _limited(64, "farm", "openjd", str(made / "tiny.yaml"), "-o", str(bundle))
    _one_error(rc, err, bundle)
    assert _temporaries(tmp_path) == []


def _mount_tmpfs(where: Path, size: str) -> bool:
    where.mkdir()
    try:
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                           capture_output=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def test_a_really_full_disk(made, tmp_path):
    """A real ENOSPC on a 256 KiB tmpfs (skipped where the tests may not mount one): ``simulate``
    whose scratch arrays do not fit is one line (its memory maps are allocated first; a mapped
    page the disk cannot hold would kill it with SIGBUS, leaving its scratch folder), and PNG
    previews that do not all fit are one line, every PNG at a final path whole (no 0-byte one)."""
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "256k"):
        pytest.skip("cannot mount a tmpfs here (needs root); the RLIMIT_FSIZE tests cover the writers")
    try:
        rc, _, err = leafpipe("simulate", str(made / "tiny.yaml"), "--frames", "1:4", "--leaves", "20000",
                              "-o", str(disk / "big.npz"))
        _one_error(rc, err, disk / "big.npz")
        assert list(disk.iterdir()) == []
        (disk / "filler").write_bytes(os.urandom(256 * 1024 - 8192))     # the disk nearly full
        rc, _, err = leafpipe("preview", str(made / "exr"), "-o", str(disk / "p"))
        _one_error(rc, err, disk / "p")
        from PIL import Image

        for png in (disk / "p").iterdir():       # the previews that fitted are whole (not 0 bytes)
            with Image.open(png) as im:
                im.load()
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True, timeout=30)


# ----------------------------------------------------------------------------- 8. small contracts
def test_two_frame_placeholders_are_refused(shot_file, tmp_path):
    """``outputs.exr.path`` with two runs of ``#`` (``v####/shot.####.exr``) would write a literal
    ``v####`` folder: ``validate`` refuses it in one located line, exit 2; so does ``render --out``
    with a ``#`` in the folder, before any folder is made."""
    shot = shot_file(MINIMAL_SHOT + 'outputs:\n  exr: {path: "renders/v####/{shot}.####.exr"}\n')
    line = refused("validate", str(shot))
    assert line.startswith(f"leafpipe: {shot}:") and ": outputs.exr.path: " in line and "2 runs of '#'" in line, line
    line = refused("render", str(shot_file(MINIMAL_SHOT, "ok.yaml")), "--out", str(tmp_path / "v##"),
                   "--frames", "1", *RES)
    assert "2 runs of '#'" in line and not (tmp_path / "v##").exists(), line


def test_a_png_texture_over_pillow_limit_is_refused_without_warnings(tmp_path):
    """A 10000 x 9000 PNG (just over Pillow's 89.5 Mpx warning limit, under its 179 Mpx error):
    one located line from its header, no DecompressionBombWarning, no pixel decoded."""
    from PIL import Image

    Image.new("1", (10000, 9000)).save(tmp_path / "scan.png")       # 1-bit: 11 MB to make, 11 kB on disk
    shot = tmp_path / "s.yaml"
    shot.write_text(MINIMAL_SHOT.replace("  count: 50\n", "  count: 50\n  species: [{name: oak, textures: "
                                         "{albedo: scan.png}}]\n"))
    line = refused("validate", str(shot))
    assert "leaves.species[0].textures.albedo" in line and "10000x9000" in line, line


@pytest.mark.parametrize("command", ["simulate", "flipbook", "preview --movie", "preview -o", "render", "cache"])
def test_an_output_under_a_file_is_one_clear_line(made, tmp_path, command):
    """An output whose folder is a file: ``leafpipe: error: cannot write OUT: DIR is a file``, exit 1
    (a run-time failure, as when the write itself finds it), before any work (not "File exists: DIR")."""
    blocker = tmp_path / "notes.txt"
    blocker.write_text("a file where a folder was meant\n")
    shot, exr = str(made / "tiny.yaml"), str(made / "exr")
    out, argv = {
        "simulate": (blocker / "s.npz", ["simulate", shot, "--frames", "1:2", "-o", str(blocker / "s.npz")]),
        "flipbook": (blocker / "f.mp4", ["flipbook", shot, *RES, "-o", str(blocker / "f.mp4")]),
        "preview --movie": (blocker / "m.mp4", ["preview", exr, "--movie", str(blocker / "m.mp4")]),
        "preview -o": (blocker / "p" / "contact_sheet.png", ["preview", exr, "-o", str(blocker / "p")]),
        "render": (blocker / "r" / "tiny.0001.exr", ["render", shot, *RES, "--frames", "1", "--out", str(blocker / "r")]),
        "cache": (blocker / "c" / "leafpipe_cache.json", ["cache", shot, "--frames", "1", "--out", str(blocker / "c")]),
    }[command]
    rc, _, err = leafpipe(*argv)
    assert (rc, err) == (1, f"leafpipe: error: cannot write {out}: {blocker} is a file\n")
    assert blocker.read_text() == "a file where a folder was meant\n"


@pytest.mark.parametrize("where", ["a directory", "a folder refusing files"])
def test_flipbook_checks_its_destination_before_rendering(made, tmp_path, where):
    """``flipbook -o`` where no movie can be written (a directory of that name; a folder that
    refuses new files: read-only for a user, /proc for root) is refused before the first frame is
    rendered, in one line, exit 1 -- not after rendering every frame."""
    if where == "a directory":
        out = tmp_path / "review.mp4"
        out.mkdir()
    elif os.geteuid() != 0:
        (tmp_path / "ro").mkdir(mode=0o500)
        out = tmp_path / "ro" / "review.mp4"
    elif Path("/proc/self").is_dir():
        out = Path("/proc/review.mp4")
    else:
        pytest.skip("no folder refuses root here")
    rc, _, err = leafpipe("flipbook", str(made / "tiny.yaml"), *RES, "-o", str(out))
    assert rc == 1 and err.count("\n") == 1 and err.startswith(f"leafpipe: error: cannot write {out}: "), err
    assert "frame" not in err
