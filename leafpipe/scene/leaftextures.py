"""Leaf textures from files (``leaves.species[].textures``): scanned albedo, opacity and
translucency maps, read, checked and resampled into their species' column of the leaf atlas.

The render keeps one leaf mesh and one material: a species with textures gets its files resampled
(Pillow, bilinear with its antialiasing support when shrinking) into its ``size x size`` column of
the atlas, in place of the procedural silhouette, detail map or constant translucency.

Image layout: the leaf stands upright in the file, its stem at the bottom edge and its tip at the
top edge, the midrib vertical; the whole image spans the leaf card (u across, v from the stem at the
bottom to the tip at the top), whatever its pixel aspect (``size_m`` sets the card's). It is the
layout of the USD cache's ``textures/<species>.png``; the atlas stores rows from v = 0 (stem), so
the resampled image is flipped into it.

What the values mean (the field descriptions in :mod:`leafpipe.config.schema` say the same):

* ``albedo``: RGB or RGBA. A PNG is sRGB-encoded and is decoded (IEC 61966-2-1) to linear
  Rec.709; an EXR is linear Rec.709 with premultiplied alpha (divided out). Values are clipped to
  [0, 1]. It *replaces* the procedural grey detail map: the leaf's colour is the per-leaf tint x
  the albedo, as for procedural leaves (tint x detail). With an albedo the species' ``colours``
  default to white, so the tint is a variation around 1 (brightness 0.85..1.15, red and blue
  0.96..1.04) and the scan shows as it is; ``colours`` still tint it when given.
* ``opacity``: one channel (greyscale PNG, one-channel EXR), linear, 0 = see-through. Without it,
  the albedo's alpha is the opacity when the albedo has one, else the species' procedural
  silhouette.
* ``translucency``: one channel (linear data) or RGB (a PNG sRGB-decoded; reduced to its Rec.709
  luminance): the share of the leaf's diffuse light that goes through it (0 an opaque card, 0.5 as
  much transmitted as reflected, 1 all). principledthin's ``diff_trans`` is twice the share (its
  range is 0..2); the procedural leaf's 0.45 is a share of 0.225. The transmitted light takes the
  leaf's base colour (principledthin has no separate transmission colour).

Where the albedo has an alpha channel it is resampled premultiplied (no fringe of the scan's
background colour at the leaf's edge), and texels of zero alpha take the leaf's mean colour.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from leafpipe.errors import first_line, located_error
from leafpipe.scene.atlas import SPECIES, atlas_images

ROLES = ("albedo", "opacity", "translucency")
SUFFIXES = (".png", ".exr")
#: Channel counts each role accepts (RGBA albedo: its alpha is the opacity).
CHANNELS = {"albedo": (3, 4), "opacity": (1,), "translucency": (1, 3)}
_WHAT = {"albedo": "RGB or RGBA", "opacity": "one channel (greyscale)", "translucency": "one channel or RGB"}
_Y709 = np.array([0.2126, 0.7152, 0.0722])
_PNG_MODES = {"L": 1, "LA": 2, "RGB": 3, "RGBA": 4, "I": 1, "I;16": 1, "F": 1}


class TextureError(ValueError):
    """A texture file that cannot be used (the message says why, without the file's location)."""


@dataclass(frozen=True)
class SpeciesTextures:
    """The textures of one species, resampled into atlas order (row 0 = v = 0, the stem)."""

    albedo: np.ndarray | None = None        # (size, size, 3) linear Rec.709
    opacity: np.ndarray | None = None       # (size, size) in [0, 1]
    translucency: np.ndarray | None = None  # (size, size) share of diffuse light transmitted


# ----------------------------------------------------------------------------- reading
def _open_png(path: Path):
    """The image opened, its header read and no pixels decoded, without Pillow's
    ``DecompressionBombWarning``: the size is judged by :func:`_read_png` from the header (the
    warning would print two lines before that refusal). Beyond twice Pillow's limit ``open`` raises
    ``DecompressionBombError``, which :func:`read_texture` reports."""
    from PIL import Image

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        return Image.open(path)


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image

    with _open_png(path) as im:
        limit = Image.MAX_IMAGE_PIXELS    # Pillow's decompression-bomb limit (it warns beyond)
        w, h = im.size
        if limit and w * h > limit:
            raise TextureError(f"is {w}x{h} ({w * h} pixels): more than the {limit} a PNG may have "
                               "(Pillow's decompression-bomb limit)")
        im.load()
        if im.mode == "P":
            im = im.convert("RGBA" if "transparency" in im.info else "RGB")
        elif im.mode == "1":
            im = im.convert("L")
        if im.mode not in _PNG_MODES:
            raise TextureError(f"unsupported PNG pixel mode {im.mode!r}")
        a = np.asarray(im)
    if im.mode in ("I", "I;16"):
        return (a.astype(np.float64) / 65535.0)[..., None]
    a = a.astype(np.float64) / (1.0 if im.mode == "F" else 255.0)
    return a[..., None] if a.ndim == 2 else a


def _read_exr(path: Path) -> np.ndarray:
    import OpenEXR

    try:
        parts = OpenEXR.File(str(path), separate_channels=True).parts
        chans = {name: c for part in parts for name, c in part.channels.items()}   # every part (a DWAA beauty has its own)
    except Exception as e:  # noqa: BLE001 - OpenEXR raises RuntimeError / OSError
        raise TextureError(f"cannot read EXR: {first_line(e)}") from None
    names = list(chans)
    # R, G, B (and A) when present, other channels (AOVs, depth) ignored; else all channels
    order = (["R", "G", "B"] + (["A"] if "A" in names else [])) if {"R", "G", "B"} <= set(names) else names
    return np.stack([np.asarray(chans[c].pixels, np.float64) for c in order], axis=-1)


def read_texture(path: Path, role: str) -> np.ndarray:
    """One texture file as linear float64 (H, W, C), image rows (row 0 at the top).

    Args:
        path: a ``.png`` or ``.exr`` file.
        role: ``albedo`` (C = 3 or 4), ``opacity`` (C = 1) or ``translucency`` (C = 1 or 3).

    Raises:
        TextureError: unsupported extension, unreadable file, wrong channel count, non-finite values.
    """
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise TextureError(f"unsupported extension {path.suffix!r} (expected .png or .exr)")
    try:
        img = _read_png(path) if suffix == ".png" else _read_exr(path)
    except TextureError:
        raise
    except Exception as e:  # noqa: BLE001 - Pillow raises OSError / ValueError / SyntaxError
        raise TextureError(f"cannot read image: {first_line(e)}") from None
    c = img.shape[-1]
    if c not in CHANNELS[role]:
        raise TextureError(f"has {c} channel{'s' * (c != 1)}, expected {_WHAT[role]}")
    if not np.all(np.isfinite(img)):
        raise TextureError("holds non-finite values (NaN or infinity)")
    if min(img.shape[:2]) < 1:
        raise TextureError("is empty")
    return _linearise(img, role, suffix == ".png")


@functools.lru_cache(maxsize=1)
def _srgb_lut() -> np.ndarray:
    """Linear values of the 256 8-bit sRGB codes (colour-science's decoding, once: decoding a 2k
    scan pixel by pixel through it takes seconds)."""
    from leafpipe.colour import srgb_to_working

    ramp = np.repeat(np.arange(256, dtype=np.float64)[:, None] / 255.0, 3, axis=1)
    return srgb_to_working(ramp, "rec709")[:, 0]


def _linearise(img: np.ndarray, role: str, png: bool) -> np.ndarray:
    img = np.clip(img, 0.0, None) if role == "albedo" and not png else np.clip(img, 0.0, 1.0)
    if img.shape[-1] >= 3 and png:      # Pillow's RGB(A) modes are 8-bit: code = value x 255 exactly
        codes = np.rint(img[..., :3] * 255.0).astype(np.uint8)
        img = np.concatenate([_srgb_lut()[codes], img[..., 3:]], axis=-1)
    if role == "albedo" and img.shape[-1] == 4 and not png:      # EXR: premultiplied alpha
        a = img[..., 3:]
        img = np.concatenate([np.where(a > 0, img[..., :3] / np.maximum(a, 1e-12), 0.0), a], axis=-1)
    if role == "translucency" and img.shape[-1] == 3:
        img = (img @ _Y709)[..., None]
    return np.clip(img, 0.0, 1.0)


def has_alpha(path: Path) -> bool:
    """Whether an albedo file carries an alpha channel (reads the header only)."""
    if path.suffix.lower() == ".exr":
        return "A" in _exr_channel_names(path)
    with _open_png(path) as im:
        return im.mode in ("LA", "RGBA") or (im.mode == "P" and "transparency" in im.info)


def _exr_channel_names(path: Path) -> list[str]:
    import OpenEXR

    return [c.name for part in OpenEXR.File(str(path), header_only=True).parts for c in part.header["channels"]]


# ----------------------------------------------------------------------------- resampling
def resample(img: np.ndarray, size: int) -> np.ndarray:
    """(H, W, C) -> (size, size, C) float32, each channel through Pillow's bilinear filter."""
    from PIL import Image

    out = [np.asarray(Image.fromarray(np.ascontiguousarray(img[..., k], np.float32)).resize(
        (size, size), Image.Resampling.BILINEAR)) for k in range(img.shape[-1])]
    return np.stack(out, axis=-1).astype(np.float32)


def _albedo_column(img: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(albedo (size, size, 3), alpha (size, size) or None), atlas row order."""
    if img.shape[-1] == 3:
        return np.clip(resample(img, size), 0.0, 1.0)[::-1], None
    a = img[..., 3:]
    r = resample(np.concatenate([img[..., :3] * a, a], axis=-1), size)
    alpha = np.clip(r[..., 3], 0.0, 1.0)
    w = a[..., 0].sum()
    mean = (img[..., :3] * a).reshape(-1, 3).sum(0) / w if w > 0 else np.zeros(3)
    rgb = np.where(alpha[..., None] > 1e-4, r[..., :3] / np.maximum(alpha[..., None], 1e-4), mean)
    return np.clip(rgb, 0.0, 1.0).astype(np.float32)[::-1], alpha[::-1]


def species_textures(files: dict[str, np.ndarray], size: int) -> SpeciesTextures:
    """A species' decoded files (role -> :func:`read_texture` array) in atlas columns."""
    albedo = alpha = opacity = trans = None
    if "albedo" in files:
        albedo, alpha = _albedo_column(files["albedo"], size)
    if "opacity" in files:
        opacity = np.clip(resample(files["opacity"], size)[..., 0], 0.0, 1.0)[::-1]
    if "translucency" in files:
        trans = np.clip(resample(files["translucency"], size)[..., 0], 0.0, 1.0)[::-1]
    opacity = opacity if opacity is not None else alpha
    return SpeciesTextures(albedo, None if opacity is None else np.ascontiguousarray(opacity),
                           None if trans is None else np.ascontiguousarray(trans))


# ----------------------------------------------------------------------------- the shot
def texture_pixels(path: Path) -> int:
    """Pixels of an image file, from its header only (0 when it cannot be read: the checks say why)."""
    try:
        if path.suffix.lower() == ".exr":
            import OpenEXR

            (x0, y0), (x1, y1) = OpenEXR.File(str(path), header_only=True).header()["dataWindow"]
            return (int(x1) - int(x0) + 1) * (int(y1) - int(y0) + 1)
        with _open_png(path) as im:
            return int(im.size[0]) * int(im.size[1])
    except Exception:  # noqa: BLE001 - unreadable files are reported by the texture checks
        return 0


def texture_files(loaded) -> dict[str, dict[str, Path]]:
    """Species name -> {role: resolved path} of the shot's textures (species without textures are
    left out; entries of one name carry the same textures, the schema checks it)."""
    out: dict[str, dict[str, Path]] = {}
    for sp in loaded.shot.leaves.species:
        tx = getattr(sp, "textures", None)
        roles = {r: loaded.resolve(getattr(tx, r)) for r in ROLES if tx is not None and getattr(tx, r)}
        if roles:
            out[sp.name] = roles
    return out


def load_shot_textures(loaded, size: int) -> dict[str, SpeciesTextures]:
    """Read, check and resample every texture the shot names.

    Raises:
        AssetError: the located one-line message of the first missing, unreadable or unsuitable
            file: ``SHOT:LINE: leaves.species[i].textures.ROLE: ...``.
    """
    out: dict[str, SpeciesTextures] = {}
    for i, sp in enumerate(loaded.shot.leaves.species):
        tx = getattr(sp, "textures", None)
        files = {}
        for role in ROLES:
            value = getattr(tx, role, None) if tx is not None else None
            if value:
                files[role] = _read_located(loaded, i, role, value)
        if files and sp.name not in out:
            out[sp.name] = species_textures(files, size)
    return out


def check_shot_textures(loaded) -> None:
    """:func:`load_shot_textures`' checks alone (every file read, nothing resampled)."""
    for i, sp in enumerate(loaded.shot.leaves.species):
        tx = getattr(sp, "textures", None)
        for role in ROLES:
            value = getattr(tx, role, None) if tx is not None else None
            if value:
                _read_located(loaded, i, role, value)


def _read_located(loaded, i: int, role: str, value: str) -> np.ndarray:
    key = ("leaves", "species", i, "textures", role)
    path = loaded.resolve(value)
    where = "" if str(path) == str(value) else f" ({path})"
    if not path.is_file():
        raise located_error(loaded, key, f"{role} texture {value!r}{where} not found")
    try:
        return read_texture(path, role)
    except TextureError as e:
        raise located_error(loaded, key, f"{role} texture {value!r}{where} {e}") from None


def textured_atlas_images(textures: dict[str, SpeciesTextures], size: int,
                          diff_trans: float) -> dict[str, np.ndarray]:
    """:func:`leafpipe.scene.atlas.atlas_images` with the textured species' columns replaced.

    Returns:
        ``{"opacity", "detail"}`` as ``atlas_images`` (``detail`` RGB (size, 3 size, 3) when some
        species has an albedo, grey columns repeated), plus ``"diff_trans"`` (size, 3 size, 1) --
        principledthin's ``diff_trans``, ``diff_trans`` in procedural columns -- when some species
        has a translucency map. Without textures, exactly ``atlas_images(size)``.
    """
    images = atlas_images(size)
    if not textures:
        return images
    opacity, detail = images["opacity"].copy(), images["detail"]
    rgb = any(t.albedo is not None for t in textures.values())
    detail = np.repeat(detail, 3, axis=2) if rgb else detail.copy()
    trans = None
    if any(t.translucency is not None for t in textures.values()):
        trans = np.full_like(opacity, float(diff_trans))
    for name, t in textures.items():
        cols = slice(SPECIES.index(name) * size, (SPECIES.index(name) + 1) * size)
        if t.albedo is not None:
            detail[:, cols] = t.albedo
        if t.opacity is not None:
            opacity[:, cols, 0] = t.opacity
        if t.translucency is not None:
            trans[:, cols, 0] = 2.0 * t.translucency
    out = {"opacity": np.ascontiguousarray(opacity), "detail": np.ascontiguousarray(detail, np.float32)}
    if trans is not None:
        out["diff_trans"] = np.ascontiguousarray(trans, np.float32)
    return out
