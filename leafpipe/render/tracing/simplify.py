"""Stochastic simplification of small leaves (Cook, Halstead, Planck & Ryu 2007), per (sub-)frame.

A leaf's RELATIVE SIZE ``r`` is its projected size in pixels (the longer diagonal of its quad,
``focal_px * L / z``) over the width of the blur footprint it is seen through: the pixel, the
depth-of-field circle of confusion ``c`` and the motion streak over the shutter ``m`` (pixels),
``r = s / sqrt(1 + c^2 + m^2)``. Depth of field and motion blur widen the footprint, so a blurred leaf
counts as smaller and is thinned more: its detail is blurred away anyway.

* Eq. (1), keep probability: ``p = clip((r / size_px)^2, min_keep, 1)``, so the survivors of the
  leaves smaller than ``size_px`` are about ``size_px`` across once enlarged.
* Eq. (2), per-leaf-stable fade: each leaf has one uniform ``u`` of (shot seed, leaf id)
  (:func:`leafpipe.rng.leaf_uniforms`, stream ``render.simplify``), the same in every frame. With
  ``q = p (1 + fade)`` and ``w = fade p`` its weight is ``k = clip((q - u) / w, 0, 1)``: 1 for most
  survivors, 0 for the leaves left out (``u >= q``), and in between for the ones fading, so a leaf
  shrinks away over a range of distance instead of popping. The fraction kept (``k > 0``) is
  ``min(q, 1)``; a leaf with ``p = 1`` has ``k = 1`` whatever its ``u``.
* Eq. (3), area correction: its area is scaled by ``a = k / M(q)``, ``M(q) = E_u[k] = G(q) -
  G(q - 1)`` with ``G(x) = 0, x^2 / (2w), x - w/2`` for ``x < 0, x <= w, x > w``, so ``E_u[a] = 1``:
  the expected area (the coverage of sub-pixel leaves that do not overlap) is kept. The quad is
  scaled by ``sqrt(a)`` about its centre; a leaf left out collapses to its centre (a degenerate quad
  no ray hits).
* Eq. (4), contrast: a pixel averaging ``n`` leaves of tint variance ``sigma^2`` varies by
  ``sigma^2 / n`` from pixel to pixel; with ``n p`` enlarged survivors it would vary by
  ``sigma^2 / (n p)``. Each survivor's tint is pulled towards its species' mean tint by ``sqrt(p)``,
  which keeps ``sigma^2 / n`` (Cook et al.'s variance-preserving colour correction).

The USD cache and the simulation keep every leaf: only the rendered positions and tints change.
"""

from __future__ import annotations

import numpy as np

STREAM = "render.simplify"


def keep_probability(r, size_px: float, min_keep: float):
    """Eq. (1): the keep probability of relative size ``r`` (numpy or Dr.Jit)."""
    import drjit as dr

    x = (r / size_px) ** 2 if isinstance(r, np.ndarray) else dr.square(r / size_px)
    return np.clip(x, min_keep, 1.0) if isinstance(r, np.ndarray) else dr.clip(x, min_keep, 1.0)


def expected_weight(q, w):
    """Eq. (3)'s ``M(q) = E_u[clip((q - u) / w, 0, 1)]`` for ``u`` uniform in [0, 1) (numpy or Dr.Jit;
    ``w`` a number or an array like ``q``)."""
    import drjit as dr

    def g(x):
        if isinstance(x, np.ndarray):
            return np.where(x < 0, 0.0, np.where(x <= w, x * x / (2 * w), x - 0.5 * w))
        return dr.select(x < 0, 0.0, dr.select(x <= w, x * x / (2 * w), x - 0.5 * w))

    return g(q) - g(q - 1.0)


def leaf_weight(p, u, fade: float):
    """Eq. (2): ``k = clip((p (1 + fade) - u) / (fade p), 0, 1)`` (numpy or Dr.Jit)."""
    import drjit as dr

    t = (p * (1.0 + fade) - u) / (fade * p)
    return np.clip(t, 0.0, 1.0) if isinstance(t, np.ndarray) else dr.clip(t, 0.0, 1.0)


def relative_size(centre, diag, velocity, cam, optics, shutter_frames: float, fps: float):
    """Relative size ``r`` of leaves (module docstring), Dr.Jit.

    Args:
        centre, diag: mi.Vector3f centres and mi.Float longer diagonals (m) of the quads.
        velocity: mi.Vector3f (m/s) or None.
        cam: the :class:`leafpipe.scene.camera.CameraState` at the (sub-)frame.
        optics: ``(aperture_diameter_m, focus_distance_m)``; diameter 0 for a pinhole.
        shutter_frames: the shutter interval in frames.
        fps: frames per second.
    """
    import drjit as dr
    import mitsuba as mi

    o, f = (mi.Vector3f(*(float(x) for x in v)) for v in (cam.origin, cam.forward))
    fpx = float(cam.focal_px)
    z = dr.maximum(dr.dot(centre - o, f), 1e-3)
    s = fpx * diag / z
    aperture, focus = optics
    coc = fpx * aperture * dr.abs(z - focus) / (z * max(focus, 1e-3)) if aperture > 0 else mi.Float(0.0)
    streak = mi.Float(0.0)
    if velocity is not None and shutter_frames > 0:
        v_perp = velocity - dr.dot(velocity, f) * f
        streak = fpx * dr.norm(v_perp) * (shutter_frames / fps) / z
    return s / dr.sqrt(1.0 + dr.square(coc) + dr.square(streak))


class Simplifier:
    """Simplifies the leaf quads of every (sub-)frame of one shot (module docstring)."""

    def __init__(self, shot, leaf_ids: np.ndarray, tint: np.ndarray, species: np.ndarray):
        import mitsuba as mi

        from leafpipe.rng import leaf_uniforms

        s = shot.render.simplify
        self.size_px, self.min_keep, self.fade, self.contrast = s.size_px, s.min_keep, s.fade, s.contrast
        cam = shot.camera
        self.optics = ((cam.focal_length_mm / 1000.0) / cam.f_stop if cam.f_stop > 0 else 0.0,
                       float(cam.focus_distance_m or 1.0))
        mb = shot.render.motion_blur
        self.shutter = float(mb.shutter_deg) / 360.0
        self.fps = float(shot.frames.rate)
        self.u = leaf_uniforms(int(shot.seed), mi.UInt32(np.asarray(leaf_ids, np.uint32)), STREAM, 1)[0]
        tint = np.asarray(tint, np.float64).reshape(-1, 3)
        species = np.asarray(species).reshape(-1)
        mean = np.zeros_like(tint)
        for sp in np.unique(species):
            mean[species == sp] = tint[species == sp].mean(axis=0)
        self.tint, self.mean = mi.Vector3f(*tint.T.astype(np.float32)), mi.Vector3f(*mean.T.astype(np.float32))

    def keep(self, positions, velocity, cam):
        """``(p, k)``: keep probability and weight (mi.Float, one per leaf) of the flat (12N,) quads."""
        centre, diag = _centres(positions)
        r = relative_size(centre, diag, velocity, cam, self.optics, self.shutter, self.fps)
        p = keep_probability(r, self.size_px, self.min_keep)
        return p, leaf_weight(p, self.u, self.fade)

    def apply(self, positions, velocity, cam):
        """``(positions, tint, k)``: the simplified flat (12N,) quads (mi.Float), the leaves' tints
        (mi.Vector3f, N) and weights ``k`` (mi.Float, 0: left out) of the flat (12N,) ``positions``
        seen by ``cam``."""
        import drjit as dr
        import mitsuba as mi

        p, k = self.keep(positions, velocity, cam)
        scale = dr.sqrt(k / area_normaliser(p, self.fade))
        centre, _ = _centres(positions)
        idx = dr.arange(mi.UInt32, dr.width(positions) // 3)
        leaf = idx // 4
        v = dr.gather(mi.Vector3f, positions, idx)
        c, sc = dr.gather(mi.Vector3f, centre, leaf), dr.gather(mi.Float, scale, leaf)
        out = dr.empty(mi.Float, dr.width(positions))
        new = c + sc * (v - c)
        for j in range(3):
            dr.scatter(out, new[j], 3 * idx + j)
        tint = self.tint
        if self.contrast:
            tint = self.mean + dr.sqrt(p) * (self.tint - self.mean)
        dr.eval(out, tint, k)
        return out, tint, k


def _centres(positions):
    """Centres (mi.Vector3f) and longer diagonals (mi.Float) of the quads of a flat (12N,) buffer."""
    import drjit as dr
    import mitsuba as mi

    q = dr.arange(mi.UInt32, dr.width(positions) // 12)
    p = [dr.gather(mi.Vector3f, positions, 4 * q + j) for j in range(4)]
    centre = 0.25 * (p[0] + p[1] + p[2] + p[3])
    return centre, dr.maximum(dr.norm(p[2] - p[0]), dr.norm(p[3] - p[1]))


def face_tints(tint, order) -> object:
    """The ``face_tint`` buffer (mi.Float, 2 faces x 3 per quad) of the quads of leaves ``order``
    (mi.UInt32, or None: all) from per-leaf tints ``tint`` (mi.Vector3f)."""
    import drjit as dr
    import mitsuba as mi

    n = dr.width(tint) if order is None else dr.width(order)
    f = dr.arange(mi.UInt32, 2 * n)
    leaf = f // 2 if order is None else dr.gather(mi.UInt32, order, f // 2)
    t = dr.gather(mi.Vector3f, tint, leaf)
    out = dr.empty(mi.Float, 6 * n)
    for j in range(3):
        dr.scatter(out, t[j], 3 * f + j)
    return out


def area_normaliser(p, fade: float):
    """``M`` of Eq. (3) at keep probability ``p``: ``E_u[k]`` with ``q = p (1 + fade)``, ``w = fade p``."""
    return expected_weight(p * (1.0 + fade), fade * p)


def survivor_fraction(p: np.ndarray, w: float) -> np.ndarray:
    """The fraction of leaves kept (``k > 0``) at keep probability ``p``: ``min(p (1 + w), 1)``."""
    return np.minimum(np.asarray(p, np.float64) * (1.0 + w), 1.0)

