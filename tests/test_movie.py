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


def _tags(path) -> dict:
    """What a review tool reads of the movie, read back with PyAV: the video stream's colour tags
    (as FFmpeg's names), the timecode of the video stream and of the timecode (tmcd) track, and
    the frame number that track's one sample holds (a 32-bit big-endian frame count)."""
    import av

    with av.open(str(path)) as c:
        v = c.streams.video[0]
        cc = v.codec_context
        data = [s for s in c.streams if s.type == "data"]
        out = {"primaries": cc.color_primaries, "trc": cc.color_trc, "matrix": cc.colorspace,
               "range": cc.color_range, "timecode": v.metadata.get("timecode"),
               "tmcd": [(s.metadata.get("handler_name"), s.metadata.get("timecode")) for s in data]}
        out["tmcd_frame"] = next((int.from_bytes(bytes(p), "big") for p in c.demux(data[0]) if p.size), None) \
            if data else None
    return out


# BT.709 in H.273 / FFmpeg numbering: primaries 1, transfer 1, matrix 1; range 1 = limited ("tv")
BT709_TAGS = {"primaries": 1, "trc": 1, "matrix": 1, "range": 1}


def _assert_review_tags(path, first_frame: int, tc: str) -> None:
    tags = _tags(path)
    assert {k: int(tags[k]) for k in BT709_TAGS} == BT709_TAGS, tags
    assert tags["timecode"] == tc and tags["tmcd"] == [("TimeCodeHandler", tc)], tags
    assert tags["tmcd_frame"] == first_frame, tags


@pytest.mark.parametrize("frame,fps,tc", [
    (1001, Fraction(24), "00:00:41:17"), (1001, Fraction(24000, 1001), "00:00:41:17"),
    (0, Fraction(25), "00:00:00:00"), (90000, Fraction(25), "01:00:00:00"),
    (86400 * 24 + 5, Fraction(24), "00:00:00:05"),
    (3 * 3600 * 30 + 59 * 60 * 30 + 59 * 30 + 29, Fraction(30000, 1001), "03:59:59:29")])
def test_timecode_of_a_frame(frame, fps, tc):
    """Non-drop SMPTE timecode of a frame number at the nominal rate (typed in: 1001 = 41 x 24 + 17)."""
    from leafpipe.render.outputs.movie import timecode

    assert timecode(frame, fps) == tc


def test_movie_is_bt709_with_a_timecode_track_and_the_bt709_matrix(tmp_path):
    """MovieWriter: the BT.709 tags and a tmcd track at the first frame (1001 at 24 fps:
    00:00:41:17), and the pixels really are BT.709 Y'CbCr: a flat pure red decodes to the
    closed form Y' = 16 + 219 Kr, Cb = 128 - 112 Kr / (1 - Kb), Cr = 240 with Kr = 0.2126,
    Kb = 0.0722 (BT.601's Kr = 0.299 would give Y' 81)."""
    import av

    from leafpipe.render.outputs.movie import MovieWriter

    path = tmp_path / "m.mp4"
    red = np.zeros((32, 64, 3), np.uint8)
    red[..., 0] = 255
    with MovieWriter(path, Fraction(24), first_frame=1001) as movie:
        for _ in range(3):
            movie.add(red)
    _assert_review_tags(path, 1001, "00:00:41:17")
    kr, kb = 0.2126, 0.0722
    with av.open(str(path)) as c:
        f = next(c.decode(video=0))
        y, cb, cr = (np.frombuffer(f.planes[i], np.uint8).reshape(-1, f.planes[i].line_size)[:, :w].astype(float)
                     for i, w in ((0, 64), (1, 32), (2, 32)))
    assert abs(y.mean() - (16 + 219 * kr)) < 1.5, y.mean()
    assert abs(cb.mean() - (128 - 112 * kr / (1 - kb))) < 1.5 and abs(cr.mean() - 240) < 1.5, (cb.mean(), cr.mean())


def test_preview_movie_of_exrs_is_tagged_and_timed_from_the_first_frame(tmp_path, capsys):
    """``preview --movie`` of an EXR sequence starting at frame 1001 at 24 fps (written with the
    project's EXR writer): BT.709 tags and a timecode of 00:00:41:17."""
    from leafpipe.cli import main
    from leafpipe.render.outputs.exr import write_exr

    rgb = {c: np.full((18, 32), v, np.float32) for c, v in zip("RGB", (0.2, 0.1, 0.05), strict=True)}
    for f in (1001, 1002):
        write_exr(tmp_path / "exr" / f"s.{f}.exr", rgb, header={"leafpipe/frame": f, "framesPerSecond": Fraction(24)})
    assert main(["preview", str(tmp_path / "exr"), "--movie", str(tmp_path / "m.mp4")]) == 0
    _assert_review_tags(tmp_path / "m.mp4", 1001, "00:00:41:17")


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
    _assert_review_tags(tmp_path / "f.mp4", 1002, "00:00:41:18")       # its first frame, 1002 = 41 x 24 + 18
    assert frames[0].shape == (36, 64, 3)
    # the label box: black with white text at the bottom left; the picture above it is sky, not black
    box = frames[0][-8:, :20].astype(int)
    assert box.min() < 40 and box.max() > 200
    assert frames[0][:8].mean() > 20


@pytest.mark.slow
def test_preview_movie_matches_the_pngs(tmp_path):
    """The movie made from rendered EXRs shows the same pictures as the PNG previews, re-encoded
    for the Rec.709 display its tags name (the PNGs' sRGB decoded with colour-science, BT.1886's
    inverse EOTF applied: the ACES view's tone scale is the same for both displays), within the
    H.264 encoding error, compared on 4x4 block means (4:2:0 chroma and the encoder smear single
    noisy pixels), away from the burnt-in label."""
    import colour
    from PIL import Image

    shot = tmp_path / "s.yaml"
    shot.write_text(TINY)
    out = tmp_path / "r"
    _leafpipe("render", str(shot), "--res", "64x36", "--spp", "2", "--out", str(out), "-D", "render.aov_spp=1")
    _leafpipe("preview", str(out), "-o", str(tmp_path / "p"), "--movie", str(tmp_path / "m.mp4"))
    codec, rate, frames = _decode(tmp_path / "m.mp4")
    assert len(frames) == 4 and rate == Fraction(24000, 1001)
    for k, f in enumerate(range(1001, 1005)):
        png = np.asarray(Image.open(tmp_path / "p" / f"tiny.{f}.png").convert("RGB")) / 255.0
        png = 255.0 * colour.cctf_encoding(colour.cctf_decoding(png, function="sRGB"), function="ITU-R BT.1886")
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
