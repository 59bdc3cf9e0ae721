"""``render.sampler: sobol``: each pixel's Owen-scrambled Sobol samples (leafpipe.render.tracing.qmc).

References are outside the code under test: Mitsuba's own ``sobol_2`` and ``radical_inverse_2``
(the unscrambled sequences), the definition of a (0, m, 2)-net counted in numpy, the closed-form
variance of independent samples, and frames read back with OpenEXR.
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import SCENES

SHAPES = {k: [(1 << a, 1 << (k - a)) for a in range(k + 1)] for k in range(1, 7)}   # elementary intervals of 2^k


def _pairs(llvm, n_pix: int, n: int, seed: int = 1234, pixels=None, first: int = 0) -> dict:
    import mitsuba as mi

    from leafpipe.render.tracing.qmc import PAIRS, SobolPixelSamples

    pix = np.repeat(np.arange(n_pix) if pixels is None else pixels, n).astype(np.uint32)
    idx = np.tile(np.arange(first, first + n), n_pix).astype(np.uint32)
    s = SobolPixelSamples(mi.UInt32(pix), mi.UInt32(idx), seed)
    return {name: np.stack([np.asarray(s.pair(name).x), np.asarray(s.pair(name).y)], -1).reshape(n_pix, n, 2)
            for name in PAIRS}


def test_unscrambled_sequences_are_mitsubas(llvm):
    """The two base sequences against Mitsuba's own (no scramble). Bug caught: a wrong direction
    number or bit order in the Sobol generator."""
    import mitsuba as mi

    from leafpipe.render.tracing.qmc import reverse_bits, sobol_2

    i = mi.UInt32(np.arange(4096, dtype=np.uint32) * 7919 % 65536)
    np.testing.assert_allclose(np.asarray(sobol_2(i), np.float64) / 2**32, np.asarray(mi.sobol_2(i, 0)), atol=1e-7)
    np.testing.assert_allclose(np.asarray(reverse_bits(i), np.float64) / 2**32,
                               np.asarray(mi.radical_inverse_2(i, 0)), atol=1e-7)


@pytest.mark.parametrize("k", [2, 3, 4, 5, 6])
def test_every_pair_of_a_pixel_is_a_net(llvm, k):
    """The first 2^k samples of every pixel, in every pair, have exactly one point in each
    elementary interval of every shape (a (0, k, 2)-net); the next 2^k too (adaptive sampling's
    second pass). Bugs caught: the index scramble leaving its aligned blocks (prefixes lose their
    stratification), an Owen scramble that is not nested (a plain hash of the value)."""
    n = 1 << k
    pts = _pairs(llvm, 40, 2 * n)
    for name, p in pts.items():
        for block in (p[:, :n], p[:, n:]):
            for sx, sy in SHAPES[k]:
                cell = np.floor(block[..., 0] * sx).astype(int) * sy + np.floor(block[..., 1] * sy).astype(int)
                assert all(len(set(c)) == n for c in cell), (name, sx, sy)


def test_pixels_are_scrambled_apart_and_pairs_decorrelated(llvm):
    """Over 4096 pixels x 8 samples: each coordinate is uniform (Kolmogorov-Smirnov), the same
    sample of two pixels differs, and coordinates of different pairs are uncorrelated (|r| < 4
    standard errors). Bugs caught: one scramble for every pixel (the same pattern in every pixel:
    structured error), pairs sharing their index order (padding lost)."""
    from scipy import stats

    pts = _pairs(llvm, 4096, 8)
    flat = {name: p.reshape(-1, 2) for name, p in pts.items()}
    for name, p in flat.items():
        for c in range(2):
            assert stats.kstest(p[:, c], "uniform").pvalue > 1e-4, (name, c)
    assert np.mean(pts["pixel"][0] == pts["pixel"][1]) < 0.01
    names = list(flat)
    bound = 4.0 / np.sqrt(flat["pixel"].shape[0])
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            for ca in range(2):
                for cb in range(2):
                    r = np.corrcoef(flat[names[a]][:, ca], flat[names[b]][:, cb])[0, 1]
                    assert abs(r) < bound, (names[a], names[b], ca, cb, r)


def test_pairs_are_padded_within_a_pixel(llvm):
    """Within a pixel, a coordinate of one pair against a coordinate of another (16 samples, a 4x4
    grid) spreads like independent Latin-hypercube samples (about 10 of 16 cells), not along a
    curve: an unshuffled index puts two pairs' points at the same Sobol index, so their top bits
    move together and only 4 cells are hit. Bug caught: the index scramble (padding) left out."""
    pts = _pairs(llvm, 512, 16)
    names = list(pts)
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            for ca in range(2):
                for cb in range(2):
                    x, y = pts[names[a]][..., ca], pts[names[b]][..., cb]
                    cells = np.floor(x * 4).astype(int) * 4 + np.floor(y * 4).astype(int)
                    occupied = np.mean([len(set(c)) for c in cells])
                    assert occupied > 8.0, (names[a], names[b], ca, cb, occupied)


def test_samples_depend_on_pixel_and_index_only(llvm):
    """The same (seed, pixel, index) gives the same point whatever the other lanes (tiles, adaptive
    sampling's active pixels) and a different seed another. Bug caught: a seed of the lane or tile."""
    all_px = _pairs(llvm, 64, 8)
    some = np.array([5, 17, 63, 0])
    part = _pairs(llvm, 4, 8, pixels=some)
    later = _pairs(llvm, 64, 4, first=4)
    other = _pairs(llvm, 64, 8, seed=99)
    for name in all_px:
        np.testing.assert_array_equal(part[name], all_px[name][some])
        np.testing.assert_array_equal(later[name], all_px[name][:, 4:])
        assert not np.array_equal(other[name], all_px[name])


def test_stratified_coverage_error_is_below_independent_closed_form(llvm):
    """16 film samples of 4096 pixels each estimate the covered fraction of a pixel cut by a line
    at a random angle and offset. Independent samples have variance p (1 - p) / 16 (closed form);
    the Sobol pixel pair must be at least 3x below that, and unbiased (mean error within 4 standard
    errors). Bug caught: the pixel jitter not stratified (a 1x ratio), or a biased scramble."""
    rng = np.random.default_rng(7)
    n_pix, n = 4096, 16
    pts = _pairs(llvm, n_pix, n)["pixel"]
    theta = rng.uniform(0, 2 * np.pi, n_pix)[:, None]
    normal = np.stack([np.cos(theta), np.sin(theta)], -1)
    c = rng.uniform(-0.3, 0.3, n_pix)[:, None]
    d = ((pts - 0.5) * normal).sum(-1) - c
    est = (d < 0).mean(axis=1)
    # the exact covered fraction, by a fine grid
    g = (np.arange(256) + 0.5) / 256
    gx, gy = np.meshgrid(g, g)
    grid = np.stack([gx.ravel(), gy.ravel()], -1) - 0.5
    exact = np.array([((grid @ normal[i, 0]) - c[i, 0] < 0).mean() for i in range(n_pix)])
    err = est - exact
    indep = (exact * (1 - exact) / n).mean()
    assert (err ** 2).mean() < indep / 3.0
    assert abs(err.mean()) < 4 * err.std() / np.sqrt(n_pix)


def _frame(tmp_path, name: str, *extra):
    from leafpipe.cli import main
    from leafpipe.render.outputs.exr import read_exr

    out = tmp_path / name
    assert main(["render", str(SCENES / "default.yaml"), "--res", "48x27", "--leaves", "300", "--frames", "1060",
                 "--force", "-D", "render.denoise=false", *extra, "--out", str(out)]) == 0
    return read_exr(str(out / "garden.1060.exr"))[0]


@pytest.mark.slow
def test_sobol_frame_is_the_independent_estimate_with_less_error(tmp_path, llvm):
    """The default shot's frame 1060 at 48x27: the Sobol frame's mean luminance within 1.5 % of a
    256-spp independent one, and its relMSE against it below the independent frame's at 16 spp.
    Bugs caught: a Sobol coordinate used for two dimensions of one path (a biased image), the
    setting not reaching the render (the same image, measured: equal relMSE fails)."""
    from leafpipe.bench.measure import bias, rel_mse

    def rgb(ch):
        return np.stack([ch[c] for c in "RGB"], -1).astype(np.float64)

    ind = ("-D", "render.sampler=independent")
    ref = rgb(_frame(tmp_path, "ref", "--spp", "256", *ind))
    indep = rgb(_frame(tmp_path, "indep", "--spp", "16", *ind))
    sob = rgb(_frame(tmp_path, "sobol", "--spp", "16"))            # the default
    assert abs(bias(sob, ref)) < 0.015
    assert rel_mse(sob, ref) < rel_mse(indep, ref)
