"""Preview PNGs read back with Mitsuba's Bitmap and compared with an independent numpy sRGB formula
(the ``standard`` view) and with OpenColorIO's own ACES processor built here (the ``aces`` view)."""

import struct

import mitsuba as mi
import numpy as np
import PyOpenColorIO as ocio
import pytest

from leafpipe.render.outputs.exr import write_exr
from leafpipe.render.outputs.preview import preview

H, W = 24, 40
# Published primaries and whites (x, y): ACEScg (AP1, ACES white) and Rec.709 (D65).
AP1 = ((0.713, 0.293), (0.165, 0.830), (0.128, 0.044))
ACES_WHITE = (0.32168, 0.33767)
REC709 = ((0.64, 0.33), (0.30, 0.60), (0.15, 0.06))
D65 = (0.3127, 0.3290)
BRADFORD = np.array([[0.8951, 0.2664, -0.1614], [-0.7502, 1.7135, 0.0367], [0.0389, -0.0685, 1.0296]])


def _xyz(xy) -> np.ndarray:
    x, y = xy
    return np.array([x / y, 1.0, (1.0 - x - y) / y])


def _rgb_to_xyz(primaries, white) -> np.ndarray:
    p = np.stack([_xyz(c) for c in primaries], axis=1)
    return p * np.linalg.solve(p, _xyz(white))


def _ap1_to_rec709() -> np.ndarray:
    """Linear ACEScg -> linear Rec.709, Bradford-adapted from the ACES white to D65."""
    lms = BRADFORD @ _xyz(D65) / (BRADFORD @ _xyz(ACES_WHITE))
    cat = np.linalg.inv(BRADFORD) @ np.diag(lms) @ BRADFORD
    return np.linalg.inv(_rgb_to_xyz(REC709, D65)) @ cat @ _rgb_to_xyz(AP1, ACES_WHITE)


def _expected_codes(rgb: np.ndarray, to_709: np.ndarray, ev: float) -> np.ndarray:
    """IEC 61966-2-1 sRGB of 2^EV * linear Rec.709, as 8-bit code values."""
    x = np.clip(2.0 ** ev * (rgb.astype(np.float64) @ to_709.T), 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1.0 / 2.4) - 0.055)
    return np.round(srgb * 255.0)


def _frame(seed: int) -> np.ndarray:
    """(H, W, 3) linear values: negatives, the linear toe, mid-tones and values above 1."""
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(0.0, 1.0, (H, W, 3)) ** 3 * 1.5
    rgb[0] = np.linspace(-0.01, 0.01, W)[:, None]   # around black and the linear segment
    return rgb.astype(np.float32)


def _read_png(path) -> np.ndarray:
    bitmap = mi.Bitmap(str(path))
    assert bitmap.pixel_format() == mi.Bitmap.PixelFormat.RGB
    assert bitmap.component_format() == mi.Struct.Type.UInt8
    return np.array(bitmap).astype(np.int64)


def _png_chunks(path) -> dict[bytes, bytes]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    chunks, i = {}, 8
    while i < len(data):
        (n,) = struct.unpack(">I", data[i:i + 4])
        chunks[data[i + 4:i + 8]] = data[i + 8:i + 8 + n]
        i += 12 + n
    return chunks


@pytest.mark.parametrize("space, ev", [("acescg", 0.0), ("acescg", 1.5), ("rec709", -1.0)])
def test_standard_view_pngs_are_srgb_of_the_exposed_linear_rec709(tmp_path, space, ev):
    src, out = tmp_path / "render", tmp_path / "preview"
    src.mkdir()
    frames = [_frame(1), _frame(2)]
    header = {"chromaticities": (*sum(AP1, ()), *ACES_WHITE)} if space == "acescg" else {}
    to_709 = _ap1_to_rec709() if space == "acescg" else np.eye(3)
    for i, rgb in enumerate(frames):
        write_exr(src / f"f.{1001 + i:04d}.exr", {c: rgb[..., k] for k, c in enumerate("RGB")},
                  header=header)
    (src / ".f.1003.tmp-otherhost-12.exr").write_bytes(b"a writer's temporary file")

    written = preview(src, out, exposure=ev, view="standard")

    assert [p.name for p in written] == ["f.1001.png", "f.1002.png", "contact_sheet.png"]
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in written)  # no temps left
    for p, rgb in zip(written, frames, strict=False):       # written ends with the contact sheet
        ihdr = _png_chunks(p)[b"IHDR"]
        assert struct.unpack(">IIBB", ihdr[:10]) == (W, H, 8, 2)        # 8-bit RGB
        assert b"sRGB" in _png_chunks(p)
        got = _read_png(p)
        assert np.abs(got - _expected_codes(rgb, to_709, ev)).max() <= 1, p.name
    # Thumbnails at full size (W <= 320) on black, 4 px gaps, two columns, a 16 px label strip under each.
    sheet = _read_png(written[-1])
    assert sheet.shape == (H + 16 + 8, 2 * W + 12, 3)
    np.testing.assert_array_equal(sheet[4:4 + H, 4:4 + W], _read_png(written[0]))
    np.testing.assert_array_equal(sheet[4:4 + H, 8 + W:8 + 2 * W], _read_png(written[1]))
    assert sheet[:4].max() == 0 and sheet[:, :4].max() == 0


def _write_frames(src, frames, header):
    src.mkdir()
    for i, rgb in enumerate(frames):
        write_exr(src / f"f.{1001 + i:04d}.exr", {c: rgb[..., k] for k, c in enumerate("RGB")}, header=header)


@pytest.mark.parametrize("space, ev", [("acescg", 0.0), ("acescg", 1.0), ("rec709", -0.5)])
def test_aces_view_pngs_are_ocios_display_view_of_the_exposed_linear(tmp_path, space, ev):
    frames = [_frame(3) * 4.0]                      # up to 6: highlights that the tone scale rolls off
    header = {"chromaticities": (*sum(AP1, ()), *ACES_WHITE)} if space == "acescg" else {}
    _write_frames(tmp_path / "render", frames, header)
    config = ocio.Config.CreateFromBuiltinConfig("studio-config-v2.2.0_aces-v1.3_ocio-v2.4")
    src_space = {"acescg": "ACEScg", "rec709": "Linear Rec.709 (sRGB)"}[space]
    proc = config.getProcessor(src_space, "sRGB - Display", "ACES 1.0 - SDR Video",
                               ocio.TRANSFORM_DIR_FORWARD).getDefaultCPUProcessor()
    want = np.ascontiguousarray(frames[0] * np.float32(2.0 ** ev), np.float32).reshape(-1, 3)
    proc.applyRGB(want)
    want = np.round(np.clip(want.reshape(frames[0].shape), 0.0, 1.0) * 255.0)

    written = preview(tmp_path / "render", tmp_path / "preview", exposure=ev)   # aces is the default view

    got = _read_png(written[0])
    assert np.abs(got - want).max() <= 1
    assert np.abs(got - _expected_codes(frames[0], _ap1_to_rec709() if space == "acescg" else np.eye(3), ev)).max() > 8   # not the sRGB clip


def test_header_preview_settings_apply_unless_given(tmp_path):
    frames = [_frame(4)]
    _write_frames(tmp_path / "render", frames, {"leafpipe/previewExposure": 1.0, "leafpipe/previewView": "standard"})
    from_header = _read_png(preview(tmp_path / "render", tmp_path / "a")[0])
    assert np.abs(from_header - _expected_codes(frames[0], np.eye(3), 1.0)).max() <= 1
    given = _read_png(preview(tmp_path / "render", tmp_path / "b", exposure=0.0, view="standard")[0])
    assert np.abs(given - _expected_codes(frames[0], np.eye(3), 0.0)).max() <= 1


def test_contact_sheet_labels_each_thumbnail_with_its_frame_number(tmp_path):
    black = np.zeros((H, W, 3), np.float32)
    _write_frames(tmp_path / "render", [black, black, black], {})
    sheet = _read_png(preview(tmp_path / "render", tmp_path / "preview")[-1])
    # Two columns, two rows of (H thumbnail + 16 px label strip), 4 px gaps.
    assert sheet.shape == (2 * (H + 16) + 12, 2 * W + 12, 3)
    strips = []
    for r, c in ((0, 0), (0, 1), (1, 0)):
        y, x = 4 + r * (H + 16 + 4), 4 + c * (W + 4)
        assert sheet[y:y + H, x:x + W].max() == 0                     # the (black) picture untouched
        strip = sheet[y + H:y + H + 16, x:x + W]
        cols = np.nonzero(strip.max(axis=(0, 2)) > 100)[0]
        assert cols.size, (r, c)                                      # light text drawn
        assert abs((cols[0] + cols[-1]) / 2 - (W - 1) / 2) <= 2       # centred under its thumbnail
        strips.append(strip)
    assert not np.array_equal(strips[0], strips[1]) and not np.array_equal(strips[1], strips[2])
    assert sheet[4 + H + 16 + 4:, 4 + W + 4:].max() == 0             # the empty fourth cell stays black
