"""sRGB PNG previews and a labelled contact sheet of an EXR sequence (for dailies, not for grading).

The picture is the EXR's ``denoised.R/G/B`` layer when present (see :mod:`.denoise`), else its
raw beauty ``R/G/B``; ``layer="beauty"`` forces the raw one. Either is linear in the space its
``chromaticities`` name (ACEScg or Rec.709, matched against :func:`leafpipe.colour.chromaticities`),
and is scaled by ``2**exposure``. Two views (:data:`VIEWS`):

- ``"aces"`` (default): OpenColorIO's built-in ACES studio config (:data:`OCIO_CONFIG`, pinned so
  that a newer OpenColorIO shows the same picture), from ``ACEScg`` or ``Linear Rec.709 (sRGB)`` to
  the display ``sRGB - Display``, view ``ACES 1.0 - SDR Video`` (the ACES 1.0 output transform: a
  filmic tone scale, highlights roll off instead of clipping).
- ``"standard"``: no tone mapping: back to linear Rec.709 with the inverse of
  :func:`leafpipe.colour.rec709_to_working_matrix`, clipped to [0, 1] and sRGB-encoded with
  colour-science's IEC 61966-2-1 curve.

Exposure and view come from the arguments, else from the EXR header's ``leafpipe/previewExposure``
and ``leafpipe/previewView`` (written by ``leafpipe render`` from the shot's ``outputs.preview``),
else 0 EV and ``"aces"``. PNGs (8-bit RGB, tagged sRGB) are written synchronously by Mitsuba's
:class:`mitsuba.Bitmap` through :func:`leafpipe.atomic.atomic_output`.
"""

from __future__ import annotations

import functools
import re
from pathlib import Path

import numpy as np

from leafpipe.errors import InputError

VIEWS = ("aces", "standard")
OCIO_CONFIG = "studio-config-v2.2.0_aces-v1.3_ocio-v2.4"
OCIO_DISPLAY, OCIO_VIEW = "sRGB - Display", "ACES 1.0 - SDR Video"
# display -> (OCIO display, colour-science encoding of the standard view): the PNGs are for sRGB
# monitors, the movies for a review room's Rec.709 display (BT.1886, what their BT.709 tags say)
DISPLAYS = {"srgb": ("sRGB - Display", "sRGB"), "rec709": ("Rec.1886 Rec.709 - Display", "ITU-R BT.1886")}
OCIO_SOURCE = {"acescg": "ACEScg", "rec709": "Linear Rec.709 (sRGB)"}   # our space -> OCIO colour space
_FRAME = re.compile(r"^(?P<head>.*?)(?P<num>-?\d+)(?P<tail>\.exr)$", re.IGNORECASE)


def sequence_files(src: str | Path) -> list[Path]:
    """The EXR files of a directory, or of the sequence whose first file is ``src``.

    Hidden files are skipped: they are temporary files of writers (``.stem.tmp-HOST-PID.exr``).
    """
    src = Path(src)
    if src.is_dir():
        files = sorted(p for p in src.glob("*.exr") if not p.name.startswith("."))
    elif src.is_file():
        m = _FRAME.match(src.name)
        if not m:
            return [src]
        pat = re.compile(re.escape(m.group("head")) + r"-?\d+" + re.escape(m.group("tail")) + "$", re.IGNORECASE)
        files = sorted(p for p in src.parent.iterdir() if pat.match(p.name))
        files = [p for p in files if p.name >= src.name] or [src]
    else:
        raise InputError(f"{src}: no such EXR file or directory")
    if not files:
        raise InputError(f"{src}: no .exr files found")
    return files


def space_of(header: dict) -> str:
    """Our name of the colour space whose primaries the header's ``chromaticities`` hold."""
    from leafpipe.colour import SPACES, chromaticities

    chrom = header.get("chromaticities")
    if chrom is None:
        return "rec709"      # OpenEXR's default chromaticities are Rec.709 / D65
    got = np.asarray(chrom, np.float64)
    for s in SPACES:
        if np.allclose(got, chromaticities(s), atol=1e-4):
            return s
    raise InputError(f"unknown EXR chromaticities {tuple(got.round(4))} (expected those of: {', '.join(SPACES)})")


def srgb_encode(x: np.ndarray, display: str = "srgb") -> np.ndarray:
    """Linear [0, 1] -> display-encoded [0, 1]: sRGB (IEC 61966-2-1) or, ``display="rec709"``, the
    inverse BT.1886 EOTF (colour-science's ``cctf_encoding``)."""
    from leafpipe.colour import _colour

    return np.asarray(_colour().cctf_encoding(np.clip(x, 0.0, 1.0), function=DISPLAYS[display][1]), np.float64)


def display_channels(channels, layer: str = "auto") -> list[str]:
    """The three channels a preview shows: ``denoised.R/G/B`` when present (``layer="auto"``), or
    the raw beauty ``R/G/B`` (``layer="beauty"``, or no denoised layer)."""
    den = [f"denoised.{c}" for c in "RGB"]
    if layer == "auto" and all(c in channels for c in den):
        return den
    return list("RGB")


def preview_settings(header: dict, exposure: float | None = None, view: str | None = None) -> tuple[float, str]:
    """The exposure (EV) and view to show: the arguments, else the header's ``leafpipe/previewExposure``
    and ``leafpipe/previewView``, else 0 and ``"aces"``."""
    exposure = header.get("leafpipe/previewExposure", 0.0) if exposure is None else exposure
    view = header.get("leafpipe/previewView", "aces") if view is None else view
    if view not in VIEWS:
        raise InputError(f"unknown preview view {view!r} (expected one of: {', '.join(VIEWS)})")
    return float(exposure), str(view)


@functools.lru_cache(maxsize=None)
def _ocio_processor(space: str, display: str = "srgb"):
    """OpenColorIO's CPU processor from our working ``space`` through the ACES 1.0 SDR view of
    ``display`` (:data:`DISPLAYS`)."""
    import PyOpenColorIO as ocio

    config = ocio.Config.CreateFromBuiltinConfig(OCIO_CONFIG)
    transform = ocio.DisplayViewTransform(src=OCIO_SOURCE[space], display=DISPLAYS[display][0], view=OCIO_VIEW)
    return config.getProcessor(transform).getDefaultCPUProcessor()


def aces_view(rgb: np.ndarray, space: str, display: str = "srgb") -> np.ndarray:
    """Linear ``space`` RGB (..., 3) -> display-referred [0, 1] through OCIO's ACES view (sRGB, or
    ``display="rec709"``: Rec.709 primaries, BT.1886)."""
    img = np.ascontiguousarray(rgb, np.float32).reshape(-1, 3)
    _ocio_processor(space, display).applyRGB(img)
    return np.clip(img.reshape(rgb.shape), 0.0, 1.0)


def to_display(channels: dict, header: dict, exposure: float | None = None, layer: str = "auto",
               view: str | None = None, display: str = "srgb") -> np.ndarray:
    """The EXR's denoised (else raw) beauty as an 8-bit image (H, W, 3) through ``view`` for
    ``display`` (:data:`DISPLAYS`: ``"srgb"`` for the PNGs, ``"rec709"`` for the movies); see
    :func:`display_channels` and :func:`preview_settings`."""
    from leafpipe.colour import rec709_to_working_matrix

    exposure, view = preview_settings(header, exposure, view)
    rgb = np.stack([np.asarray(channels[c], np.float64) for c in display_channels(channels, layer)], axis=-1)
    space = space_of(header)
    if view == "aces":
        rgb = np.nan_to_num(rgb * 2.0 ** exposure, nan=0.0, posinf=65504.0, neginf=0.0)
        return np.round(aces_view(rgb, space, display) * 255.0).astype(np.uint8)
    lin = rgb @ np.linalg.inv(rec709_to_working_matrix(space)).T
    lin = np.nan_to_num(lin * 2.0 ** exposure, nan=0.0, posinf=1.0, neginf=0.0)
    return np.round(srgb_encode(lin, display) * 255.0).astype(np.uint8)


def write_png(path: str | Path, img: np.ndarray) -> None:
    """Write an 8-bit sRGB (H, W, 3) PNG, synchronously and atomically.

    Mitsuba encodes into memory and Python writes the bytes: Mitsuba's file stream does not check
    its last flush, so on a full disk its PNG would be cut short (0 bytes) without an error."""
    import mitsuba as mi

    from leafpipe.atomic import atomic_output

    bitmap = mi.Bitmap(np.ascontiguousarray(img, np.uint8), mi.Bitmap.PixelFormat.RGB)
    stream = mi.MemoryStream()
    bitmap.write(stream, mi.Bitmap.FileFormat.PNG)
    with atomic_output(path) as tmp:
        tmp.write_bytes(stream.raw_buffer())


LABEL_SIZE = 12    # px, the contact sheet's frame-number font (Pillow's bundled font)


def _thumbnail(img: np.ndarray, thumb_width: int) -> np.ndarray:
    """Integer box downsampling to at most ``thumb_width`` wide."""
    k = max(1, -(-img.shape[1] // thumb_width))      # ceil: thumbnails at most thumb_width wide
    h, w = img.shape[0] // k * k, img.shape[1] // k * k
    return np.round(img[:h, :w].reshape(h // k, k, w // k, k, 3).mean(axis=(1, 3))).astype(np.uint8)


def _draw_labels(sheet: np.ndarray, cells: list[tuple[int, int]], labels: list[str], width: int) -> np.ndarray:
    """``labels`` in light grey, centred at each cell's (top y, left x) over ``width`` px."""
    from PIL import Image, ImageDraw, ImageFont

    im = Image.fromarray(sheet)
    draw = ImageDraw.Draw(im)
    font = ImageFont.load_default(size=LABEL_SIZE)
    for (y, x), text in zip(cells, labels, strict=False):
        x0, y0, x1, _ = draw.textbbox((0, 0), text, font=font)
        draw.text((x + (width - (x1 - x0)) // 2 - x0, y + 2 - y0), text, fill=(220, 220, 220), font=font)
    return np.asarray(im).copy()


def contact_sheet(images: list[np.ndarray], columns: int | None = None, thumb_width: int = 320,
                  gap: int = 4, labels: list[str] | None = None) -> np.ndarray:
    """Thumbnails (integer box downsampling) laid out in a grid on black, each with its label
    (e.g. the frame number) centred in a strip of ``LABEL_SIZE + 4`` px under it when ``labels``."""
    n = len(images)
    columns = columns or int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / columns))
    thumbs = [_thumbnail(img, thumb_width) for img in images]
    th = max(t.shape[0] for t in thumbs)
    tw = max(t.shape[1] for t in thumbs)
    strip = LABEL_SIZE + 4 if labels else 0
    ch = th + strip
    sheet = np.zeros((rows * ch + (rows + 1) * gap, columns * tw + (columns + 1) * gap, 3), np.uint8)
    cells = []
    for i, t in enumerate(thumbs):
        r, c = divmod(i, columns)
        y, x = gap + r * (ch + gap), gap + c * (tw + gap)
        sheet[y:y + t.shape[0], x:x + t.shape[1]] = t
        cells.append((y + th, x))
    return _draw_labels(sheet, cells, labels, tw) if labels else sheet


def frame_label(path: Path, header: dict) -> str:
    """A frame's label: the header's ``leafpipe/frame``, else the number in the file name, else its stem."""
    if "leafpipe/frame" in header:
        return str(header["leafpipe/frame"])
    m = _FRAME.match(path.name)
    return str(int(m.group("num"))) if m else path.stem


def read_beauty(f: Path) -> tuple[dict, dict]:
    """(channels, header) of one EXR of a sequence that has a beauty; an unreadable file or one
    without R, G, B is bad input (one line naming the file)."""
    from leafpipe.render.outputs.exr import read_exr

    try:
        channels, header = read_exr(f)
    except Exception as e:  # noqa: BLE001 - OpenEXR raises RuntimeError on bad files
        raise InputError(f"{f}: cannot read EXR: {e}") from None
    missing = [c for c in "RGB" if c not in channels]
    if missing:
        raise InputError(f"{f}: no {'/'.join(missing)} channel (expected a beauty R, G, B)")
    return channels, header


def preview(src: str | Path, out_dir: str | Path, exposure: float | None = None, layer: str = "auto",
            view: str | None = None) -> list[Path]:
    """Write ``out_dir/<name>.png`` per EXR and ``out_dir/contact_sheet.png`` (frame numbers under
    the thumbnails); return the paths.

    ``layer``: ``"auto"`` shows the denoised layer where a file has one, ``"beauty"`` the raw beauty.
    ``exposure``, ``view``: see :func:`preview_settings` (``None``: each file's header, else 0 EV, ACES).
    """
    files = sequence_files(src)
    out_dir = Path(out_dir)
    written, images, labels = [], [], []
    for f in files:
        channels, header = read_beauty(f)
        img = to_display(channels, header, exposure, layer, view)
        out_dir.mkdir(parents=True, exist_ok=True)       # once the first frame reads as a beauty
        p = out_dir / (f.stem + ".png")
        write_png(p, img)
        written.append(p)
        images.append(img)
        labels.append(frame_label(f, header))
    sheet = out_dir / "contact_sheet.png"
    write_png(sheet, contact_sheet(images, labels=labels))
    written.append(sheet)
    return written
