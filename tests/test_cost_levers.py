"""The cost levers of a frame: pixel filter, adaptive sampling, stochastic simplification.

References are outside the code under test: scipy's truncated normal for the Gaussian filter's
CDF, numerical integration of the Blackman-Harris window, the binomial spread of a survivor
fraction, numpy recomputations of the half-buffer estimate, and files read back with OpenEXR.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import SCENES


# ----------------------------------------------------------------------------- filter
@pytest.mark.parametrize("name", ["gaussian", "blackman-harris", "box"])
def test_filter_offsets_have_the_filter_density(name):
    """Bug caught: a wrong inverse CDF (e.g. the CDF itself, or a radius off by 2) gives offsets whose
    distribution is not the filter's."""
    import mitsuba as mi
    from scipy import stats
    from scipy.integrate import quad

    from leafpipe.render.tracing.pixelfilter import GAUSS_SIGMA_PX, RADIUS_PX, offsets

    u = (np.arange(20000) + 0.5) / 20000            # a uniform grid: the offsets are the quantiles
    x = np.asarray(offsets(name, mi.Point2f(mi.Float(u), mi.Float(u[::-1]))).x, np.float64)
    probe = np.linspace(-1.4, 1.4, 15)
    got = np.searchsorted(np.sort(x), probe) / x.size
    if name == "gaussian":
        r = RADIUS_PX / GAUSS_SIGMA_PX
        want = stats.truncnorm(-r, r, scale=GAUSS_SIGMA_PX).cdf(probe)
    elif name == "box":
        want = np.clip(probe + 0.5, 0.0, 1.0)
    else:
        a = (0.35875, 0.48829, 0.14128, 0.01168)

        def bh(t):
            s = 2 * np.pi * (t / (2 * RADIUS_PX) + 0.5)
            return a[0] - a[1] * np.cos(s) + a[2] * np.cos(2 * s) - a[3] * np.cos(3 * s)

        total = quad(bh, -RADIUS_PX, RADIUS_PX)[0]
        want = np.array([quad(bh, -RADIUS_PX, p)[0] / total for p in probe])
    np.testing.assert_allclose(got, want, atol=2e-3)       # 20000 quantiles: 5e-5 steps


# ----------------------------------------------------------------------------- adaptive
def test_error_estimate_closed_form():
    """Two halves of 4 samples each, means 1 and 3 (all channels): var of the mean = (1-3)^2/4 = 1,
    over 2^2 + 0.01. Bug caught: halves not normalised by their count, or the /4 forgotten."""
    from leafpipe.render.tracing.adaptive import error_estimate

    total = np.full((1, 3), 4 * 1.0 + 4 * 3.0)
    half = np.full((1, 3), 4 * 1.0)
    assert error_estimate(total, half, np.array([8]))[0] == pytest.approx(1.0 / (4.0 + 0.01))


def test_plan_counts():
    """min 8 over 3 sub-frames: 3 (odd: 4), max 64: 22 -> 4 * 2^2 = 16 <= 22."""
    from leafpipe.config.schema import Adaptive
    from leafpipe.render.tracing.adaptive import plan

    p = plan(Adaptive(threshold=0.01, min_spp=8, max_spp=64), 3, 22, 3)
    assert (p.first, p.passes, p.max_spp) == (4, 2, 16) and p.threshold == pytest.approx(0.03)


def _fake_trace(sigma: np.ndarray, calls: list | None = None):
    """A tracer whose pixel p's samples are 1 + sigma[p] * N(0, 1), seeded by (pixels, tag) alone;
    ``calls`` gets (pass, spp, first_index) of each call."""
    import mitsuba as mi

    def trace(pixels, spp, tag, first_index):
        if calls is not None:
            calls.append((tag[0], spp, first_index))
        rng = np.random.default_rng([int(tag[0]), int(tag[1]), int(pixels[0]), len(pixels)])
        v = 1.0 + np.repeat(sigma[pixels], spp) * rng.standard_normal(len(pixels) * spp)
        return {"rgb": mi.Color3f(*(mi.Float(v.astype(np.float32)) for _ in range(3)))}

    return trace


def test_adaptive_stops_below_threshold_and_is_deterministic():
    """Pixels with noise get more samples than still ones; every pixel stopped before max has its
    3x3 mean estimate (recomputed here in numpy from the returned sums) at most the threshold; the
    sample counts are the same on a rerun. Bugs caught: the dilation or averaging inverted (noisy
    pixels stop), passes not doubling, a pixel stopped above threshold."""
    from leafpipe.render.tracing.adaptive import AdaptivePlan, render_subframe

    w, h = 24, 16
    sigma = np.zeros(w * h)
    sigma.reshape(h, w)[:, 12:] = 0.6                 # the right half is noisy
    p = AdaptivePlan(first=4, passes=4, threshold=2e-3)
    sums, err = render_subframe(_fake_trace(sigma), w, h, p, 0, 1 << 20)
    n = sums.samples.reshape(h, w)
    assert n[:, :10].max() == 4 and n[:, 14:].min() > 4          # still stop at once, noisy go on
    assert set(np.unique(n)) <= {4 * k for k in range(1, 17)}
    e = err.reshape(h, w)
    pad = np.pad(e, 1, mode="edge")
    box = sum(pad[i:i + h, j:j + w] for i in range(3) for j in range(3)) / 9.0
    stopped = n < p.max_spp
    assert (box[stopped] <= p.threshold + 1e-12).all()
    calls: list = []
    again, _ = render_subframe(_fake_trace(sigma, calls), w, h, p, 0, 1 << 20)
    np.testing.assert_array_equal(again.samples, sums.samples)
    # each pass's first sample index (render.sampler: sobol) is the count an active pixel has so far
    by_pass = {j: (spp, first) for j, spp, first in calls}
    assert by_pass[0] == (4, 0) and all(by_pass[j][1] == 4 << (j - 1) for j in by_pass if j)
    np.testing.assert_array_equal(again.rgb, sums.rgb)


def test_adaptive_min_above_max_refused():
    from pydantic import ValidationError

    from leafpipe.config.schema import Adaptive

    with pytest.raises(ValidationError, match="max_spp"):
        Adaptive(threshold=0.01, min_spp=32, max_spp=16)


# ----------------------------------------------------------------------------- simplify
def test_survivor_fraction_and_coverage_against_formula():
    """Over 200000 leaves of one keep probability p: the fraction kept is min(p (1 + fade), 1) within
    4 binomial sigma, and the mean area factor is 1 within 4 standard errors (the stated coverage
    tolerance: the expected coverage is kept exactly, a pixel's varies as its survivors do).
    Bugs caught: the fade not normalised (coverage short by ~fade/2), p instead of p^2 in Eq. (1)."""
    import mitsuba as mi

    from leafpipe.render.tracing.simplify import area_normaliser, keep_probability, leaf_weight
    from leafpipe.rng import leaf_uniforms

    n, fade = 200_000, 0.2
    u = np.asarray(leaf_uniforms(7, mi.UInt32(np.arange(n, dtype=np.uint32)), "render.simplify", 1)[0])
    for r in (0.2, 0.5, 0.8, 0.95, 1.5):
        p = float(keep_probability(np.array([r]), 1.0, 0.05)[0])
        assert p == pytest.approx(min(max(r * r, 0.05), 1.0))
        k = leaf_weight(np.full(n, p), u, fade)
        want = min(p * (1 + fade), 1.0)
        assert abs((k > 0).mean() - want) <= 4 * np.sqrt(want * (1 - want) / n) + 1e-12
        area = k / area_normaliser(np.full(n, p), fade)
        assert abs(area.mean() - 1.0) <= 4 * area.std() / np.sqrt(n) + 1e-9    # at p = 0.05: about 3.7 %


def test_no_popping_coverage_is_continuous_in_distance():
    """One leaf moving away from the camera over 2000 frames (its size from 2 px to 0.1 px): its
    rendered area (projected size^2 times its area factor) never jumps by more than 2 % of the
    largest between frames. Bug caught: a binary keep (u < p) makes it jump to 0 or to 1/p at once."""
    from leafpipe.render.tracing.simplify import area_normaliser, keep_probability, leaf_weight

    s = np.geomspace(2.0, 0.1, 2000)                  # projected size in pixels, frame by frame
    for u in (0.03, 0.2, 0.5, 0.9):
        p = keep_probability(s, 1.0, 0.05)
        cover = s * s * leaf_weight(p, np.full_like(p, u), 0.2) / area_normaliser(p, 0.2)
        assert np.abs(np.diff(cover)).max() <= 0.02 * cover.max()


def test_simplifier_keeps_close_leaves_and_shrinks_far_ones():
    """Quads of 0.1 m at 2 m (about 20 px: kept whole) and at 200 m (0.2 px: thinned): the near ones
    are unchanged, the far ones either collapse or grow; their summed area over many leaves is kept
    within 5 %. Bug caught: scaling by a instead of sqrt(a) (area off by a factor)."""
    import mitsuba as mi

    from leafpipe.config.loader import load_shot
    from leafpipe.render.tracing.simplify import Simplifier
    from leafpipe.scene.camera import camera_state

    shot = load_shot(SCENES / "default.yaml", ["render.simplify.enabled=true",
                                                           "render.resolution=[320,180]",
                                                           "camera.f_stop=0"]).shot
    cam = camera_state(shot, 1060)
    n = 4000
    centres = cam.origin + cam.forward * np.where(np.arange(n) < n // 2, 2.0, 200.0)[:, None]
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * 0.05
    quads = centres[:, None, :] + corners[None, :, 0, None] * cam.right + corners[None, :, 1, None] * cam.up
    simp = Simplifier(shot, np.arange(n), np.full((n, 3), 0.5), np.zeros(n, int))
    out, _, _ = simp.apply(mi.Float(quads.astype(np.float32).reshape(-1)), None, cam)
    q = np.asarray(out).reshape(n, 4, 3)
    area = np.linalg.norm(np.cross(q[:, 1] - q[:, 0], q[:, 3] - q[:, 0]), axis=1)
    np.testing.assert_allclose(area[: n // 2], 0.01, rtol=1e-4)
    far = area[n // 2:]
    assert (far == 0).mean() > 0.5 and far.max() > 0.05
    assert far.sum() == pytest.approx(0.01 * (n // 2), rel=5e-2)


# ----------------------------------------------------------------------------- all levers in a frame
LEVERS_ON = ["-D", "render.simplify.enabled=true", "-D", "render.filter=blackman-harris", "-D", "render.sampler=sobol",
             "-D", "render.adaptive.threshold=0.01", "-D", "render.adaptive.min_spp=4",
             "-D", "render.adaptive.max_spp=16"]


def _exr(path):
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {n: np.asarray(c.pixels) for part in f.parts for n, c in part.channels.items()}


@pytest.mark.slow
def test_every_lever_on_reruns_and_chunks_bit_identical(tmp_path, llvm):
    """Frames 1060-1061 with simplify, a Blackman-Harris filter, the Sobol sampler and adaptive sampling on: rendered
    twice in one job and once frame by frame, every channel the same bits; the ``spp`` channel
    holds even per-sub-frame counts within [min, max]. Bugs caught: a seed of the pass or tile
    that depends on the job (chunk), a plan drawn from a global RNG."""
    from leafpipe.cli import main

    base = ["render", str(SCENES / "default.yaml"), "--res", "48x27", "--leaves", "400", "--force",
            *LEVERS_ON]
    assert main([*base, "--frames", "1060:1061", "--out", str(tmp_path / "a")]) == 0
    assert main([*base, "--frames", "1060:1061", "--out", str(tmp_path / "b")]) == 0
    assert main([*base, "--frames", "1061", "--out", str(tmp_path / "c")]) == 0
    a, b, c = (_exr(tmp_path / d / "garden.1061.exr") for d in "abc")
    assert set(a) == set(b) == set(c) and "spp" in a
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        np.testing.assert_array_equal(a[name], c[name], err_msg=name)
    spp = a["spp"]
    assert spp.min() >= 6 and spp.max() <= 16 and spp.max() > spp.min()   # min 4 over 3 sub-frames: 2+2+2


@pytest.mark.slow
def test_bench_quality_levers_json(capsys, llvm):
    """The levers' report: one entry per lever asked, speedup = plain's seconds to the target over
    the lever's, the top-level speedup the best lever's, biases finite. Bug caught: the speedup
    inverted, or the denoiser's figure left as the top-level one."""
    from leafpipe.cli import main

    assert main(["bench", "quality", str(SCENES / "default.yaml"), "--res", "24x14", "--leaves", "60",
                 "-D", "render.motion_blur.shutter_deg=0", "--frame", "1060", "--ref-spp", "16",
                 "--max-spp", "4", "--target-spp", "2", "--levers", "plain,simplify,adaptive,denoise",
                 "--json"]) == 0
    r = __import__("json").loads(capsys.readouterr().out.strip().splitlines()[-1])
    lev = r["levers"]
    assert list(lev) == ["plain", "simplify", "adaptive", "denoise"]
    t_plain = lev["plain"]["seconds_to_target"]
    assert lev["plain"]["speedup"] == pytest.approx(1.0, rel=1e-3)
    for v in lev.values():
        assert np.isfinite(v["bias"]) and all(row["relmse"] > 0 for row in v["rows"])
        if v["seconds_to_target"]:
            assert v["speedup"] == pytest.approx(t_plain / v["seconds_to_target"], rel=2e-2)
    best = max((v["speedup"] for v in lev.values() if v["speedup"]), default=None)
    assert r["speedup"] == best and r["speedup_denoise"] == lev["denoise"]["speedup"]


@pytest.mark.slow
def test_simplify_keeps_the_mean_luminance_over_motion_blur_sub_frames(tmp_path, llvm):
    """Frame 1040 of the default shot at 160x90, 8 spp, three motion-blur sub-frames, with and
    without ``render.simplify``: the mean luminance of the beauty within 1 % (Eq. (3) keeps the
    expected coverage). Bug caught: the leaf mesh's faces re-assigned to the survivors' in every
    sub-frame, which left the rays hitting corrupt triangles from the second sub-frame on (the
    frame 40 % darker, smeared quads over the sky)."""
    from leafpipe.cli import main

    base = ["render", str(SCENES / "default.yaml"), "--res", "160x90", "--spp", "8", "--frames", "1040", "-q"]
    assert main([*base, "--out", str(tmp_path / "plain")]) == 0
    assert main([*base, "-D", "render.simplify.enabled=true", "--out", str(tmp_path / "simp")]) == 0

    def mean_y(d):
        ch = _exr(tmp_path / d / "garden.1040.exr")
        return float(np.mean(0.2126 * ch["R"] + 0.7152 * ch["G"] + 0.0722 * ch["B"], dtype=np.float64))

    plain, simp = mean_y("plain"), mean_y("simp")
    assert abs(simp / plain - 1.0) < 0.01, (simp, plain)
