"""Procedural leaf textures: opacity silhouettes and a vein/mottle detail map, per species.

Everything is generated here from closed-form shapes (no image files), deterministically.

UV convention (the one Mitsuba's ``bitmap`` texture uses): array row ``i`` holds ``v = (i + 0.5) /
size`` and column ``j`` holds ``u = (j + 0.5) / size``; the petiole (stem) starts at ``v = 0`` and
the blade tip points to ``v = 1``; the midrib lies on ``u = 0.5``. (Row 0 is the *first* row of the
array, i.e. the top of an image viewer; flip rows to look at a leaf upright.)

Shapes are defined by a point-in-leaf test on a fine grid and box-filtered (``_SS`` x ``_SS``
supersampling per texel), which anti-aliases the edge. The detail map is a greyscale multiplier in
[0.6, 1] for the per-leaf tint: a low-frequency mottle, a midrib, lateral (pinnate) or radiating
(palmate) veins, and a slightly darker margin. It is defined over the whole cell, not only inside
the silhouette, so bilinear/mip filtering at the edge never pulls in a foreign value.
"""

from __future__ import annotations

import numpy as np

from leafpipe.scene.species import SPECIES
_SS = 4                 # supersamples per texel axis for the opacity box filter
_STEM_HALF_WIDTH = 0.011
_STEM_START = 0.02      # petiole base: a 2 % gap keeps the texel row at v = 0 (and its wrap) clear
_DETAIL_MIN, _DETAIL_MAX = 0.6, 1.0


def _grid(size: int, ss: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) sample positions, shape (size*ss, size*ss); row index follows v."""
    n = size * ss
    t = (np.arange(n, dtype=np.float64) + 0.5) / n
    v, u = np.meshgrid(t, t, indexing="ij")
    return u, v


def _box_down(mask: np.ndarray, ss: int) -> np.ndarray:
    n = mask.shape[0] // ss
    return mask.reshape(n, ss, n, ss).mean(axis=(1, 3))


def _check_size(size: int) -> int:
    if int(size) != size or int(size) < 8:
        raise ValueError(f"atlas size must be an integer >= 8 texels, got {size!r}")
    return int(size)


def _index(species: str) -> int:
    try:
        return SPECIES.index(species)
    except ValueError:
        raise ValueError(f"unknown leaf species {species!r} (expected one of: "
                         f"{', '.join(SPECIES)})") from None


# ---------------------------------------------------------------------------------------------
# Silhouettes: inside(u, v) -> bool, plus where the blade starts (for the stem).
# ---------------------------------------------------------------------------------------------

# Blade spans v in [_V_BASE, _V_TIP] for the pinnate species; the petiole runs from v=0 to it.
_PINNATE = {"oak": (0.16, 0.97), "birch": (0.20, 0.96)}
# Maple: palmate, lobes radiate from this point.
_MAPLE_CENTRE = (0.5, 0.30)
# Maple lobes: (angle from +v in degrees, length, half-width in degrees). The lower pair points
# down and out; the sinus between the lower lobes holds the petiole.
_MAPLE_LOBES = ((0.0, 0.66, 32.0), (57.0, 0.56, 31.0), (-57.0, 0.56, 31.0),
                (120.0, 0.35, 27.0), (-120.0, 0.35, 27.0))
_MAPLE_BODY = 0.18      # radius of the central disc: sets how deep the sinuses cut


def _stem(u: np.ndarray, v: np.ndarray, v_end: float) -> np.ndarray:
    # A slightly curved petiole from (0.5, 0) to (0.5, v_end), thinning towards the blade.
    t = np.clip(v / v_end, 0.0, 1.0)
    centre = 0.5 + 0.012 * np.sin(np.pi * t)
    half = _STEM_HALF_WIDTH * (1.15 - 0.35 * t)
    return (v >= _STEM_START) & (v <= v_end + 0.02) & (np.abs(u - centre) <= half)


def _pinnate_width(species: str, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Half-width of the blade at relative position t in [0, 1] along the midrib (0 = base).

    ``x`` (distance from the midrib) only tilts the oak's lobes towards the tip; the point is
    inside the blade when ``x <= width``.
    """
    tt = np.clip(t, 0.0, 1.0)
    if species == "birch":
        # Ovate, widest at ~35 % of the length, tapering to an acuminate tip; rounded base.
        env = 0.37 * (tt ** 0.45) * ((1.0 - tt) ** 1.1) / (0.29 ** 0.45 * 0.71 ** 1.1)
        # Doubly serrate margin, teeth pointing towards the tip: each tooth rises slowly from
        # below and drops steeply above its point.
        frac = lambda x: x - np.floor(x)  # noqa: E731
        teeth = 0.045 * (1.0 - frac(tt * 12.0)) + 0.018 * (1.0 - frac(tt * 36.0))
        return env * (1.0 - teeth * np.clip(tt * 8.0, 0.0, 1.0))
    # Oak: obovate envelope, 5 broad rounded lobes a side with narrow deep sinuses.
    env = 0.36 * (tt ** 0.7) * ((1.0 - tt) ** 0.35) / (0.667 ** 0.7 * 0.333 ** 0.35)
    lobe = np.abs(np.sin(np.pi * ((tt - 0.45 * x) * 4.4 + 0.15)))
    lobe = 1.0 - (1.0 - lobe) ** 2.5    # rounded lobes, narrow sinuses
    return env * (0.30 + 0.70 * lobe)


def _inside(species: str, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    if species == "maple":
        cu, cv = _MAPLE_CENTRE
        x, y = u - cu, v - cv
        r = np.hypot(x, y)
        theta = np.degrees(np.arctan2(x, y))        # 0 along +v, positive towards +u
        reach = np.full_like(r, _MAPLE_BODY)
        for ang, length, half in _MAPLE_LOBES:
            # Each lobe: a broad pointed blade on its axis plus two coarse side teeth, all
            # "spikes" of angular profile (1 - |d|)^p (pointed tips, rounded sinuses between).
            for off, frac_len, frac_half, power in ((0.0, 1.0, 1.0, 0.75),
                                                    (0.55, 0.72, 0.28, 1.0),
                                                    (-0.55, 0.72, 0.28, 1.0)):
                centre = ang + off * half
                d = np.abs((theta - centre + 180.0) % 360.0 - 180.0) / (half * frac_half)
                prof = np.clip(1.0 - d, 0.0, 1.0) ** power
                reach = np.maximum(reach, length * frac_len * prof)
        blade = r <= reach
        return blade | _stem(u, v, cv)
    v0, v1 = _PINNATE[species]
    x = np.abs(u - 0.5)
    t = (v - v0) / (v1 - v0)
    blade = (t >= 0.0) & (t <= 1.0) & (x <= _pinnate_width(species, t, x))
    return blade | _stem(u, v, v0)


def leaf_opacity(species: str, size: int = 256) -> np.ndarray:
    """Anti-aliased silhouette of one leaf, petiole included.

    Args:
        species: one of :data:`SPECIES`.
        size: texels per side.

    Returns:
        float32 (size, size) in [0, 1]; rows follow v (stem at row 0), columns follow u.
    """
    _index(species)
    u, v = _grid(_check_size(size), _SS)
    return _box_down(_inside(species, u, v).astype(np.float32), _SS).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Detail (albedo multiplier)
# ---------------------------------------------------------------------------------------------

def _line(dist: np.ndarray, half_width: float) -> np.ndarray:
    """Soft vein profile: 1 on the vein, falling to 0 a few half-widths away."""
    return np.exp(-0.5 * (dist / half_width) ** 2)


def _mottle(u: np.ndarray, v: np.ndarray, k: int) -> np.ndarray:
    # A fixed sum of incommensurate sinusoids: smooth, deterministic, in [-1, 1].
    f = ((3.1, 2.3, 0.7), (5.7, -4.1, 1.9), (-8.3, 7.7, 4.2), (13.1, 11.3, 2.6))
    m = sum(np.sin(2 * np.pi * (a * u + b * v) + c + k) for a, b, c in f)
    return m / len(f)


def leaf_albedo_variation(species: str, size: int = 256) -> np.ndarray:
    """Greyscale vein/mottle multiplier for the per-leaf tint.

    Args:
        species: one of :data:`SPECIES`.
        size: texels per side.

    Returns:
        float32 (size, size) in [0.6, 1], same UV layout as :func:`leaf_opacity`.
    """
    k = _index(species)
    u, v = _grid(_check_size(size))
    x = u - 0.5
    veins = np.zeros_like(u)
    if species == "maple":
        cu, cv = _MAPLE_CENTRE
        y = v - cv
        r = np.hypot(x, y)
        theta = np.arctan2(x, y)
        for ang, length, half in _MAPLE_LOBES:
            a = np.radians(ang)
            sector = np.abs((np.degrees(theta) - ang + 180.0) % 360.0 - 180.0) < half
            along = r * np.cos(theta - a)
            perp = np.abs(r * np.sin(theta - a))
            on = (along > 0) & (along < length)
            w = 0.006 * (1.0 - 0.6 * np.clip(along / length, 0, 1))
            veins = np.maximum(veins, np.where(on, _line(perp, w), 0.0))
            # Secondary veins leaving each primary at 45 degrees towards its tip, both sides.
            s = 0.055
            q = along - perp
            dist = np.abs(((q + s / 2) % s) - s / 2) / np.sqrt(2.0)
            sec = on & sector & (along > 0.03)
            sec &= perp < 0.45 * length * (1.0 - along / length)
            veins = np.maximum(veins, 0.5 * np.where(sec, _line(dist, 0.003), 0.0))
        stem = _line(np.abs(x), 0.007) * (v < cv)
        veins = np.maximum(veins, stem)
    else:
        v0, v1 = _PINNATE[species]
        t = (v - v0) / (v1 - v0)
        midrib = _line(np.abs(x), 0.007 * (1.0 - 0.6 * np.clip(t, 0, 1)))
        # Lateral veins: straight, parallel, climbing at ~40-50 degrees from the midrib.
        spacing = 0.072 if species == "birch" else 0.095
        slope = 1.0 if species == "birch" else 0.8
        q = v - slope * np.abs(x)
        dist = np.abs(((q + spacing / 2) % spacing) - spacing / 2) / np.hypot(1.0, slope)
        lateral = _line(dist, 0.0035) * (t > 0.03) * (t < 0.95)
        veins = np.maximum(midrib, 0.6 * lateral)
    # Darker margin: a gentle fall-off with distance from the midrib (or the palmate centre).
    if species == "maple":
        rr = np.hypot(x, v - _MAPLE_CENTRE[1]) / 0.6
    else:
        rr = np.abs(x) / 0.4
    edge = np.clip(rr, 0.0, 1.0) ** 2
    base = 0.85 + 0.05 * _mottle(u, v, k) - 0.12 * edge
    detail = base + (1.0 - base) * veins
    return np.clip(detail, _DETAIL_MIN, _DETAIL_MAX).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Atlas
# ---------------------------------------------------------------------------------------------

def species_uv_rect(index: int) -> tuple[float, float]:
    """The u range ``(u0, u1)`` of species ``index`` (0, 1, 2 in :data:`SPECIES` order) in the atlas.

    A leaf's atlas coordinate is ``(u0 + u * (u1 - u0), v)``; v spans the whole atlas.
    """
    if not 0 <= int(index) < len(SPECIES):
        raise ValueError(f"species index must be in [0, {len(SPECIES)}), got {index}")
    n = len(SPECIES)
    return int(index) / n, (int(index) + 1) / n


def build_atlas(size: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """The three species side by side (in :data:`SPECIES` order).

    Returns:
        ``(opacity, detail)``, each float32 (size, size * 3).
    """
    opacity = np.concatenate([leaf_opacity(s, size) for s in SPECIES], axis=1)
    detail = np.concatenate([leaf_albedo_variation(s, size) for s in SPECIES], axis=1)
    return opacity, detail


def atlas_images(size: int = 256) -> dict[str, np.ndarray]:
    """Atlas arrays ready for ``mi.Bitmap``: ``{"opacity": ..., "detail": ...}``.

    Each is a C-contiguous float32 (size, size * 3, 1) single-channel image in Mitsuba's row order
    (row 0 = v = 0), to be loaded with ``raw=True`` (the values are linear data, not sRGB).
    """
    opacity, detail = build_atlas(size)
    return {"opacity": np.ascontiguousarray(opacity[..., None]),
            "detail": np.ascontiguousarray(detail[..., None])}
