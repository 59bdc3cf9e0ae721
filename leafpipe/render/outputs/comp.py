"""``leafpipe comp``: the leaves over a plate, the recipe a compositor builds in Nuke, as PNGs.

Per frame, in the EXR's linear output space (ACEScg by default)::

    comp = beauty + (1 - A) * plate * shadow

``beauty`` is the denoised layer where the EXR has one (else ``R, G, B``; both premultiplied, black
with ``A = 0`` on holdouts and, with ``lighting.background: hidden``, on the sky), ``A`` the
coverage, ``shadow`` the ``shadow.R/G/B`` layer (the holdouts' direct light with the leaves'
shadows over without: 1 where nothing shadows them; 1 when the EXR has none). In Nuke: a Multiply
(or Merge ``multiply``) of the plate by ``shadow``, then Merge ``over`` with the beauty on top.

The plate is a display-referred sRGB image (PNG, 8 or 16 bit, or a linear EXR's R, G, B): its sRGB
curve is undone, it is converted from Rec.709 primaries to the EXR's space and divided by
``2^exposure`` there, so that the comp, shown through the plain sRGB view at ``+exposure`` stops,
gives back the plate exactly wherever no leaf covers it and no shadow falls. ``exposure``
defaults to the shot's ``outputs.preview.exposure_ev`` (the EXR header's ``leafpipe/previewExposure``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from leafpipe.errors import InputError
from leafpipe.render.outputs.preview import (display_channels, read_beauty, sequence_files, space_of,
                                            srgb_encode, write_png)


def read_plate(path: Path, width: int, height: int, space: str) -> np.ndarray:
    """The plate as linear RGB in ``space`` (H, W, 3); a missing, unreadable or wrongly sized file
    is bad input naming it."""
    from leafpipe.colour import rec709_to_working

    if not path.is_file():
        raise InputError(f"--plate: {path}: no such file")
    try:
        if path.suffix.lower() == ".exr":
            from leafpipe.render.outputs.exr import read_exr

            ch, _ = read_exr(path)
            lin = np.stack([np.asarray(ch[c], np.float64) for c in "RGB"], -1)
        else:
            from PIL import Image

            with Image.open(path) as im:
                a = np.asarray(im.convert("RGB") if im.mode not in ("I;16", "I;16B") else im, np.float64)
            a = a / (65535.0 if a.max() > 255 else 255.0)
            if a.ndim == 2:
                a = np.repeat(a[..., None], 3, -1)
            lin = np.where(a <= 0.04045, a / 12.92, ((a + 0.055) / 1.055) ** 2.4)
    except Exception as e:  # noqa: BLE001 - PIL and OpenEXR raise their own errors
        raise InputError(f"--plate: {path}: cannot read image: {str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__}") from None
    if lin.shape[:2] != (height, width):
        raise InputError(f"--plate: {path}: {lin.shape[1]}x{lin.shape[0]} pixels, the render is {width}x{height}")
    return rec709_to_working(lin, space)


def plate_for(template: str, frame: int | None) -> Path:
    """The plate of ``frame``: ``template`` with its run of ``#`` replaced by the zero-padded frame
    number (:func:`leafpipe.frames.frame_path`), or the one image ``template`` for every frame."""
    from leafpipe.frames import frame_path

    if "#" not in template:
        return Path(template)
    if frame is None:
        raise InputError(f"--plate: {template}: a #### plate needs frame numbers in the EXR names")
    return Path(frame_path(template, frame))


def comp_image(channels: dict, header: dict, plate: np.ndarray, exposure: float) -> np.ndarray:
    """The 8-bit sRGB comp (H, W, 3) of one EXR's layers over ``plate`` (linear, the EXR's space,
    not yet divided by the exposure); module docstring."""
    from leafpipe.colour import rec709_to_working_matrix

    space = space_of(header)
    beauty = np.stack([np.asarray(channels[c], np.float64) for c in display_channels(channels)], -1)
    alpha = np.asarray(channels["A"], np.float64)[..., None] if "A" in channels else np.zeros(beauty.shape[:2] + (1,))
    shadow = np.stack([np.asarray(channels[f"shadow.{c}"], np.float64) for c in "RGB"], -1) \
        if "shadow.R" in channels else 1.0
    comp = beauty + (1.0 - alpha) * plate * 2.0 ** -exposure * shadow
    lin = comp @ np.linalg.inv(rec709_to_working_matrix(space)).T * 2.0 ** exposure
    return np.round(srgb_encode(np.nan_to_num(lin, nan=0.0, posinf=1.0, neginf=0.0)) * 255.0).astype(np.uint8)


def comp(src: str | Path, plate: str, out_dir: str | Path, exposure: float | None = None) -> list[Path]:
    """Write ``out_dir/<name>.png``, the comp of each EXR of ``src`` (a folder, or a sequence's
    first file) over its plate (:func:`plate_for`); returns the paths."""
    from leafpipe.render.outputs.preview import _FRAME

    out_dir = Path(out_dir)
    files = sequence_files(src)
    plates = []
    for f in files:                      # every plate there before anything is written
        m = _FRAME.match(f.name)
        plates.append(plate_for(plate, int(m.group("num")) if m else None))
        if not plates[-1].is_file():
            raise InputError(f"--plate: {plates[-1]}: no such file")
    written = []
    for f, plate_path in zip(files, plates, strict=True):
        channels, header = read_beauty(f)
        h, w = np.asarray(channels["R"]).shape
        plate_img = read_plate(plate_path, w, h, space_of(header))
        ev = float(header.get("leafpipe/previewExposure", 0.0)) if exposure is None else float(exposure)
        img = comp_image(channels, header, plate_img, ev)
        out_dir.mkdir(parents=True, exist_ok=True)
        p = out_dir / f"{f.stem}.comp.png"
        write_png(p, img)
        written.append(p)
    return written
