"""Review movies: `leafpipe flipbook` and `leafpipe preview --movie`, decoded back with PyAV."""

from __future__ import annotations

import subprocess
import sys
from fractions import Fraction

import numpy as np
import pytest

TINY = """\
version: 1
name: tiny
seed: 3
frames: {start: 1001, end: 1004, fps: 24000/1001}
leaves: {count: 200}
emitters:
  - {name: tree, center: [0, 3, 0], radii: [1, 0.5, 1]}
camera: {position: [0.0, 1.7, 9.5], target: [0.0, 2.6, -2.5]}
"""


def _decode(path):
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
        return s.codec_context.name, Fraction(s.average_rate), frames


def _leafpipe(*args, cwd=None):
    r = subprocess.run([sys.executable, "-W", "error::DeprecationWarning:leafpipe", "-m", "leafpipe", *args],
                       capture_output=True, text=True, timeout=300, cwd=cwd)
    assert r.returncode == 0, r.stderr
    return r


def test_flipbook_one_movie_frame_per_shot_frame_with_the_number_burnt_in(tmp_path):
    shot = tmp_path / "s.yaml"
    shot.write_text(TINY)
    _leafpipe("flipbook", str(shot), "--res", "64x36", "--frames", "1002-1004", "-o", str(tmp_path / "f.mp4"))
    codec, rate, frames = _decode(tmp_path / "f.mp4")
    assert codec == "h264" and rate == Fraction(24000, 1001) and len(frames) == 3
    assert frames[0].shape == (36, 64, 3)
    # the label box: black with white text at the bottom left; the picture above it is sky, not black
    box = frames[0][-8:, :20].astype(int)
    assert box.min() < 40 and box.max() > 200
    assert frames[0][:8].mean() > 20


@pytest.mark.slow
def test_preview_movie_matches_the_pngs(tmp_path):
    """The movie made from rendered EXRs shows the same pictures as the PNG previews (within the
    H.264 encoding error, compared on 4x4 block means: 4:2:0 chroma and the encoder smear single
    noisy pixels), away from the burnt-in label."""
    from PIL import Image

    shot = tmp_path / "s.yaml"
    shot.write_text(TINY)
    out = tmp_path / "r"
    _leafpipe("render", str(shot), "--res", "64x36", "--spp", "2", "--out", str(out), "-D", "render.aov_spp=1")
    _leafpipe("preview", str(out), "-o", str(tmp_path / "p"), "--movie", str(tmp_path / "m.mp4"))
    codec, rate, frames = _decode(tmp_path / "m.mp4")
    assert len(frames) == 4 and rate == Fraction(24000, 1001)
    for k, f in enumerate(range(1001, 1005)):
        png = np.asarray(Image.open(tmp_path / "p" / f"tiny.{f}.png").convert("RGB")).astype(float)
        def blocks(a):                                   # the 12 rows above the label box, 4x4 means
            return a[:12].reshape(3, 4, 16, 4, 3).mean(axis=(1, 3))
        diff = np.abs(blocks(frames[k].astype(float)) - blocks(png))
        assert diff.mean() < 4.0, (f, diff.mean())                  # crf 18: a few code values


def test_bad_movie_names_exit_2(tmp_path):
    shot = tmp_path / "s.yaml"
    shot.write_text(TINY)
    r = subprocess.run([sys.executable, "-m", "leafpipe", "flipbook", str(shot), "-o", str(tmp_path / "f.avi")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "expected an .mp4 file" in r.stderr
    assert not (tmp_path / "f.avi").exists()
