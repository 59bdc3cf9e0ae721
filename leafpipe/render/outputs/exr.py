"""Multi-layer OpenEXR frames for Nuke, through the OpenEXR 3.x Python API.

Contract of :func:`write_exr`:

* Channels are separate (H, W) arrays under their full EXR names (``R``, ``N.X``, ``albedo.R``,
  ``CryptoLeaf00.R``...), handed to ``OpenEXR.Part`` one per name, so dotted names stay separate
  channels (the API only interleaves when *reading* with ``separate_channels=False``). Each channel
  is HALF if named in ``half_channels``, FLOAT otherwise (EXR stores channels sorted by name).
* NaN and +-Inf never reach the file: NaN -> 0, +-Inf -> +-(largest finite value of the channel's
  pixel type); finite values beyond the half range in HALF channels are clamped likewise (they
  would become Inf in the cast). Both are counted per channel in the returned :class:`WriteStats`.
* Atomic, through :func:`leafpipe.atomic.atomic_output`: the file is written to
  ``.<stem>.tmp-<host>-<pid>.exr`` in the target directory, fsynced, then ``os.replace``d onto the
  final path (and the directory fsynced). On any exception (``KeyboardInterrupt`` included) the
  temporary file is removed and the final path is left as it was.

DWAA: compression is a per-*part* attribute in EXR, and DWAA is lossy not only on ``R/G/B`` but
on every channel whose last name component is R, G, B, Y, BY or RY, FLOAT included (checked with
OpenEXR 3.5: ``CryptoLeaf00.R`` and ``albedo.R`` come back altered), which would corrupt
Cryptomatte IDs. So with ``compression="dwaa"`` the channels named in ``dwaa_channels`` (the
beauty, ``R, G, B, A`` by default) are written in a first part named ``"rgba"`` with DWAA, and all
other channels in a second part ``"aovs"`` with ZIP. Nuke reads multi-part files as one set of
layers. Every part carries the same extra header attributes (chromaticities, camera matrices,
Cryptomatte metadata), so a reader looking at any part finds them. If every channel is a beauty
channel (or none is), the file is single-part.
"""

from __future__ import annotations

import dataclasses
import fractions
import numbers
import os
from collections.abc import Mapping

import numpy as np

from leafpipe.atomic import atomic_output
from leafpipe.errors import LeafpipeError

COMPRESSIONS = ("zip", "dwaa", "piz", "none")
BEAUTY_CHANNELS = frozenset({"R", "G", "B", "A"})
HALF_MAX = float(np.finfo(np.float16).max)   # 65504
FLOAT_MAX = float(np.finfo(np.float32).max)
# Attributes the writer owns; a caller may not set them through ``header``.
_RESERVED = frozenset({"channels", "compression", "dataWindow", "displayWindow", "type", "name",
                       "lineOrder", "chunkCount", "tiles", "version", "dwaCompressionLevel"})


@dataclasses.dataclass
class WriteStats:
    """What :func:`write_exr` did.

    Attributes:
        path: the final path written.
        nonfinite: channel -> number of NaN/+-Inf values replaced (channels with none omitted).
        half_overflow: channel -> number of finite values clamped to +-65504 in HALF channels.
        parts: ``[(part name, compression name, [channel names])]`` in file order.
        bytes: size of the written file.
    """

    path: str
    nonfinite: dict[str, int]
    half_overflow: dict[str, int]
    parts: list[tuple[str, str, list[str]]]
    bytes: int


def _compression(name: str):
    import OpenEXR

    table = {"zip": OpenEXR.ZIP_COMPRESSION, "dwaa": OpenEXR.DWAA_COMPRESSION,
             "piz": OpenEXR.PIZ_COMPRESSION, "none": OpenEXR.NO_COMPRESSION}
    try:
        return table[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown EXR compression {name!r} (expected one of: "
                         f"{', '.join(COMPRESSIONS)})") from None


def _matrix44(key: str, value) -> np.ndarray:
    m = np.asarray(value, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"header {key!r}: expected a finite 4x4 matrix, got shape {m.shape}")
    return np.ascontiguousarray(m, dtype=np.float32)  # float32 -> M44f attribute


def _header_value(key: str, value):
    """Convert one extra header attribute to the form the OpenEXR Python API maps to its type."""
    if key == "chromaticities":
        vals = tuple(float(v) for v in value)
        if len(vals) != 8:
            raise ValueError("header 'chromaticities': expected 8 floats "
                             "(rx, ry, gx, gy, bx, by, wx, wy)")
        return vals
    if key == "framesPerSecond":
        if isinstance(value, tuple) and len(value) == 2:
            value = fractions.Fraction(int(value[0]), int(value[1]))
        elif isinstance(value, numbers.Rational):
            value = fractions.Fraction(value)
        else:
            raise ValueError(f"header 'framesPerSecond': expected a Fraction or (num, den) "
                             f"integers, e.g. Fraction(24000, 1001), got {value!r}")
        return value  # Fraction -> rational attribute
    if isinstance(value, bool):
        raise ValueError(f"header {key!r}: booleans have no EXR type; use an int")
    if isinstance(value, str):
        return value
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        return float(value)
    if isinstance(value, fractions.Fraction):
        return value
    if isinstance(value, np.ndarray) and value.shape == (4, 4):
        return _matrix44(key, value)
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, str) for v in value):
        return list(value)
    raise ValueError(f"header {key!r}: unsupported value {value!r} (expected str, int, float, "
                     f"Fraction, list of str or a 4x4 matrix)")


def _sanitise(name: str, arr: np.ndarray, half: bool) -> tuple[np.ndarray, int, int]:
    """Cast to the channel's pixel type with NaN/Inf replaced; returns (pixels, nonfinite, overflow)."""
    limit = HALF_MAX if half else FLOAT_MAX
    src = np.asarray(arr)
    if src.dtype.kind not in "fiu":
        raise ValueError(f"channel {name!r}: expected a numeric array, got dtype {src.dtype}")
    x = src.astype(np.float64 if src.dtype == np.float64 else np.float32, copy=True)
    bad = ~np.isfinite(x)
    n_bad = int(np.count_nonzero(bad))
    if n_bad:
        x[np.isnan(x)] = 0.0
        x[np.isposinf(x)] = limit
        x[np.isneginf(x)] = -limit
    over = (np.abs(x) > limit) & ~bad
    n_over = int(np.count_nonzero(over))
    np.clip(x, -limit, limit, out=x)
    pixels = np.ascontiguousarray(x, dtype=np.float16 if half else np.float32)
    return pixels, n_bad, n_over


def write_exr(path: str | os.PathLike, channels: Mapping[str, np.ndarray], *,
              half_channels: frozenset[str] | set[str] = frozenset(),
              compression: str = "zip",
              dwaa_channels: frozenset[str] | set[str] = BEAUTY_CHANNELS,
              dwaa_level: float = 45.0,
              header: Mapping[str, object] | None = None,
              world_to_camera=None, world_to_ndc=None) -> WriteStats:
    """Write a scanline EXR atomically.

    Args:
        path: destination file.
        channels: full EXR channel name -> (H, W) numeric array; all of one shape.
        half_channels: names stored as HALF; every other channel is FLOAT.
        compression: ``"zip"``, ``"dwaa"``, ``"piz"`` or ``"none"``. With ``"dwaa"`` only the
            ``dwaa_channels`` are DWAA-compressed (in their own part); the rest stay ZIP.
        dwaa_channels: the beauty channels that may take lossy DWAA.
        dwaa_level: ``dwaCompressionLevel`` of the DWAA part (OpenEXR's default 45).
        header: extra attributes: str, int, float, Fraction (rational), list of str, 4x4 array
            (M44f), ``chromaticities`` as 8 floats (see :func:`leafpipe.colour.chromaticities`),
            ``framesPerSecond`` as a Fraction or (num, den).
        world_to_camera, world_to_ndc: 4x4 matrices stored as the standard ``worldToCamera`` /
            ``worldToNDC`` M44f attributes, in Imath's row-vector convention
            (``p_camera = p_world @ M``, translation in the last row), which is what Nuke reads.

    Returns:
        :class:`WriteStats`.

    Raises:
        ValueError: bad arguments (shape, name, compression, header value); nothing is written.
        LeafpipeError: the OpenEXR library failed while writing; nothing is left behind.
        OSError: the file system failed; nothing is left behind.
    """
    path = os.fspath(path)
    if not channels:
        raise ValueError("write_exr: no channels to write")
    _compression(compression)  # validate the name before any work
    half_channels = frozenset(half_channels)
    unknown_half = half_channels - set(channels)
    if unknown_half:
        raise ValueError(f"half_channels names channels that are not written: "
                         f"{sorted(unknown_half)} (channels: {sorted(channels)})")
    pixels, nonfinite, overflow = _sanitised_pixels(channels, half_channels)
    extra = _extra_header(header, world_to_camera, world_to_ndc)
    layout = _part_layout(sorted(pixels), compression, dwaa_channels)
    size = _write_atomically(path, _exr_file(layout, pixels, extra, dwaa_level))
    return WriteStats(path=path, nonfinite=nonfinite, half_overflow=overflow,
                      parts=[(p, c, list(ch)) for p, c, ch in layout], bytes=size)


def _sanitised_pixels(channels: Mapping[str, np.ndarray], half_channels: frozenset[str]
                      ) -> tuple[dict[str, np.ndarray], dict[str, int], dict[str, int]]:
    """Validate names and shapes and sanitise every channel; returns (pixels, nonfinite, overflow)."""
    shape = None
    pixels: dict[str, np.ndarray] = {}
    nonfinite: dict[str, int] = {}
    overflow: dict[str, int] = {}
    for name, arr in channels.items():
        if not isinstance(name, str) or not name or name.startswith(".") or name.endswith("."):
            raise ValueError(f"bad EXR channel name {name!r}")
        a = np.asarray(arr)
        if a.ndim != 2 or 0 in a.shape:
            raise ValueError(f"channel {name!r}: expected a non-empty (H, W) array, "
                             f"got shape {a.shape}")
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise ValueError(f"channel {name!r} has shape {a.shape}, others have {shape}")
        pixels[name], n_bad, n_over = _sanitise(name, a, name in half_channels)
        if n_bad:
            nonfinite[name] = n_bad
        if n_over:
            overflow[name] = n_over
    return pixels, nonfinite, overflow


def _extra_header(header: Mapping[str, object] | None, world_to_camera, world_to_ndc) -> dict:
    """The caller's header attributes and camera matrices, converted; shared by every part."""
    extra: dict[str, object] = {}
    for key, value in (header or {}).items():
        if key in _RESERVED:
            raise ValueError(f"header {key!r} is set by write_exr itself (reserved: "
                             f"{', '.join(sorted(_RESERVED))})")
        extra[key] = _header_value(key, value)
    if world_to_camera is not None:
        extra["worldToCamera"] = _matrix44("worldToCamera", world_to_camera)
    if world_to_ndc is not None:
        extra["worldToNDC"] = _matrix44("worldToNDC", world_to_ndc)
    return extra


def _part_layout(names: list[str], compression: str, dwaa_channels
                 ) -> list[tuple[str, str, list[str]]]:
    """``[(part name, compression, channels)]``: DWAA beauty + ZIP AOVs, or one part."""
    if compression != "dwaa":
        return [("", compression, names)]
    beauty = [n for n in names if n in dwaa_channels]
    rest = [n for n in names if n not in dwaa_channels]
    if beauty and rest:
        return [("rgba", "dwaa", beauty), ("aovs", "zip", rest)]
    if beauty:
        return [("rgba", "dwaa", beauty)]
    return [("aovs", "zip", rest)]


def _exr_file(layout, pixels: dict[str, np.ndarray], extra: dict, dwaa_level: float):
    """The ``OpenEXR.File`` of the layout: single-part, or one ``OpenEXR.Part`` per entry."""
    import OpenEXR

    def part_header(comp_name: str) -> dict:
        h = {"compression": _compression(comp_name), "type": OpenEXR.scanlineimage}
        if comp_name == "dwaa":
            h["dwaCompressionLevel"] = float(dwaa_level)
        h.update(extra)
        return h

    if len(layout) == 1:
        _, comp_name, chans = layout[0]
        return OpenEXR.File(part_header(comp_name), {n: pixels[n] for n in chans})
    return OpenEXR.File([OpenEXR.Part(part_header(c), {n: pixels[n] for n in chans}, pname)
                         for pname, c, chans in layout])


def _compression_threads() -> None:
    """Let OpenEXR compress line blocks on every core this process may use (its global thread
    pool, off by default), unless the caller set a thread count already. The file's bytes do not
    change: the blocks are compressed independently and written in order."""
    import OpenEXR

    if OpenEXR.global_thread_count() == 0:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        OpenEXR.set_global_thread_count(max(1, int(cores or 1)))


def _write_atomically(path: str, exr) -> int:
    """Write ``exr`` through :func:`leafpipe.atomic.atomic_output`; returns the file's size."""
    _compression_threads()
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as fh:
            try:
                exr.write(fh)
            except RuntimeError as e:
                raise LeafpipeError(f"writing {path}: OpenEXR failed: {e}") from e
        return os.path.getsize(tmp)


def read_exr(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, object]]:
    """Read every channel of every part, and the first part's header.

    Returns:
        ``(channels, header)``: full channel name -> (H, W) array whose dtype gives the stored
        pixel type (float16 = HALF, float32 = FLOAT, uint32 = UINT); header attribute name ->
        value as the OpenEXR Python API gives it (``compression`` as ``OpenEXR.Compression``,
        ``framesPerSecond`` as ``Fraction``, matrices as (4, 4) arrays, chromaticities as 8 floats).
        For a multi-part file the header also holds ``"parts"``: ``[(part name, compression,
        [channel names])]``.
    """
    import OpenEXR

    path = os.fspath(path)
    exr = OpenEXR.File(path, separate_channels=True)
    parts = exr.parts
    channels: dict[str, np.ndarray] = {}
    summary = []
    for part in parts:
        h = part.header
        names = []
        for name, ch in part.channels.items():
            if name in channels:
                raise LeafpipeError(f"{path}: channel {name!r} appears in more than one part")
            channels[name] = np.asarray(ch.pixels)
            names.append(name)
        comp = h.get("compression")
        summary.append((part.name(), comp.name if comp is not None else "", sorted(names)))
    header = dict(parts[0].header)
    header.pop("channels", None)
    if len(parts) > 1:
        header["parts"] = summary
    return channels, header
