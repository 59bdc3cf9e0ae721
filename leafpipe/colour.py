"""Colour values from shot configs, and the working / output colour spaces.

Leaf tints and light colours are written by artists as sRGB display values (``"#c8641e"`` or
``[0.78, 0.39, 0.12]``). The renderer works in *linear Rec.709* (sRGB primaries, D65, no transfer
curve) and converts to the output space when it writes the EXR; the output space is named by the
shot (``"acescg"``, the default, or ``"rec709"``) and its primaries are stamped into the file's
``chromaticities`` attribute so Nuke/OCIO interpret the pixels correctly.

The conversions are colour-science's: the sRGB decoding curve (IEC 61966-2-1 piecewise, not a pure
2.2 gamma) and :func:`colour.RGB_to_RGB` with the Bradford chromatic adaptation, which is what
the ACES/OCIO configs use for D65 -> ACES white (so Rec.709 red lands at (0.6131, 0.0701, 0.0206)
in ACEScg).
"""

from __future__ import annotations

import functools
import re
import warnings
from collections.abc import Sequence

import numpy as np

# Our space name -> colour-science RGB_COLOURSPACES key.
_SPACES = {"acescg": "ACEScg", "rec709": "ITU-R BT.709"}
_SRGB = "sRGB"  # source space of config colours (Rec.709 primaries, D65, sRGB curve)
_ADAPTATION = "Bradford"
_HEX = re.compile(r"^#([0-9a-fA-F]{3}|[0-9a-fA-F]{6})$")
ACCEPTED_FORMS = '"#RRGGBB", "#RGB" (sRGB hex) or a list of 3 sRGB floats in [0, 1]'
SPACES = tuple(_SPACES)
DEFAULT_SPACE = "acescg"


def _colour():
    """Import colour-science quietly (it warns about an absent matplotlib on import)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import colour
    return colour


def _space(space: str):
    try:
        key = _SPACES[space]
    except (KeyError, TypeError):
        raise ValueError(f"unknown colour space {space!r} (expected one of: "
                         f"{', '.join(SPACES)})") from None
    return _colour().RGB_COLOURSPACES[key]


@functools.lru_cache(maxsize=None)
def _matrix_709_to(space: str) -> np.ndarray:
    """3x3 matrix M with ``working = M @ linear709`` (Bradford-adapted)."""
    colour = _colour()
    target = _space(space)
    source = colour.RGB_COLOURSPACES["ITU-R BT.709"]
    m = colour.matrix_RGB_to_RGB(source, target, chromatic_adaptation_transform=_ADAPTATION)
    m = np.asarray(m, dtype=np.float64)
    m.setflags(write=False)
    return m


def rec709_to_working_matrix(space: str = DEFAULT_SPACE) -> np.ndarray:
    """The (read-only) 3x3 matrix taking linear Rec.709 RGB to ``space``: ``out = M @ rgb``."""
    return _matrix_709_to(space)


def rec709_to_working(rgb_linear709, space: str = DEFAULT_SPACE) -> np.ndarray:
    """Convert linear Rec.709 RGB (shape ``(..., 3)``) to linear ``space`` RGB.

    Args:
        rgb_linear709: array-like whose last axis holds R, G, B (linear, scene-referred).
        space: output space, one of :data:`SPACES`.

    Returns:
        float64 (or float32 if the input was float32) array of the same shape.
    """
    rgb = np.asarray(rgb_linear709)
    if rgb.shape[-1:] != (3,):
        raise ValueError(f"expected an array whose last axis has 3 entries (R, G, B), "
                         f"got shape {rgb.shape}")
    dtype = rgb.dtype if rgb.dtype in (np.float32, np.float64) else np.float64
    out = rgb.astype(np.float64) @ _matrix_709_to(space).T
    return out.astype(dtype, copy=False)


def srgb_to_working(rgb_srgb, space: str = DEFAULT_SPACE) -> np.ndarray:
    """Decode sRGB-encoded display values and convert them to linear ``space``.

    Args:
        rgb_srgb: array-like, last axis R, G, B, sRGB-encoded (nominally in [0, 1]).
        space: output space, one of :data:`SPACES`.

    Returns:
        float64 array of linear values, same shape.
    """
    colour = _colour()
    _space(space)  # validate before any work
    rgb = np.asarray(rgb_srgb, dtype=np.float64)
    if rgb.shape[-1:] != (3,):
        raise ValueError(f"expected an array whose last axis has 3 entries (R, G, B), "
                         f"got shape {rgb.shape}")
    linear709 = np.asarray(colour.cctf_decoding(rgb, function="sRGB"), dtype=np.float64)
    return linear709 @ _matrix_709_to(space).T


def parse_colour(value, space: str = DEFAULT_SPACE) -> np.ndarray:
    """Parse a config colour into linear RGB in ``space``.

    Args:
        value: ``"#RRGGBB"`` / ``"#RGB"`` sRGB hex (case-insensitive), or a sequence of three
            sRGB-encoded floats in [0, 1].
        space: output space, one of :data:`SPACES` (``"rec709"`` gives the renderer's linear
            Rec.709 working values).

    Returns:
        float64 array of shape (3,).

    Raises:
        ValueError: the value is none of the accepted forms; the message lists them.
    """
    if isinstance(value, str):
        m = _HEX.match(value.strip())
        if not m:
            raise ValueError(f"bad colour {value!r}: expected {ACCEPTED_FORMS}")
        digits = m.group(1)
        if len(digits) == 3:
            digits = "".join(c * 2 for c in digits)
        srgb = np.array([int(digits[i:i + 2], 16) for i in (0, 2, 4)], dtype=np.float64) / 255.0
    elif isinstance(value, (Sequence, np.ndarray)) and not isinstance(value, (bytes, bytearray)):
        items = list(value)
        if len(items) != 3 or not all(
                isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)
                for x in items):
            raise ValueError(f"bad colour {value!r}: expected {ACCEPTED_FORMS}")
        srgb = np.array(items, dtype=np.float64)
        if not np.all(np.isfinite(srgb)) or srgb.min() < 0.0 or srgb.max() > 1.0:
            raise ValueError(f"bad colour {value!r}: sRGB floats must lie in [0, 1] "
                             f"(expected {ACCEPTED_FORMS})")
    else:
        raise ValueError(f"bad colour {value!r}: expected {ACCEPTED_FORMS}")
    return srgb_to_working(srgb, space)


def linear_rec709(colour) -> list[float]:
    """A config colour as linear Rec.709 floats (the renderer's working space, the USD cache's
    colours): :func:`parse_colour` in ``"rec709"``."""
    return [float(x) for x in parse_colour(colour, "rec709")]


def chromaticities(space: str = DEFAULT_SPACE) -> tuple[float, float, float, float,
                                                        float, float, float, float]:
    """CIE xy of the primaries and white of ``space``: ``(rx, ry, gx, gy, bx, by, wx, wy)``.

    This is the tuple form OpenEXR's Python API takes for the ``chromaticities`` attribute.
    ACEScg: AP1 primaries with the ACES white (~D60, 0.32168, 0.33767); rec709: D65.
    """
    cs = _space(space)
    p = np.asarray(cs.primaries, dtype=np.float64)
    w = np.asarray(cs.whitepoint, dtype=np.float64)
    return (float(p[0, 0]), float(p[0, 1]), float(p[1, 0]), float(p[1, 1]),
            float(p[2, 0]), float(p[2, 1]), float(w[0]), float(w[1]))
