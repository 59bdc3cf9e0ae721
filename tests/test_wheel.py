"""The wheel carries the dataset, and an installed leafpipe finds it without a checkout.

The wheel is built from a copy of the package sources (setuptools writes ``build/`` and
``*.egg-info`` next to the sources; the checkout stays clean) and unpacked into a temporary folder,
which is what installing a pure wheel amounts to. The unpacked package is then run by a fresh
interpreter started with ``-S`` (so no ``.pth`` file of the environment, such as the editable
install's one pointing at the checkout, is processed) whose ``sys.path`` is the unpacked wheel plus
the environment's site-packages (numpy, pydantic, ...), from a working directory outside the
checkout.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from conftest import ROOT

pytestmark = pytest.mark.slow

SOURCES = ("pyproject.toml", "README.md", "leafpipe", "dataset")
NPZ = "leafpipe/_dataset/motion_dataset.npz"


def _build_wheel(src: Path, out: Path) -> Path:
    """``pip wheel`` of ``src`` into ``out``: with the environment's setuptools when it has one,
    else in pip's isolated build environment (skips when that cannot be set up, e.g. offline)."""
    cmd = [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-w", str(out), "-q"]
    if importlib.util.find_spec("setuptools") is not None:
        cmd.append("--no-build-isolation")
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=src)
    if res.returncode != 0 and "--no-build-isolation" not in cmd:
        tail = (res.stderr.strip().splitlines() or ["?"])[-1]
        pytest.skip(f"no setuptools here and pip's isolated build failed: {tail}")
    assert res.returncode == 0, res.stderr
    wheels = list(out.glob("leafpipe-*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("src")
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy2(ROOT / name, src / name)
    return _build_wheel(src, tmp_path_factory.mktemp("dist"))


def _run_unpacked(site: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    """``python -S args`` with sys.path = [the unpacked wheel, the environment's site-packages]."""
    paths = [str(site)] + sorted({sysconfig.get_paths()[k] for k in ("purelib", "platlib")})
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["PYTHONPATH"] = os.pathsep.join(paths)
    return subprocess.run([sys.executable, "-S", *args], capture_output=True, text=True, cwd=cwd,
                          env=env, timeout=120)


def test_wheel_carries_dataset_and_card(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        assert NPZ in names
        assert "leafpipe/_dataset/README.md" in names
        assert zf.read(NPZ) == (ROOT / "dataset" / "motion_dataset.npz").read_bytes()
        assert not [n for n in names if n.startswith(("dataset/", "src/", "tests/"))]


def test_unpacked_wheel_finds_its_dataset(wheel, tmp_path):
    site = tmp_path / "site"
    with zipfile.ZipFile(wheel) as zf:
        zf.extractall(site)
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    probe = ("import json, leafpipe, leafpipe.motion.dataset as D; "
             "print(json.dumps([leafpipe.__file__, str(D.DEFAULT_PATH)]))")
    res = _run_unpacked(site, cwd, "-c", probe)
    assert res.returncode == 0, res.stderr
    init, default = (Path(p).resolve() for p in json.loads(res.stdout))
    assert init == (site / "leafpipe" / "__init__.py").resolve()           # not the checkout
    assert default == (site / NPZ).resolve()
    assert default.read_bytes() == (ROOT / "dataset" / "motion_dataset.npz").read_bytes()

    info = _run_unpacked(site, cwd, "-m", "leafpipe", "dataset", "info")
    assert info.returncode == 0, info.stderr
    described = json.loads(info.stdout)
    assert described["version"] == 1
    assert described["primitives"] == ["SD", "PT", "TC", "PF", "TH", "PS"]
