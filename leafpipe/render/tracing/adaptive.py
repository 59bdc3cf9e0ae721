"""Adaptive sampling of one (sub-)frame: trace again only the pixels whose error is still too large.

The plan of one sub-frame (``render.adaptive``; sub-frame ``k`` of ``N`` motion-blur samples):

1. Every pixel gets ``m`` samples (``min_spp`` split over the sub-frames as ``render.spp``, rounded
   up to even); then pass ``j = 1, 2, ...`` traces ``m 2^(j-1)`` more samples of each ACTIVE pixel,
   so a pixel active every pass has ``m 2^j`` (the sample counts double); at most
   ``J = floor(log2(max / m))`` passes (``max``: ``max_spp`` split likewise), so no pixel exceeds
   ``m 2^J <= max``. Every pass's sample count is even.
2. Two half-buffers: the even and the odd samples of each pass (the same count, as it is even) are
   summed apart, ``A`` and ``B``. With ``n`` samples, ``(A/(n/2) - B/(n/2))^2 / 4`` estimates the
   variance of the pixel's mean per channel (``var(A - B) = 4 sigma^2 / n``). The pixel's error
   estimate is the relMSE ``bench quality`` measures: the channel mean of that variance over
   ``(mean^2 + 0.01)``.
3. The estimate is averaged over the pixel's 3x3 neighbourhood (one pixel's two halves are a noisy
   estimate), compared with the threshold, and the pixels above it are dilated by one pixel (a
   3x3 maximum): those are the active pixels of the next pass. The threshold of a sub-frame is
   ``threshold * N``: the frame is the mean of ``N`` independent sub-frame means, whose variance is
   ``1/N^2`` of the sum of theirs.
4. Only the active pixels are traced (:func:`.integrator.render_tile` with ``pixels``), in tiles of
   about :data:`.integrator.TILE_SAMPLES` samples, each tile seeded from (frame seed, sub-frame,
   pass, tile): the plan depends only on the pixels' values, which depend only on the seeds, so a
   frame is the same bits on every rerun and in every chunk of a job. The per-pixel sums are the
   same fixed-order block reductions (:class:`.accumulate.FrameSums`), and the AOVs and Cryptomatte
   mattes come from the same samples as the beauty.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EPS = 0.01          # as bench quality's relMSE


@dataclass
class AdaptivePlan:
    """The sample counts of one sub-frame: ``first`` for every pixel, then ``passes`` doublings."""

    first: int
    passes: int
    threshold: float

    @property
    def max_spp(self) -> int:
        return self.first << self.passes


def plan(settings, min_k: int, max_k: int, n_sub: int) -> AdaptivePlan:
    """The :class:`AdaptivePlan` of a sub-frame of ``n_sub`` from ``render.adaptive``, whose share
    of ``min_spp`` and ``max_spp`` is ``min_k`` and ``max_k`` (:func:`leafpipe.render.frame.split_spp`)."""
    first = max(2, min_k + (min_k & 1))
    passes = max(0, int(math.floor(math.log2(max(max_k, first) / first))))
    return AdaptivePlan(first, passes, float(settings.threshold) * n_sub)


def error_estimate(total: np.ndarray, half: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Per-pixel relMSE estimate (P,) of the mean from the sums of all ``total`` (P, 3) and of the
    even samples ``half`` (P, 3) of ``n`` (P,) samples (``n`` even, the halves the same size)."""
    h = np.maximum(n, 2).astype(np.float64)[:, None] / 2.0
    a, b = half / h, (total - half) / h
    mean = total / (2.0 * h)
    return ((a - b) ** 2 / 4.0 / (mean * mean + EPS)).mean(axis=1)


def _box3(x: np.ndarray) -> np.ndarray:
    """3x3 mean of an (H, W) image, the border replicated."""
    p = np.pad(x, 1, mode="edge")
    h, w = x.shape
    return sum(p[i:i + h, j:j + w] for i in range(3) for j in range(3)) / 9.0


def _max3(x: np.ndarray) -> np.ndarray:
    """3x3 maximum (dilation) of an (H, W) boolean image."""
    p = np.pad(x, 1, mode="constant")
    h, w = x.shape
    out = np.zeros_like(x)
    for i in range(3):
        for j in range(3):
            out |= p[i:i + h, j:j + w]
    return out


def active_pixels(err: np.ndarray, height: int, width: int, threshold: float) -> np.ndarray:
    """(H*W,) bool: the pixels whose 3x3-averaged error ``err`` (H*W,) exceeds ``threshold``, dilated by one."""
    return _max3(_box3(err.reshape(height, width)) > threshold).reshape(-1)


def render_subframe(trace, width: int, height: int, p: AdaptivePlan, n_leaves: int, tile_samples: int):
    """The samples of one sub-frame by adaptive sampling (module docstring).

    Args:
        trace: ``trace(pixels, spp, tag, first_index) -> tile`` traces ``spp`` samples of each of
            the row-major ``pixels`` (numpy) with the seed of ``tag`` (``(pass, tile)``), the
            pixels' samples before them being ``first_index`` (every pixel of a pass has the same),
            returning :func:`.integrator.render_tile`'s records.
        width, height: the image.
        p: the sub-frame's :class:`AdaptivePlan`.
        n_leaves: leaves of the scene (the Cryptomatte manifest's seen leaves).
        tile_samples: samples traced per call at most.

    Returns:
        ``(sums, err)``: the sub-frame's :class:`.accumulate.FrameSums` (pixels' sample counts in
        ``samples``) and the final per-pixel error estimate (H*W,) before averaging.
    """
    from leafpipe.render.tracing.accumulate import FrameSums, _block_sum

    n_pix = width * height
    sums = FrameSums(n_pix, n_leaves)
    half = np.zeros((n_pix, 3))
    active = np.ones(n_pix, bool)
    spp = p.first
    err = np.zeros(n_pix)
    done = 0                    # samples of each active pixel so far
    for j in range(p.passes + 1):
        pixels = np.flatnonzero(active)
        step = max(1, tile_samples // spp)
        for t, p0 in enumerate(range(0, len(pixels), step)):
            px = pixels[p0:p0 + step]
            tile = trace(px, spp, (j, t), done)
            sums.add(tile, 0, 0, spp, pixels=px)
            half[px] += _block_sum(_even(tile["rgb"], spp), spp)
        done += spp
        err = error_estimate(sums.rgb, half, sums.samples)
        if j == p.passes:
            break
        active = active_pixels(err, height, width, p.threshold)
        if not active.any():
            break
        spp = p.first << j          # pass j + 1 adds as many as all passes before it
    return sums, err


def _even(rgb, spp: int):
    """``rgb`` with the odd samples of each pixel's block set to 0 (the half-buffer ``A``)."""
    import drjit as dr

    lane = dr.arange(dr.uint32_array_t(dr.value_t(type(rgb))), dr.width(rgb)) % dr.opaque(
        dr.uint32_array_t(dr.value_t(type(rgb))), int(spp))
    return dr.select((lane & 1) == 0, rgb, 0.0)
