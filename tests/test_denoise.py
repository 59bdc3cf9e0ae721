"""The denoised beauty: OIDN on a known image, the ``denoised`` EXR layer, previews and bench quality.

References are independent of the code under test: a synthetic image whose clean version is known
in closed form, a high-spp render of the same tiny shot (relMSE written out here), the raw beauty of
a ``render.denoise: false`` render (the layer must leave it untouched), and the IEC 61966-2-1 sRGB
formula for the previews.

Statistical margins: on the synthetic image (exponential noise of mean 1, the spread of a 1-spp
estimate, 320x180 pixels) the denoised relMSE must be under a quarter of the noisy one (measured:
about 1/230). On the tiny render (2 spp, against 256 spp) it must be under 0.8 times the raw one
(measured: about 0.3); the reference's own relMSE is 2/256 of the raw's, too small to matter.
"""

from __future__ import annotations

import json

import mitsuba as mi
import numpy as np
import OpenEXR
import pytest

from conftest import SCENES
from leafpipe.cli import main
from leafpipe.render.outputs.denoise import THREADS, denoise

TINY = ["--res", "64x36", "--leaves", "300", "-D", "render.motion_blur.shutter_deg=0",
        "-D", "outputs.exr.colour_space=rec709"]


def _relmse(x, ref):
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.mean((x - ref) ** 2 / (ref ** 2 + 0.01)))


def _known_image(h=180, w=320, seed=1):
    """(clean, noisy, albedo, normal): two albedo halves under smooth light, 1-spp-like noise."""
    y, x = np.mgrid[0:h, 0:w] / float(w)
    albedo = np.where((x < 0.5)[..., None], [0.8, 0.3, 0.1], [0.1, 0.5, 0.7])
    light = (0.5 + x + 0.5 * y)[..., None]
    clean = albedo * light
    noisy = clean * np.random.default_rng(seed).exponential(1.0, clean.shape)
    normal = np.broadcast_to([0.0, 0.0, 1.0], clean.shape)
    return clean, noisy, albedo, normal


def test_denoise_of_a_known_image_is_closer_and_deterministic():
    clean, noisy, albedo, normal = _known_image()
    out = denoise(noisy, albedo, normal)
    assert out.shape == clean.shape and out.dtype == np.float64
    assert _relmse(out, clean) < 0.25 * _relmse(noisy, clean)
    assert np.array_equal(out, denoise(noisy, albedo, normal))     # same input, same bits
    from leafpipe.render.outputs.denoise import _device

    assert _device().num_threads == THREADS                       # not the machine's core count


def test_denoise_takes_non_finite_and_negative_beauty():
    clean, noisy, albedo, normal = _known_image(32, 48)
    noisy[0, 0] = np.nan
    noisy[1, 1] = np.inf
    noisy[2, 2] = -5.0
    out = denoise(noisy, albedo, normal)
    assert np.isfinite(out).all()


def _render(tmp_path, name, *extra):
    out = tmp_path / name
    assert main(["render", str(SCENES / "default.yaml"), "--frames", "1060", "--out", str(out),
                 *TINY, *extra]) == 0
    return out / "garden.1060.exr"


def _read(path):
    """Channels (name -> array) and their pixel types, read with OpenEXR itself."""
    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = {}
        for part in f.parts:
            ch.update({n: c.pixels for n, c in part.channels.items()})
    return ch


def _rgb(ch, prefix=""):
    return np.stack([ch[prefix + c].astype(np.float64) for c in "RGB"], axis=-1)


@pytest.fixture(scope="module")
def renders(tmp_path_factory, backend_name):
    tmp = tmp_path_factory.mktemp("denoise")
    be = ("--backend", backend_name)
    return {"on": _render(tmp, "on", *be, "--spp", "2"),
            "off": _render(tmp, "off", *be, "--spp", "2", "-D", "render.denoise=false"),
            "ref": _render(tmp, "ref", *be, "--spp", "256", "-D", "render.denoise=false")}


@pytest.mark.slow
def test_layer_is_half_beside_an_untouched_beauty(renders):
    on, off = _read(renders["on"]), _read(renders["off"])
    for c in "RGB":
        assert on[f"denoised.{c}"].dtype == np.float16 and on[f"denoised.{c}"].shape == (36, 64)
    assert not any(n.startswith("denoised.") for n in off)             # render.denoise false: no layer
    assert sorted(on) == sorted([*off, "denoised.R", "denoised.G", "denoised.B"])
    for name in off:                                                      # the rest, bit for bit
        assert np.array_equal(on[name], off[name]), name


@pytest.mark.slow
def test_denoised_is_closer_to_the_reference_than_the_raw_beauty(renders):
    on, ref = _read(renders["on"]), _rgb(_read(renders["ref"]))
    raw, den = _relmse(_rgb(on), ref), _relmse(_rgb(on, "denoised."), ref)
    assert den < 0.8 * raw, (den, raw)


def _srgb8(lin):
    x = np.clip(lin, 0.0, 1.0)
    return np.round(np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055) * 255.0)


@pytest.mark.slow
def test_preview_comes_from_the_denoised_layer(renders, tmp_path):
    ch = _read(renders["on"])                        # rec709: the preview is sRGB(linear) directly
    for raw, want in ((False, _rgb(ch, "denoised.")), (True, _rgb(ch))):
        out = tmp_path / f"raw{raw}"
        assert main(["preview", str(renders["on"]), "-o", str(out), "--view", "standard", "--exposure", "0",
                     *(["--raw"] if raw else [])]) == 0
        got = np.array(mi.Bitmap(str(out / "garden.1060.png"))).astype(np.int64)
        assert np.abs(got - _srgb8(want)).max() <= 1, raw
    assert not np.array_equal(_srgb8(_rgb(ch, "denoised.")), _srgb8(_rgb(ch)))


def test_time_to_reach_interpolates_log_log():
    from leafpipe.bench.quality import time_to_reach

    # relMSE = 1 / seconds: log-log linear, so the interpolation is exact
    assert time_to_reach([1.0, 2.0, 4.0], [1.0, 0.5, 0.25], 0.35) == pytest.approx(1 / 0.35)
    assert time_to_reach([1.0, 2.0], [0.1, 0.05], 0.2) == 1.0            # starts below
    assert time_to_reach([1.0, 2.0], [0.5, 0.4], 0.1) is None             # never reaches it


def test_rel_mse_leaves_out_the_worst_pixels():
    from leafpipe.bench.quality import rel_mse

    ref = np.full((40, 50, 3), 0.3)
    x = ref * 1.1                                   # every pixel 10 % off: 0.03^2 / (0.09 + 0.01)
    x[3, 4] = 100.0                                 # one firefly among 2000 pixels
    clean = 0.03 ** 2 / (0.09 + 0.01)
    assert rel_mse(x, ref, trim=1e-3) == pytest.approx(clean)            # the firefly is left out
    assert rel_mse(x, ref, trim=0.0) == pytest.approx((1999 * clean + (99.7 ** 2 / 0.1)) / 2000)


@pytest.mark.slow
def test_bench_quality_json(capsys, llvm):
    assert main(["bench", "quality", str(SCENES / "default.yaml"), "--res", "32x18", "--leaves", "60",
                 "-D", "render.motion_blur.shutter_deg=0", "--frame", "1060",
                 "--ref-spp", "8", "--max-spp", "4", "--target-spp", "2", "--levers", "none", "--json"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["resolution"] == [32, 18] and r["leaves"] == 60 and r["ref_spp"] == 8 and r["frame"] == 1060
    assert [row["spp"] for row in r["rows"]] == [1, 2, 4] == [row["spp_rendered"] for row in r["rows"]]
    for row in r["rows"]:
        assert 0 < row["seconds_raw"] < row["seconds_denoised"]
        assert 0 < row["relmse_raw"] <= row["relmse_raw_all"]
        assert 0 < row["relmse_denoised"] <= row["relmse_denoised_all"]
    assert r["trim"] == 1e-3 and set(r["speedup_by_target_spp"]) == {"1", "2", "4"}
    assert r["target_spp"] == 2 and r["target_relmse"] == r["rows"][1]["relmse_raw"]
    assert r["seconds_to_target_raw"] == pytest.approx(r["rows"][1]["seconds_raw"])
    # the ceiling: the raw time to the target over the cheapest denoised frame (rounded in the JSON)
    cheapest = min(row["seconds_denoised"] for row in r["rows"])
    assert r["speedup_ceiling"] == pytest.approx(r["seconds_to_target_raw"] / cheapest, rel=2e-2)
    if r["speedup"] is not None:
        assert r["speedup"] <= r["speedup_ceiling"] * 1.02
    if r["seconds_to_target_denoised"] is not None:
        # the JSON rounds each figure to 3 decimals, so the ratio of the rounded times agrees to ~1 %
        assert r["speedup"] == pytest.approx(r["seconds_to_target_raw"] / r["seconds_to_target_denoised"], rel=2e-2)
