"""Pixel reconstruction filters by importance sampling: ``box``, ``gaussian``, ``blackman-harris``.

A filtered pixel is ``I(c) = integral f(x - c) L(x) dx / integral f`` over the image plane. With
the camera ray's offset from the pixel centre drawn from the density ``f / integral f``
(filter importance sampling, Ernst et al. 2006; what Cycles does), every sample's weight is 1: the
pixel stays the plain mean of its own samples, so the fixed-order block reduction of
:mod:`.accumulate` (no film, no atomic splats into neighbours) is kept unchanged and the frame stays
bit-identical across reruns. The filters are separable, ``f(x, y) = f1(x) f1(y)``, and positive, so
the density exists; each axis is drawn by the inverse of the tabulated CDF of ``f1``.

* ``box``: ``f1 = 1`` on ``[-1/2, 1/2]`` (the uniform jitter leafpipe always had).
* ``gaussian``: standard deviation :data:`GAUSS_SIGMA_PX` (0.5 px), cut at :data:`RADIUS_PX` (3 sigma).
* ``blackman-harris``: the 4-term Blackman-Harris window over ``[-RADIUS_PX, RADIUS_PX]`` (its
  standard deviation is about 0.42 px).

Samples of a pixel then reach up to 1.5 px from its centre, into its neighbours: the beauty, the
AOVs and the Cryptomatte coverage of a pixel are all filtered alike (they come from the same samples).
"""

from __future__ import annotations

import numpy as np

FILTERS = ("box", "gaussian", "blackman-harris")
RADIUS_PX = 1.5
GAUSS_SIGMA_PX = 0.5
_BH = (0.35875, 0.48829, 0.14128, 0.01168)
TABLE_SIZE = 1025           # inverse-CDF nodes: u = k / (TABLE_SIZE - 1)
_FINE = 1 << 16             # bins of the tabulated CDF


def profile(name: str, x: np.ndarray) -> np.ndarray:
    """The 1-D filter ``f1(x)`` (not normalised) of ``name`` at offsets ``x`` in pixels."""
    x = np.asarray(x, np.float64)
    if name == "box":
        return (np.abs(x) <= 0.5).astype(np.float64)
    inside = np.abs(x) <= RADIUS_PX
    if name == "gaussian":
        return np.where(inside, np.exp(-0.5 * (x / GAUSS_SIGMA_PX) ** 2), 0.0)
    if name == "blackman-harris":
        t = 2.0 * np.pi * (x / (2.0 * RADIUS_PX) + 0.5)
        a0, a1, a2, a3 = _BH
        return np.where(inside, a0 - a1 * np.cos(t) + a2 * np.cos(2 * t) - a3 * np.cos(3 * t), 0.0)
    raise ValueError(f"unknown pixel filter {name!r} (known: {', '.join(FILTERS)})")


def inverse_cdf(name: str) -> np.ndarray:
    """(TABLE_SIZE,) float32 offsets in pixels: node ``k`` is the offset whose CDF is ``k / (TABLE_SIZE - 1)``."""
    r = 0.5 if name == "box" else RADIUS_PX
    edges = np.linspace(-r, r, _FINE + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    cdf = np.concatenate([[0.0], np.cumsum(profile(name, mid))])
    cdf /= cdf[-1]
    return np.interp(np.linspace(0.0, 1.0, TABLE_SIZE), cdf, edges).astype(np.float32)


def offsets(name: str, u):
    """Offsets from the pixel centre (Dr.Jit Point2f, pixels) of the uniforms ``u`` (Point2f in [0, 1)):
    each axis through the filter's inverse CDF, linearly interpolated between its nodes."""
    import drjit as dr
    import mitsuba as mi

    if name == "box":
        return mi.Point2f(u.x - 0.5, u.y - 0.5)
    table = mi.Float(inverse_cdf(name))
    last = TABLE_SIZE - 1

    def axis(v):
        t = dr.clip(v, 0.0, 1.0) * last
        k = mi.UInt32(dr.minimum(mi.Float(dr.floor(t)), last - 1))
        f = t - mi.Float(k)
        return dr.lerp(dr.gather(mi.Float, table, k), dr.gather(mi.Float, table, k + 1), f)

    return mi.Point2f(axis(u.x), axis(u.y))
