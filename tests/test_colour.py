"""Colour parsing and conversions against published reference values."""

import numpy as np
import pytest

from leafpipe import colour as cu

# sRGB decoding (IEC 61966-2-1): ((c + 0.055) / 1.055) ** 2.4 above 0.04045, c / 12.92 below.
def _srgb_decode(c):
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_grey_hex_decodes_to_published_linear_value():
    # 128/255 -> 0.2158605 (sRGB spec); rec709 keeps grey grey.
    np.testing.assert_allclose(cu.parse_colour("#808080", "rec709"), [0.2158605] * 3, atol=1e-6)


def test_short_hex_and_case():
    np.testing.assert_allclose(cu.parse_colour("#f80", "rec709"),
                               cu.parse_colour("#FF8800", "rec709"), atol=0)
    np.testing.assert_allclose(cu.parse_colour("#ff8800", "rec709"),
                               _srgb_decode([1.0, 0x88 / 255, 0.0]), atol=1e-9)


def test_float_list_matches_closed_form_decode():
    vals = [0.02, 0.5, 0.9]   # 0.02 is on the linear segment of the curve
    np.testing.assert_allclose(cu.parse_colour(vals, "rec709"), _srgb_decode(vals), atol=1e-9)


def test_rec709_red_in_acescg():
    # The ACES (Bradford) Rec.709 -> AP1 matrix's first column: 0.6131, 0.0701, 0.0206.
    out = cu.rec709_to_working([1.0, 0.0, 0.0], "acescg")
    np.testing.assert_allclose(out, [0.6131, 0.0701, 0.0206], atol=2e-4)


def test_white_maps_to_white_and_batches():
    # Chromatic adaptation must send the source white (1,1,1) to the target white (1,1,1).
    rgb = np.ones((4, 5, 3), dtype=np.float32)
    out = cu.rec709_to_working(rgb, "acescg")
    assert out.shape == (4, 5, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out, 1.0, atol=1e-5)
    np.testing.assert_allclose(cu.rec709_to_working(rgb, "rec709"), rgb, atol=0)


def test_parse_colour_default_space_is_acescg():
    lin709 = _srgb_decode([1.0, 0.0, 0.0])
    np.testing.assert_allclose(cu.parse_colour("#ff0000"), cu.rec709_to_working(lin709, "acescg"),
                               atol=1e-9)


def test_chromaticities():
    np.testing.assert_allclose(cu.chromaticities("acescg"),
                               (0.713, 0.293, 0.165, 0.830, 0.128, 0.044, 0.32168, 0.33767),
                               atol=1e-6)
    np.testing.assert_allclose(cu.chromaticities("rec709"),
                               (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290), atol=1e-4)


@pytest.mark.parametrize("bad", ["808080", "#80808", "#ggg", "#12345678", "", [0.1, 0.2],
                                 [0.1, 0.2, 1.5], [0.1, "a", 0.3], 7, None])
def test_bad_colour_lists_accepted_forms(bad):
    with pytest.raises(ValueError, match=r"#RRGGBB.*#RGB.*3 sRGB floats"):
        cu.parse_colour(bad)


def test_unknown_space_lists_known_ones():
    with pytest.raises(ValueError, match="acescg, rec709"):
        cu.chromaticities("p3")
