"""Backend check at start: a missing or unusable libLLVM is exit 2 with one line saying what to do."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import MINIMAL_SHOT


def _run(args, env_extra, tmp_path, tries: int = 1):
    env = dict(os.environ, **env_extra)
    for i in range(tries):
        try:
            return subprocess.run([sys.executable, "-m", "leafpipe", *args], capture_output=True, text=True,
                                  env=env, cwd=tmp_path, timeout=120)
        except subprocess.TimeoutExpired:
            if i == tries - 1:
                raise


def test_missing_libllvm_is_a_clear_error(tmp_path):
    shot = tmp_path / "s.yaml"
    shot.write_text(MINIMAL_SHOT)
    out = _run(["features", str(shot), "-o", str(tmp_path / "f.npz")],
               {"DRJIT_LIBLLVM_PATH": str(tmp_path / "libLLVM-missing.so")}, tmp_path)
    assert out.returncode == 2, out.stderr
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("leafpipe: backend llvm: Dr.Jit could not load libLLVM")
    assert "apt-get install libllvm19" in last
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "f.npz").exists()


@pytest.mark.skipif(not Path("/usr/lib/llvm-14/lib/libLLVM-14.so").exists(), reason="no LLVM 14 here")
def test_old_libllvm_is_refused(tmp_path):
    shot = tmp_path / "s.yaml"
    shot.write_text(MINIMAL_SHOT)
    # Dr.Jit's start-up with libLLVM 14 has hung (over 120 s) about once in ten full runs of the
    # suite on two loaded cores, while it refuses in about a second otherwise: one more try.
    out = _run(["features", str(shot), "-o", str(tmp_path / "f.npz")],
               {"DRJIT_LIBLLVM_PATH": "/usr/lib/llvm-14/lib/libLLVM-14.so"}, tmp_path, tries=2)
    assert out.returncode == 2, out.stderr
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith("leafpipe: backend llvm:") and "libllvm19" in last


def test_llvm_19_is_used(llvm):
    import drjit as dr

    assert tuple(dr.detail.llvm_version())[0] >= 19
    assert llvm.variant == "llvm_ad_rgb"


def test_unknown_backend(capsys, tmp_path):
    from leafpipe.cli import main

    shot = tmp_path / "s.yaml"
    shot.write_text(MINIMAL_SHOT)
    with pytest.raises(SystemExit) as e:
        main(["features", str(shot), "-o", str(tmp_path / "f.npz"), "--backend", "metal"])
    assert e.value.code == 2
    assert "invalid choice: 'metal'" in capsys.readouterr().err


def test_no_backend_at_import():
    code = ("import leafpipe, leafpipe.config, leafpipe.motion.features, leafpipe.rng, leafpipe.frames, sys;"
            "import leafpipe.backend as b; assert b._current is None;"
            "assert 'mitsuba' not in sys.modules, 'mitsuba imported at import time'")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
