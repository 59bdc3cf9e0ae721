"""sRGB PNG previews and a contact sheet of an EXR sequence (for dailies, not for grading).

The picture is the EXR's ``denoised.R/G/B`` layer when present (see :mod:`.denoise`), else its
raw beauty ``R/G/B``; ``layer="beauty"`` forces the raw one. Either is linear in the space its
``chromaticities`` name (ACEScg or Rec.709, matched against :func:`leafpipe.colour.chromaticities`); they are taken back to linear Rec.709 with the
inverse of :func:`leafpipe.colour.rec709_to_working_matrix`, scaled by ``2**exposure``,
clipped to [0, 1] and sRGB-encoded with colour-science's IEC 61966-2-1 curve. No tone mapping.
PNGs (8-bit RGB, tagged sRGB) are written synchronously by Mitsuba's :class:`mitsuba.Bitmap`
through :func:`leafpipe.atomic.atomic_output`.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from leafpipe.errors import InputError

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


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> sRGB-encoded [0, 1] (IEC 61966-2-1, colour-science's ``cctf_encoding``)."""
    from leafpipe.colour import _colour

    return np.asarray(_colour().cctf_encoding(np.clip(x, 0.0, 1.0), function="sRGB"), np.float64)


def display_channels(channels, layer: str = "auto") -> list[str]:
    """The three channels a preview shows: ``denoised.R/G/B`` when present (``layer="auto"``), or
    the raw beauty ``R/G/B`` (``layer="beauty"``, or no denoised layer)."""
    den = [f"denoised.{c}" for c in "RGB"]
    if layer == "auto" and all(c in channels for c in den):
        return den
    return list("RGB")


def to_display(channels: dict, header: dict, exposure: float = 0.0, layer: str = "auto") -> np.ndarray:
    """The EXR's denoised (else raw) beauty as an 8-bit sRGB image (H, W, 3); see :func:`display_channels`."""
    from leafpipe.colour import rec709_to_working_matrix

    rgb = np.stack([np.asarray(channels[c], np.float64) for c in display_channels(channels, layer)], axis=-1)
    space = space_of(header)
    lin = rgb @ np.linalg.inv(rec709_to_working_matrix(space)).T
    lin = np.nan_to_num(lin * 2.0 ** float(exposure), nan=0.0, posinf=1.0, neginf=0.0)
    return np.round(srgb_encode(lin) * 255.0).astype(np.uint8)


def write_png(path: str | Path, img: np.ndarray) -> None:
    """Write an 8-bit sRGB (H, W, 3) PNG, synchronously and atomically."""
    import mitsuba as mi

    from leafpipe.atomic import atomic_output

    bitmap = mi.Bitmap(np.ascontiguousarray(img, np.uint8), mi.Bitmap.PixelFormat.RGB)
    with atomic_output(path) as tmp:
        bitmap.write(str(tmp), mi.Bitmap.FileFormat.PNG)


def contact_sheet(images: list[np.ndarray], columns: int | None = None, thumb_width: int = 320,
                  gap: int = 4) -> np.ndarray:
    """Thumbnails (integer box downsampling) laid out in a grid on black."""
    n = len(images)
    columns = columns or int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / columns))
    thumbs = []
    for img in images:
        k = max(1, -(-img.shape[1] // thumb_width))      # ceil: thumbnails at most thumb_width wide
        h, w = img.shape[0] // k * k, img.shape[1] // k * k
        t = img[:h, :w].reshape(h // k, k, w // k, k, 3).mean(axis=(1, 3))
        thumbs.append(np.round(t).astype(np.uint8))
    th = max(t.shape[0] for t in thumbs)
    tw = max(t.shape[1] for t in thumbs)
    sheet = np.zeros((rows * th + (rows + 1) * gap, columns * tw + (columns + 1) * gap, 3), np.uint8)
    for i, t in enumerate(thumbs):
        r, c = divmod(i, columns)
        y, x = gap + r * (th + gap), gap + c * (tw + gap)
        sheet[y:y + t.shape[0], x:x + t.shape[1]] = t
    return sheet


def preview(src: str | Path, out_dir: str | Path, exposure: float = 0.0, layer: str = "auto") -> list[Path]:
    """Write ``out_dir/<name>.png`` per EXR and ``out_dir/contact_sheet.png``; return the paths.

    ``layer``: ``"auto"`` shows the denoised layer where a file has one, ``"beauty"`` the raw beauty.
    """
    from leafpipe.render.exr import read_exr

    files = sequence_files(src)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written, images = [], []
    for f in files:
        try:
            channels, header = read_exr(f)
        except Exception as e:  # noqa: BLE001 - OpenEXR raises RuntimeError on bad files
            raise InputError(f"{f}: cannot read EXR: {e}") from None
        missing = [c for c in "RGB" if c not in channels]
        if missing:
            raise InputError(f"{f}: no {'/'.join(missing)} channel (expected a beauty R, G, B)")
        img = to_display(channels, header, exposure, layer)
        p = out_dir / (f.stem + ".png")
        write_png(p, img)
        written.append(p)
        images.append(img)
    sheet = out_dir / "contact_sheet.png"
    write_png(sheet, contact_sheet(images))
    written.append(sheet)
    return written
