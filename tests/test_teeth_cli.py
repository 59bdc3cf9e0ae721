"""Command-line promises of the README, checked from the outside (subprocesses where a process
boundary matters) against expectations typed in here: farm chunks from the frame spec, `docs
--check`, Ctrl-C and SIGTERM for cache, simulate and preview, asset files in the config hash, and
`validate` refusing a file it cannot read.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, leafpipe
from leafpipe.cli import main

BIN = Path(sys.executable).parent
SHOT = """\
version: 1
name: tiny
seed: 3
frames: {start: 1001, end: 1010, fps: 24}
leaves:
  count: 60
emitters:
  - {name: tree, center: [0, 3, 0], radii: [1, 0.5, 1]}
camera: {position: [0.0, 1.7, 9.5], target: [0.0, 2.6, -2.5]}
render:
  motion_blur: {shutter_deg: 0}
  denoise: false
"""
# 1001:1010 in chunks of 4, written out from the frame spec as OpenJD's CONTIGUOUS chunking splits a
# range (as even as they can be, the longer chunks first): 1001-1004, 1005-1007, 1008-1010.
CHUNKS = [[1001, 1002, 1003, 1004], [1005, 1006, 1007], [1008, 1009, 1010]]


# ----------------------------------------------------------------------------------- farm chunks
def test_farm_plan_prints_the_chunks_of_the_spec(tmp_path, capsys):
    shot = tmp_path / "shot.yaml"
    shot.write_text(SHOT)
    assert main(["farm", "plan", str(shot), "--chunk-size", "4"]) == 0
    assert capsys.readouterr().out.split() == ["1001:1004", "1005:1007", "1008:1010"]
    assert main(["farm", "plan", str(shot), "--frames", "1001-1010", "--chunk-size", "4"]) == 0
    assert capsys.readouterr().out.split() == ["1001:1004", "1005:1007", "1008:1010"]
    assert main(["farm", "plan", str(shot), "--frames", "1001:1003,1005:1010", "--chunk-size", "4"]) == 0
    assert capsys.readouterr().out.split() == ["1001:1003", "1005:1007", "1008:1010"]


def _bundle_chunks(tmp_path, frames: str, size: int) -> dict[str, list[str]]:
    """The --chunk values `openjd run` of the bundle (farm_scripts/run_local.sh) hands each task,
    by stage, recorded by a stand-in leafpipe."""
    shot = tmp_path / "shot.yaml"
    shot.write_text(SHOT.replace("end: 1010", "end: 1012"))
    exe, calls = tmp_path / "fake_leafpipe", tmp_path / "calls.jsonl"
    exe.write_text(f"#!{sys.executable}\nimport json, sys\n"
                   f"open({str(calls)!r}, 'a').write(json.dumps(sys.argv[1:]) + '\\n')\n")
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    bundle = tmp_path / "bundle"
    assert main(["farm", "openjd", str(shot), "--frames", frames, "--chunk-size", str(size), "-o", str(bundle),
                 "--output-dir", str(tmp_path / "out"), "--leafpipe-exe", str(exe)]) == 0
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
           "LEAFPIPE": str(BIN / "leafpipe"), "OPENJD": str(BIN / "openjd")}
    r = subprocess.run([str(ROOT / "farm_scripts" / "run_local.sh"), str(bundle)], env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    out: dict[str, list[str]] = {}
    for a in (json.loads(line) for line in calls.read_text().splitlines()):
        if a[:2] == ["farm", "task"]:
            out.setdefault(a[2], []).extend(x.split("=", 1)[1] for x in a if x.startswith("--chunk="))
    return out


def test_bundle_runs_the_chunks_of_the_spec(tmp_path):
    """1001:1012 in chunks of 4: Cache and Render each get 1001-1004, 1005-1008, 1009-1012 (what
    `farm plan` prints), Stitch the whole range."""
    got = _bundle_chunks(tmp_path, "1001:1012", 4)
    assert got["cache"] == got["render"] == ["1001-1004", "1005-1008", "1009-1012"]
    assert got["stitch"] == ["1001-1012"]


def test_farm_plan_is_what_the_bundle_runs(tmp_path, capsys):
    got = _bundle_chunks(tmp_path, "1001:1010", 4)
    capsys.readouterr()
    assert main(["farm", "plan", str(tmp_path / "shot.yaml"), "--frames", "1001:1010", "--chunk-size", "4"]) == 0
    plan = [c.replace(":", "-") for c in capsys.readouterr().out.split()]
    assert got["render"] == plan, (got["render"], plan)


def _task_log(log: Path) -> list[dict]:
    return [json.loads(s) for s in log.read_text().splitlines() if s.startswith("{")]


@pytest.mark.slow
def test_farm_tasks_write_exactly_their_chunks_frames(tmp_path):
    """The real `farm task` of the last render chunk (1009-1010) and the middle cache chunk
    (1005-1008): the command it runs names those frames, and the files it writes hold exactly them."""
    from pxr import Usd

    shot = tmp_path / "shot.yaml"
    shot.write_text(SHOT)
    render_dir, cache_dir, logs = tmp_path / "render", tmp_path / "cache", tmp_path / "logs"
    assert main(["farm", "task", "render", f"--shot={shot}", f"--out={render_dir}", "--chunk=1009-1010",
                 "--overrides=--res 16x9 --spp 1", f"--log={logs / 'render.log'}"]) == 0
    start = _task_log(logs / "render.log")[0]
    assert "--frames=1009:1010" in start["argv"], start
    assert sorted(p.name for p in render_dir.glob("*.exr")) == ["tiny.1009.exr", "tiny.1010.exr"]
    assert main(["farm", "task", "cache", f"--shot={shot}", f"--out={cache_dir}", "--chunk=1005-1008",
                 "--overrides=--res 16x9 --spp 1", f"--log={logs / 'cache.log'}"]) == 0
    assert "--frames=1005:1008" in _task_log(logs / "cache.log")[0]["argv"]
    (clip,) = sorted((cache_dir / "clips").glob("tiny.leaves.*.usd*"))
    assert clip.name.split(".")[2] == "1005-1008"           # named by its first and last frame
    stage = Usd.Stage.Open(str(clip))
    times = stage.GetPrimAtPath("/World/Leaves").GetAttribute("positions").GetTimeSamples()
    assert times == [1005.0, 1006.0, 1007.0, 1008.0]
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1005.0, 1008.0)


# ----------------------------------------------------------------------------------- docs --check
def test_docs_check_passes_on_the_repo_and_fails_on_a_stale_copy(tmp_path):
    rc, out, err = leafpipe("docs", "--check", cwd=ROOT)
    assert rc == 0, err
    assert "up to date" in out
    stale = tmp_path / "config-reference.md"
    text = (ROOT / "docs" / "config-reference.md").read_text()
    stale.write_text(text.replace("| `leaves.count` |", "| `leaves.count` (old) |", 1))
    before = stale.read_bytes()
    rc, out, err = leafpipe("docs", "--check", "--out", str(stale))
    assert rc != 0
    last = err.strip().splitlines()[-1]
    assert last.startswith("leafpipe: ") and str(stale) in last and "out of date" in last, err
    assert "Traceback" not in err
    assert stale.read_bytes() == before                                    # --check never writes
    rc, _, err = leafpipe("docs", "--check", "--out", str(tmp_path / "missing.md"))
    assert rc != 0 and "missing.md" in err.strip().splitlines()[-1]
    assert not (tmp_path / "missing.md").exists()


# ----------------------------------------------------------------------------------- Ctrl-C, SIGTERM
def _interrupt(argv, out_dir: Path, ready, sig) -> tuple[int, str]:
    """Start ``leafpipe ARGV``, wait until ``ready()`` (work under way), send ``sig``; (status, stderr)."""
    proc = subprocess.Popen([sys.executable, "-m", "leafpipe", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None and not ready():
        time.sleep(0.005)
    assert proc.poll() is None, "finished before the signal: make the work longer"
    proc.send_signal(sig)
    err = proc.communicate(timeout=120)[1]
    return proc.returncode, err


def _temps(d: Path) -> list[str]:
    return [str(p) for p in d.rglob("*") if ".tmp-" in p.name] if d.exists() else []


SIGNALS = [pytest.param(signal.SIGINT, 130, "leafpipe: interrupted", id="SIGINT"),
           pytest.param(signal.SIGTERM, 143, "leafpipe: terminated (SIGTERM)", id="SIGTERM")]


@pytest.fixture
def long_shot(tmp_path):
    """A shot with enough work to interrupt: 3000 leaves, 400 frames."""
    shot = tmp_path / "long.yaml"
    shot.write_text(SHOT.replace("end: 1010", "end: 1400").replace("count: 60", "count: 3000"))
    return shot


@pytest.mark.parametrize("sig, status, line", SIGNALS)
def test_simulate_interrupted_leaves_nothing(long_shot, tmp_path, sig, status, line):
    out = tmp_path / "o" / "sim.npz"
    rc, err = _interrupt(["simulate", str(long_shot), "-o", str(out)], out.parent,
                         lambda: bool(_temps(out.parent)), sig)
    assert rc == status, err
    assert err.strip().splitlines()[-1].startswith(line), err
    assert not _temps(out.parent) and not out.exists()


@pytest.mark.parametrize("sig, status, line", SIGNALS)
def test_cache_interrupted_leaves_nothing(long_shot, tmp_path, sig, status, line):
    from pxr import Sdf

    out = tmp_path / "c"
    rc, err = _interrupt(["cache", str(long_shot), "--out", str(out), "--frames", "1001:1400"], out,
                         lambda: any(".leaves." in t for t in _temps(out)), sig)
    assert rc == status, err
    assert err.strip().splitlines()[-1].startswith(line), err
    assert not _temps(out)
    assert not list((out / "clips").glob("tiny.leaves.*")) if (out / "clips").exists() else True
    for p in out.rglob("*.usd*"):                                  # anything at a final path is whole
        assert Sdf.Layer.OpenAsAnonymous(str(p)) is not None, p


@pytest.mark.parametrize("sig, status, line", SIGNALS)
def test_preview_interrupted_leaves_nothing(tmp_path, sig, status, line):
    import mitsuba as mi

    from leafpipe.render.outputs.exr import write_exr

    src, out = tmp_path / "r", tmp_path / "p"
    src.mkdir()
    rgb = np.random.default_rng(1).uniform(0, 1, (54, 96, 3)).astype(np.float32)
    for f in range(1001, 1401):
        write_exr(src / f"s.{f}.exr", {c: rgb[..., k] for k, c in enumerate("RGB")})
    rc, err = _interrupt(["preview", str(src), "-o", str(out)], out,
                         lambda: out.exists() and any(p.suffix == ".png" and not p.name.startswith(".")
                                                      for p in out.iterdir()), sig)
    assert rc == status, err
    assert err.strip().splitlines()[-1].startswith(line), err
    assert not _temps(out)
    pngs = sorted(out.glob("*.png"))
    assert 0 < len(pngs) < 401
    for p in pngs:                                                 # every final PNG is whole
        assert np.array(mi.Bitmap(str(p))).shape == (54, 96, 3) or p.name == "contact_sheet.png"


# ----------------------------------------------------------------------------------- asset hashes
ASSET_SHOT = """\
version: 1
name: assets
seed: 3
frames: {start: 1, end: 4, fps: 24}
leaves:
  count: 4
  species:
    - {name: maple, textures: {opacity: opacity.png}}
emitters:
  - {name: tree, from_mesh: {file: tree.obj}}
set:
  - {name: rock, file: rock.obj}
lighting: {type: envmap, envmap: sky.exr}
simulation: {dataset: motion.npz}
"""


def _asset_dir(d: Path) -> Path:
    from PIL import Image

    from leafpipe.render.outputs.exr import write_exr

    d.mkdir()
    (d / "shot.yaml").write_text(ASSET_SHOT)
    (d / "rock.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    cards = "".join(f"v {x} 2 0\nv {x + 0.1} 2 0\nv {x + 0.1} 2.1 0\nv {x} 2.1 0\n" for x in (0.0, 0.5, 1.0, 1.5))
    (d / "tree.obj").write_text(cards + "".join(f"f {4 * i + 1} {4 * i + 2} {4 * i + 3} {4 * i + 4}\n" for i in range(4)))
    Image.fromarray(np.full((16, 16), 200, np.uint8), mode="L").save(d / "opacity.png")
    sky = np.full((8, 16), 0.5, np.float32)
    write_exr(d / "sky.exr", {"R": sky, "G": sky, "B": sky})
    shutil.copy(ROOT / "dataset" / "motion_dataset.npz", d / "motion.npz")
    return d


def _config_hash(d: Path) -> str:
    from leafpipe.config import load_shot

    return load_shot(d / "shot.yaml").config_hash()


@pytest.mark.parametrize("asset", ["rock.obj", "tree.obj", "opacity.png", "sky.exr", "motion.npz"])
def test_a_changed_byte_of_an_asset_changes_the_config_hash(tmp_path, asset):
    """README: asset files (meshes, textures, envmap, dataset) are hashed into the config hash. Two
    copies of the same shot and assets hash alike; flipping one byte of one asset changes it."""
    a = _asset_dir(tmp_path / "a")
    same = tmp_path / "same"
    shutil.copytree(a, same)
    assert _config_hash(same) == _config_hash(a)
    changed = tmp_path / "changed"
    shutil.copytree(a, changed)
    data = bytearray((changed / asset).read_bytes())
    i = len(data) // 2
    if asset.endswith(".obj"):                    # a digit for a digit: the mesh stays valid
        i = next(k for k in range(len(data) // 2, len(data)) if chr(data[k]) in "0123456789")
        data[i] = ord("1") if data[i] != ord("1") else ord("2")
    else:
        data[i] ^= 0x01
    (changed / asset).write_bytes(bytes(data))
    assert _config_hash(changed) != _config_hash(a), asset


# ----------------------------------------------------------------------------------- validate
VALIDATE_SHOT = """\
version: 1
name: tiny
seed: 3
frames: {start: 1, end: 4, fps: 24}
leaves:
  count: 50
  species:
    - {name: maple, textures: {opacity: opacity.png}}
emitters:
  - {name: tree, center: [0, 3, 0], radii: [1, 0.5, 1]}
set:
  - {name: rock, file: rock.obj}
"""


def _validate_dir(d: Path) -> Path:
    from PIL import Image

    d.mkdir()
    (d / "shot.yaml").write_text(VALIDATE_SHOT)
    (d / "rock.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n")
    Image.fromarray(np.full((16, 16), 200, np.uint8), mode="L").save(d / "opacity.png")
    return d


def _chmod_denies_reading(d: Path) -> bool:
    """Whether chmod 000 keeps this user from reading a file (not for root)."""
    probe = d / "probe"
    probe.write_bytes(b"x")
    probe.chmod(0)
    try:
        probe.open("rb").close()
        return False
    except PermissionError:
        return True
    finally:
        probe.chmod(0o644)
        probe.unlink()


@pytest.mark.parametrize("how", ["directory", "chmod"])
def test_validate_refuses_a_file_it_cannot_read(tmp_path, how):
    """A set mesh or a leaf texture validate cannot read: exit 2, one located line naming the key
    and the file. Made unreadable by chmod 000 where that denies reading (not as root: skipped), or
    by a directory in the file's place, which no user, root included, can read as a file."""
    if how == "chmod" and not _chmod_denies_reading(tmp_path):
        pytest.skip("running as root: chmod 000 does not deny reading (the 'directory' case covers it)")
    good = _validate_dir(tmp_path / "good")
    rc, out, err = leafpipe("validate", str(good / "shot.yaml"))
    assert rc == 0, err                                           # readable: the shot passes
    for name, key in (("rock.obj", "set[0].file"), ("opacity.png", "leaves.species[0].textures.opacity")):
        d = tmp_path / name.replace(".", "_")
        shutil.copytree(good, d)
        if how == "chmod":
            (d / name).chmod(0)
        else:
            (d / name).unlink()
            (d / name).mkdir()
        rc, out, err = leafpipe("validate", str(d / "shot.yaml"))
        assert rc == 2, (name, rc, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, err
        assert lines[0].startswith(f"leafpipe: {d / 'shot.yaml'}:") and key in lines[0] and name in lines[0], lines[0]
