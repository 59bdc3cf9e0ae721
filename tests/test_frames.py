"""Frame specs, rational rates and #### paths."""

from fractions import Fraction

import pytest

from leafpipe.errors import InputError
from leafpipe.frames import chunks, format_frame_spec, frame_path, frame_time, parse_fps, parse_frame_spec


def test_spec_grammar():
    assert parse_frame_spec("1001:1010x3,1020") == [1001, 1004, 1007, 1010, 1020]
    assert parse_frame_spec("5,3,3:4") == [3, 4, 5]
    assert format_frame_spec([1, 2, 3, 7, 9, 10]) == "1:3,7,9:10"


@pytest.mark.parametrize("bad", ["", "a", "1:2:3", "5:1", "1:4x0"])
def test_bad_specs(bad):
    with pytest.raises(InputError, match="--frames"):
        parse_frame_spec(bad)


def test_out_of_range():
    with pytest.raises(InputError, match="frame 1200 is outside the shot's range 1001:1100"):
        parse_frame_spec("1099:1100,1200", lo=1001, hi=1100)


def test_paths_and_time():
    assert frame_path("r/garden.####.exr", 1001) == "r/garden.1001.exr"
    assert frame_path("r/garden.#.exr", 7) == "r/garden.7.exr"
    for bad in ("nohash.exr", "x##.y.#####.exr"):      # none, or a second run (it became a literal folder)
        with pytest.raises(InputError):
            frame_path(bad, 1)
    fps = parse_fps("24000/1001")
    assert fps == Fraction(24000, 1001)
    assert frame_time(1025, 1001, fps) == float(Fraction(24 * 1001, 24000))
    assert frame_time(1001, 1001, Fraction(24), 0.5) == pytest.approx(1 / 48)
    assert [len(c) for c in chunks(list(range(10)), 4)] == [4, 4, 2]
    assert chunks([1, 2, 3, 7, 8, 10], 2) == [[1, 2], [3], [7, 8], [10]]     # never across a gap
    assert chunks([5, 1, 2, 3]) == [[1, 2, 3], [5]]
    assert format_frame_spec([1, 2, 3, 7], range_sep="-") == "1-3,7"


@pytest.mark.parametrize("usd, dash, frames", [
    ("1001:1010", "1001-1010", list(range(1001, 1011))),
    ("1001:1010x2", "1001-1010x2", [1001, 1003, 1005, 1007, 1009]),
    ("1001:1010x3,1020", "1001-1010x3,1020", [1001, 1004, 1007, 1010, 1020]),
    ("7", "7", [7]),
    ("-3:-1,4", "-3--1,4", [-3, -2, -1, 4]),
])
def test_both_grammars_mean_the_same_frames(usd, dash, frames):
    """USD's ``A:BxS`` and the dash grammar of Deadline/Nuke/fileseq ``A-BxS`` give the same frames,
    also mixed in one list."""
    assert parse_frame_spec(usd) == frames
    assert parse_frame_spec(dash) == frames
    assert parse_frame_spec(f"{usd},{dash}") == frames


@pytest.mark.parametrize("bad, message", [
    ("1001-1010x1.5", "stride must be a whole number >= 1 in '1001-1010x1.5'"),
    ("1001:1010x0", "stride must be a whole number >= 1 in '1001:1010x0'"),
    ("1010-1001", "range '1010-1001' is empty"),
    ("1010:1001", "range '1010:1001' is empty"),
    ("1-10y2", "use 'x' for a stride"),
    ("1001,,1002", "empty item"),
    ("1.5", "whole numbers"),
])
def test_refused_specs_name_the_item(bad, message):
    with pytest.raises(InputError, match=f"^--frames: .*{message.replace('.', '[.]')}"):
        parse_frame_spec(bad)


@pytest.mark.slow
def test_cli_accepts_dash_ranges(tmp_path):
    """`farm plan` (and every --frames) reads the dash grammar the same as the USD one."""
    import subprocess
    import sys

    from conftest import SCENES

    out = {}
    for spec in ("1001-1010x3", "1001:1010x3"):
        r = subprocess.run([sys.executable, "-m", "leafpipe", "farm", "plan", str(SCENES / "default.yaml"),
                            "--frames", spec, "--chunk-size", "2"], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        out[spec] = r.stdout.split()
    assert out["1001-1010x3"] == out["1001:1010x3"] == ["1001", "1004", "1007", "1010"]
