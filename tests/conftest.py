"""Shared fixtures: the backend is chosen once per session (LLVM always; CUDA when present)."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"
warnings.filterwarnings("ignore", module="colour")





def _cuda_available() -> bool:
    try:
        import drjit as dr

        return bool(dr.has_backend(dr.JitBackend.CUDA))
    except Exception:
        return False


@pytest.fixture(scope="session")
def llvm():
    """The LLVM backend (the default for every test)."""
    from leafpipe.backend import init_backend

    return init_backend("llvm")


BACKEND_PARAMS = [pytest.param("llvm", id="llvm"),
                  pytest.param("cuda", id="cuda", marks=pytest.mark.cuda)]


@pytest.fixture(params=BACKEND_PARAMS)
def backend_name(request):
    """Parametrize a test over backends: LLVM always, CUDA only where a GPU is present."""
    if request.param == "cuda" and not _cuda_available():
        pytest.skip("CUDA backend not available on this machine")
    from leafpipe import backend

    before = backend._current
    backend.init_backend(request.param)
    yield request.param
    if before is not None:               # restore; a GPU machine without libLLVM never had LLVM
        backend.init_backend(before.name)


@pytest.fixture
def shot_file(tmp_path):
    """Write a shot YAML text into a temporary file and return its path."""

    def write(text: str, name: str = "shot.yaml") -> Path:
        p = tmp_path / name
        p.write_text(text)
        return p

    return write


MINIMAL_SHOT = """\
version: 1
name: tiny
seed: 3
frames: {start: 1, end: 4, fps: 24}
leaves:
  count: 50
emitters:
  - {name: tree, center: [0, 3, 0], radii: [1, 0.5, 1]}
"""


def leafpipe(*args, cwd=None):
    """``python -m leafpipe ARGS`` as a user runs it (warnings shown): (status, stdout, stderr)."""
    r = subprocess.run([sys.executable, "-W", "default", "-m", "leafpipe", *args], capture_output=True,
                       text=True, cwd=cwd, timeout=120)
    return r.returncode, r.stdout, r.stderr


def refused(*args) -> str:
    """The one line of a refusal: exit 2, one ``leafpipe: ...`` line, no traceback or warning."""
    rc, out, err = leafpipe(*args)
    assert rc == 2, (rc, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("leafpipe: "), err
    assert "Traceback" not in err and "Warning" not in err
    return lines[0]
