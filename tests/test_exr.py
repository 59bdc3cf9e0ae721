"""EXR writer: round trip through the real OpenEXR library, sanitising, atomicity, DWAA parts."""

import fractions
import os

import numpy as np
import OpenEXR
import pytest

from leafpipe import colour as colour_utils
from leafpipe.errors import LeafpipeError
from leafpipe.render.outputs import cryptomatte as cm
from leafpipe.render.outputs import exr

H, W = 12, 20
HALF = {"R", "G", "B", "A", "albedo.R", "albedo.G", "albedo.B"}
# Half stores 11 significant bits: relative error <= 2**-11 for normal values.
HALF_RTOL = 2.0 ** -11


def _channels(seed=0):
    rng = np.random.default_rng(seed)
    names = ["R", "G", "B", "A", "Z", "N.X", "N.Y", "N.Z", "albedo.R", "albedo.G", "albedo.B",
             "motion.X", "motion.Y"]
    chans = {n: rng.uniform(-2.0, 50.0, (H, W)).astype(np.float32) for n in names}
    pix = np.arange(H * W)
    _, ids = cm.name_hashes([f"leaf_{i}" for i in range(H * W)])
    ranked = cm.encode_layers(pix, ids, np.ones(H * W, np.float32), H * W)
    chans.update(cm.layer_channels("CryptoLeaf", ranked, W, H))
    return chans


def _check_round_trip(chans, back, half):
    assert set(back) == set(chans)
    for name, src in chans.items():
        got = back[name]
        assert got.shape == (H, W), name
        if name in half:
            assert got.dtype == np.float16, name
            np.testing.assert_allclose(got.astype(np.float64), src, rtol=HALF_RTOL, atol=1e-7,
                                       err_msg=name)
        else:
            assert got.dtype == np.float32, name
            np.testing.assert_array_equal(got.view(np.uint32), src.view(np.uint32), err_msg=name)


@pytest.mark.parametrize("compression", ["zip", "piz", "none"])
def test_round_trip_every_channel(tmp_path, compression):
    chans = _channels()
    path = tmp_path / "frame.1001.exr"
    stats = exr.write_exr(path, chans, half_channels=HALF, compression=compression)
    assert stats.nonfinite == {} and stats.half_overflow == {}
    assert stats.parts == [("", compression, sorted(chans))]
    assert os.path.getsize(path) == stats.bytes
    back, header = exr.read_exr(path)
    _check_round_trip(chans, back, HALF)
    expected = {"zip": OpenEXR.ZIP_COMPRESSION, "piz": OpenEXR.PIZ_COMPRESSION,
                "none": OpenEXR.NO_COMPRESSION}[compression]
    assert header["compression"] == expected


def test_channels_are_separate_with_pixel_types_in_file(tmp_path):
    # Read with the library directly (not our reader): names and pixel types as stored.
    chans = _channels()
    path = tmp_path / "f.exr"
    exr.write_exr(path, chans, half_channels=HALF)
    f = OpenEXR.File(str(path), separate_channels=True)
    types = {name: ch.type() for name, ch in f.channels().items()}
    assert set(types) == set(chans)
    for name, t in types.items():
        assert t == (OpenEXR.HALF if name in HALF else OpenEXR.FLOAT), name


def test_header_attributes_round_trip(tmp_path):
    w2c = np.arange(16, dtype=np.float64).reshape(4, 4) / 7.0
    w2n = np.eye(4) * 2.0
    md = cm.metadata("CryptoLeaf", cm.manifest(["leaf_a", "leaf_b"]))
    header = {"chromaticities": colour_utils.chromaticities("acescg"),
              "framesPerSecond": fractions.Fraction(24000, 1001),
              "leafpipe/shot": "sh010", "leafpipe/seed": 42, "leafpipe/exposure": 1.5,
              "leafpipe/command": ["leafpipe", "render", "shot.yaml"], **md}
    path = tmp_path / "h.exr"
    exr.write_exr(path, {"R": np.zeros((H, W), np.float32)}, header=header,
                  world_to_camera=w2c, world_to_ndc=w2n)
    _, h = exr.read_exr(path)
    np.testing.assert_allclose(h["chromaticities"], header["chromaticities"], rtol=1e-7)
    assert h["framesPerSecond"] == fractions.Fraction(24000, 1001)
    assert h["leafpipe/shot"] == "sh010" and h["leafpipe/seed"] == 42
    assert h["leafpipe/exposure"] == 1.5
    assert h["leafpipe/command"] == ["leafpipe", "render", "shot.yaml"]
    for k, v in md.items():
        assert h[k] == v
    for key, m in (("worldToCamera", w2c), ("worldToNDC", w2n)):
        assert h[key].dtype == np.float32 and h[key].shape == (4, 4)   # M44f
        np.testing.assert_allclose(h[key], m, rtol=1e-7)
    # framesPerSecond given as (num, den) is a rational too.
    exr.write_exr(path, {"R": np.zeros((H, W), np.float32)}, header={"framesPerSecond": (25, 1)})
    assert exr.read_exr(path)[1]["framesPerSecond"] == fractions.Fraction(25, 1)


def test_nan_inf_replaced_and_counted(tmp_path):
    r = np.ones((H, W), np.float32)
    r[0, :3] = np.nan
    r[1, 0] = np.inf
    z = np.ones((H, W), np.float32)
    z[2, 2] = -np.inf
    z[3, 3] = np.inf
    z[4, 4] = np.nan
    g = np.ones((H, W), np.float32)
    g[5, 5] = 1e6          # finite, but beyond half range
    path = tmp_path / "n.exr"
    stats = exr.write_exr(path, {"R": r, "Z": z, "G": g}, half_channels={"R", "G"})
    assert stats.nonfinite == {"R": 4, "Z": 3}
    assert stats.half_overflow == {"G": 1}
    back, _ = exr.read_exr(path)
    for arr in back.values():
        assert np.all(np.isfinite(arr))
    assert np.all(back["R"][0, :3] == 0) and back["R"][1, 0] == np.float16(65504)
    assert back["Z"][2, 2] == -np.finfo(np.float32).max and back["Z"][3, 3] == np.finfo(np.float32).max
    assert back["Z"][4, 4] == 0 and back["G"][5, 5] == np.float16(65504)
    assert np.isnan(r[0, 0])  # the caller's array is not modified


def _leftovers(directory):
    return [p.name for p in directory.iterdir()]


def test_failed_replace_leaves_nothing(tmp_path, monkeypatch):
    def boom(src, dst):
        raise OSError("disk full (simulated)")
    monkeypatch.setattr(exr.os, "replace", boom)
    with pytest.raises(LeafpipeError, match=r"cannot write .*x\.exr: disk full \(simulated\)"):   # one line, exit 1
        exr.write_exr(tmp_path / "x.exr", _channels(), half_channels=HALF)
    assert _leftovers(tmp_path) == []


def test_failure_mid_write_leaves_nothing_and_keeps_old_file(tmp_path, monkeypatch):
    path = tmp_path / "x.exr"
    path.write_bytes(b"previous frame")
    real_write = OpenEXR.File.write

    calls = []

    class Exploding:
        def __init__(self, fh):
            self.fh = fh

        def write(self, data):
            calls.append(len(data))
            if len(calls) > 2:
                raise RuntimeError("I/O error (simulated)")
            return self.fh.write(data)

        def tell(self):
            return self.fh.tell()

        def seek(self, *a):
            return self.fh.seek(*a)

    monkeypatch.setattr(OpenEXR.File, "write", lambda self, fh: real_write(self, Exploding(fh)))
    with pytest.raises(LeafpipeError, match="simulated"):
        exr.write_exr(path, _channels(), half_channels=HALF)
    assert len(calls) > 2          # the failure really happened part-way through
    assert sorted(_leftovers(tmp_path)) == ["x.exr"]
    assert path.read_bytes() == b"previous frame"


def test_bad_shape_rejected_before_writing(tmp_path):
    chans = _channels()
    chans["Z"] = np.zeros((H, W + 1), np.float32)
    with pytest.raises(ValueError, match="'Z' has shape"):
        exr.write_exr(tmp_path / "x.exr", chans)
    assert _leftovers(tmp_path) == []


def test_dwaa_beauty_part_lossy_aovs_exact(tmp_path):
    chans = _channels()
    rng = np.random.default_rng(1)
    for c in "RGB":  # a smooth-ish beauty large enough for DWAA to act on
        chans[c] = (rng.random((H, W)) * 4).astype(np.float32)
    path = tmp_path / "d.exr"
    stats = exr.write_exr(path, chans, half_channels=HALF, compression="dwaa")
    assert [(p, c) for p, c, _ in stats.parts] == [("rgba", "dwaa"), ("aovs", "zip")]
    assert stats.parts[0][2] == ["A", "B", "G", "R"]
    back, header = exr.read_exr(path)
    assert [(p, c) for p, c, _ in header["parts"]] == [("rgba", "DWAA_COMPRESSION"),
                                                       ("aovs", "ZIP_COMPRESSION")]
    aovs = {n: v for n, v in chans.items() if n not in exr.BEAUTY_CHANNELS}
    _check_round_trip_subset(aovs, back, HALF)          # IDs and AOVs bit exact
    for c in "RGB":
        np.testing.assert_allclose(back[c].astype(np.float64), chans[c], atol=0.1)
    # Every part carries the extra header attributes.
    exr.write_exr(path, chans, half_channels=HALF, compression="dwaa",
                  header={"leafpipe/shot": "sh010"})
    for part in OpenEXR.File(str(path), separate_channels=True).parts:
        assert part.header["leafpipe/shot"] == "sh010"


def _check_round_trip_subset(chans, back, half):
    for name, src in chans.items():
        got = back[name]
        if name in half:
            np.testing.assert_allclose(got.astype(np.float64), src, rtol=HALF_RTOL, atol=1e-7)
        else:
            np.testing.assert_array_equal(got.view(np.uint32), src.view(np.uint32), err_msg=name)


def test_argument_errors_list_valid_values(tmp_path):
    z = {"R": np.zeros((H, W), np.float32)}
    with pytest.raises(ValueError, match="zip, dwaa, piz, none"):
        exr.write_exr(tmp_path / "x.exr", z, compression="lzw")
    with pytest.raises(ValueError, match="reserved"):
        exr.write_exr(tmp_path / "x.exr", z, header={"compression": "zip"})
    with pytest.raises(ValueError, match="not written"):
        exr.write_exr(tmp_path / "x.exr", z, half_channels={"G"})
    assert _leftovers(tmp_path) == []
