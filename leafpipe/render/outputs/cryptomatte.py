"""Cryptomatte ID mattes (Psyop Cryptomatte specification 1.2), encoded with plain numpy.

Reference: J. Friedman, A. C. Jones, "Fully automatic ID mattes with support for motion blur and
transparency" (SIGGRAPH 2015 poster) and the specification in github.com/Psyop/Cryptomatte.

* An object's ID is ``MurmurHash3_x86_32(utf8(name), seed=0)`` as an unsigned 32-bit integer,
  whose bits are stored as a float32 after one fix-up: if the exponent bits are 0 (zero/denormal)
  or 255 (Inf/NaN), bit 23 is flipped, so every ID is a normal finite float (the "uint32_to_float32"
  conversion; this is what the reference Nuke/Fusion decoders compute).
* Per pixel, the (filter- and opacity-) weights of the samples are summed per ID and divided by the
  pixel's total weight; the IDs are ranked by this coverage, highest first, and rank ``2k`` /
  ``2k+1`` go to channels ``{typename}{k:02d}.R/G`` and ``.B/A`` (ID, coverage, ID, coverage).
* The header carries ``cryptomatte/<key>/name|hash|conversion|manifest`` where ``<key>`` is the first
  7 hex digits of the *converted* float ID of the type name (as the reference ``layer_hash`` does; it
  equals the first 7 digits of the raw MurmurHash3 unless that hash needed the bit-23 fix-up).

Samples that hit nothing carry ID 0.0 ("no object", per the spec): they count in the pixel's total
weight (so an object half over the sky gets coverage 0.5) but are never written as a rank.
ID/coverage channels must be written as FLOAT (never half) and losslessly compressed.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping

import mmh3
import numpy as np

HASH_NAME = "MurmurHash3_32"
CONVERSION = "uint32_to_float32"
DEFAULT_RANKS = 6
_EXP_MASK = np.uint32(0xFF << 23)
_BIT23 = np.uint32(1 << 23)
_TYPENAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_RANK_CHANNEL = re.compile(r"^(?P<type>.+?)(?P<level>\d\d)\.R$")


# ---------------------------------------------------------------------------------------------
# ID generation
# ---------------------------------------------------------------------------------------------

def uint32_to_float32(hashes) -> np.ndarray:
    """Vectorised "uint32_to_float32" conversion of MurmurHash3 values to Cryptomatte float IDs.

    Args:
        hashes: array-like of unsigned 32-bit hashes (any integer dtype holding values < 2**32).

    Returns:
        float32 array, same shape: the hash bits with bit 23 flipped where the exponent field was
        0 or 255, reinterpreted as IEEE-754 float32 (always normal and finite).
    """
    h = np.asarray(hashes)
    if h.dtype.kind not in "iu":
        raise ValueError(f"expected integer hashes, got dtype {h.dtype}")
    h = h.astype(np.uint32, copy=True)
    exp = h & _EXP_MASK
    fix = (exp == 0) | (exp == _EXP_MASK)
    h[fix] ^= _BIT23
    return h.view(np.float32)


def name_hash(name: str) -> tuple[np.uint32, np.float32]:
    """MurmurHash3_32 (seed 0, unsigned) of ``name``'s UTF-8 bytes, and its Cryptomatte float ID.

    Returns:
        ``(hash_uint32, id_float32)``.
    """
    if not isinstance(name, str):
        raise TypeError(f"Cryptomatte names are str, got {type(name).__name__}")
    h = np.uint32(mmh3.hash(name.encode("utf-8"), 0, signed=False))
    return h, uint32_to_float32(np.array([h]))[0]


def name_hashes(names: Iterable[str]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`name_hash` over many names: ``(uint32 array, float32 array)`` in input order."""
    names = list(names)
    h = np.fromiter((mmh3.hash(n.encode("utf-8"), 0, signed=False) for n in names),
                    dtype=np.uint32, count=len(names))
    return h, uint32_to_float32(h)


def id_hex(float_id) -> str:
    """The manifest form of a float ID: its float32 bits as 8 lowercase hex digits."""
    return _hex8(np.asarray(float_id, dtype=np.float32).reshape(()).view(np.uint32))


def _hex8(bits) -> str:
    """A float ID's uint32 bits as the manifest's 8 lowercase hex digits."""
    return f"{int(bits):08x}"


def layer_key(typename: str) -> str:
    """The 7-hex-digit metadata key of a Cryptomatte type (``cryptomatte/<key>/...``)."""
    return id_hex(name_hash(typename)[1])[:7]


def manifest(names: Iterable[str], float_ids=None) -> str:
    """JSON manifest ``{name: "hex8"}`` (keys sorted, duplicates merged) for the header.

    ``float_ids``: the names' float IDs (:func:`name_hashes`, same order) where the caller hashed
    them already (a scene's leaves are hashed once, not every frame)."""
    names = list(names)
    if float_ids is None:
        _, float_ids = name_hashes(names)
    bits = np.asarray(float_ids, dtype=np.float32).reshape(-1).view(np.uint32)
    if bits.size != len(names):
        raise ValueError(f"manifest: {len(names)} names but {bits.size} float IDs")
    return json.dumps(dict(zip(names, _hex8_all(bits), strict=True)), sort_keys=True, separators=(",", ":"))


def _hex8_all(bits: np.ndarray) -> list[str]:
    """:func:`_hex8` of many uint32 values: their big-endian bytes in hex, cut every 8 digits."""
    digits = np.asarray(bits, np.uint32).astype(">u4").tobytes().hex()
    return [digits[i:i + 8] for i in range(0, len(digits), 8)]


def metadata(typename: str, manifest_json: str, *, validate: bool = True) -> dict[str, str]:
    """The four header attributes describing one Cryptomatte type.

    ``validate``: parse ``manifest_json`` first and refuse it if it is not JSON (False where it
    comes from :func:`manifest`, which writes it with ``json.dumps``: parsing a million-leaf
    manifest again costs about as much as writing it).

    Returns:
        ``{"cryptomatte/<key>/name": typename, ".../hash": "MurmurHash3_32",
        ".../conversion": "uint32_to_float32", ".../manifest": manifest_json}``.
    """
    _check_typename(typename)
    if validate:
        json.loads(manifest_json)  # refuse to stamp a manifest no decoder could read
    key = layer_key(typename)
    prefix = f"cryptomatte/{key}/"
    return {prefix + "name": typename, prefix + "hash": HASH_NAME,
            prefix + "conversion": CONVERSION, prefix + "manifest": manifest_json}


def _check_typename(typename: str) -> None:
    if not isinstance(typename, str) or not _TYPENAME.match(typename):
        raise ValueError(f"bad Cryptomatte type name {typename!r}: expected letters, digits and "
                         f"underscores, not starting with a digit (e.g. 'CryptoLeaf')")


# ---------------------------------------------------------------------------------------------
# Ranking filter
# ---------------------------------------------------------------------------------------------

def encode_layers(pixel_index, ids, weights, n_pixels: int, ranks: int = DEFAULT_RANKS,
                  ) -> np.ndarray:
    """Accumulate per-sample IDs into ranked (ID, coverage) pairs per pixel.

    Args:
        pixel_index: int array (S,), the pixel each sample falls in (``y * width + x``).
        ids: float32 array (S,), the sample's Cryptomatte float ID (0.0 = no object).
        weights: float array (S,), the sample's filter weight times its opacity (>= 0).
        n_pixels: number of pixels (``width * height``).
        ranks: number of (ID, coverage) ranks kept per pixel.

    Returns:
        float32 array (n_pixels, ranks, 2): ``[..., 0]`` the ID, ``[..., 1]`` its coverage (summed
        weight / pixel's total weight), ranks sorted by coverage descending (ties: by ID bits);
        unused ranks are (0, 0).
    """
    pix = np.asarray(pixel_index)
    idv = np.asarray(ids)
    w = np.asarray(weights)
    if pix.ndim != 1 or idv.shape != pix.shape or w.shape != pix.shape:
        raise ValueError(f"pixel_index, ids and weights must be 1-D of one length, got shapes "
                         f"{pix.shape}, {idv.shape}, {w.shape}")
    if pix.dtype.kind not in "iu":
        raise ValueError(f"pixel_index must be an integer array, got dtype {pix.dtype}")
    if idv.dtype != np.float32:
        raise ValueError(f"ids must be float32 Cryptomatte IDs, got dtype {idv.dtype}")
    if int(ranks) < 1 or int(n_pixels) < 0:
        raise ValueError(f"need ranks >= 1 and n_pixels >= 0, got ranks={ranks}, "
                         f"n_pixels={n_pixels}")
    ranks, n_pixels = int(ranks), int(n_pixels)
    out = np.zeros((n_pixels, ranks, 2), dtype=np.float32)
    if pix.size == 0:
        return out
    pix = pix.astype(np.int64)
    if pix.min() < 0 or pix.max() >= n_pixels:
        raise ValueError(f"pixel_index out of range [0, {n_pixels}): "
                         f"min {pix.min()}, max {pix.max()}")
    w = w.astype(np.float64)
    if not np.all(np.isfinite(w)) or w.min() < 0.0:
        raise ValueError("weights must be finite and >= 0")
    # 1. Group samples by (pixel, id) and sum their weights.
    gp, gk, cov = _group_sums(pix, idv.view(np.uint32), w)

    # 2. Normalise by the pixel's total weight (background samples included).
    total = np.bincount(pix, weights=w, minlength=n_pixels)
    denom = total[gp]
    cov = np.divide(cov, denom, out=np.zeros_like(cov), where=denom > 0.0)

    # 3. Drop "no object" (ID bits 0) and empty groups, rank the rest within each pixel.
    keep = (gk != 0) & (cov > 0.0)
    gp, gk, cov = gp[keep], gk[keep], cov[keep]
    order = _rank_order(gp, cov)
    gp, gk, cov = gp[order], gk[order], cov[order]
    rank = np.arange(gp.size) - np.searchsorted(gp, gp, side="left")
    top = rank < ranks
    out[gp[top], rank[top], 0] = gk[top].view(np.float32)
    out[gp[top], rank[top], 1] = cov[top]
    return out


def _group_sums(pix: np.ndarray, key: np.ndarray, w: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (pixel, ID bits, summed weight) of each (pixel, ID) group, sorted by pixel then ID bits.

    One stable sort of the 64-bit key ``pixel << 32 | ID bits`` (equal keys keep the samples'
    order, so each group's weights are summed in input order, as a ``lexsort`` by (pixel, ID) did).
    """
    comp = (pix.astype(np.uint64) << np.uint64(32)) | key.astype(np.uint64)
    order = np.argsort(comp, kind="stable")
    c = comp[order]
    starts = np.flatnonzero(np.concatenate(([True], c[1:] != c[:-1])))
    gc = c[starts]
    return ((gc >> np.uint64(32)).astype(np.int64), (gc & np.uint64(0xFFFFFFFF)).astype(np.uint32),
            np.add.reduceat(w[order], starts))


def _rank_order(gp: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """The order of groups sorted by (pixel, ID bits) that ranks them by (pixel, coverage
    descending, ID bits): a stable sort of ``pixel << 32 | descending dense rank of the coverage``
    (equal coverages keep their ID order)."""
    if cov.size == 0:
        return np.zeros(0, np.intp)
    levels, inv = np.unique(cov, return_inverse=True)
    desc = np.uint64(levels.size - 1) - inv.reshape(-1).astype(np.uint64)
    return np.argsort((gp.astype(np.uint64) << np.uint64(32)) | desc, kind="stable")


def layer_channels(typename: str, ranked: np.ndarray, width: int, height: int,
                   ) -> dict[str, np.ndarray]:
    """Lay ranked pairs out as EXR channels ``{typename}00.R/G/B/A``, ``01``, ... (FLOAT).

    Args:
        typename: Cryptomatte type, e.g. ``"CryptoLeaf"``.
        ranked: (width * height, ranks, 2) from :func:`encode_layers`; pixel ``y * width + x``,
            row 0 at the top of the image (EXR scanline order).
        width, height: image size in pixels.

    Returns:
        ``{channel name: float32 (height, width)}``; an odd last rank is padded with (0, 0).
    """
    _check_typename(typename)
    ranked = np.asarray(ranked, dtype=np.float32)
    if ranked.ndim != 3 or ranked.shape[0] != width * height or ranked.shape[2] != 2:
        raise ValueError(f"ranked must have shape ({width * height}, ranks, 2) for a "
                         f"{width}x{height} image, got {ranked.shape}")
    n_ranks = ranked.shape[1]
    channels: dict[str, np.ndarray] = {}
    for level in range((n_ranks + 1) // 2):
        for slot, (id_c, cov_c) in enumerate((("R", "G"), ("B", "A"))):
            r = 2 * level + slot
            for c, comp in ((id_c, 0), (cov_c, 1)):
                name = f"{typename}{level:02d}.{c}"
                if r < n_ranks:
                    channels[name] = np.ascontiguousarray(ranked[:, r, comp].reshape(height, width))
                else:
                    channels[name] = np.zeros((height, width), dtype=np.float32)
    return channels


def matte(channels: Mapping[str, np.ndarray], name: str, typename: str | None = None,
          ) -> np.ndarray:
    """Decode the coverage of object ``name`` from Cryptomatte channels (a reference decoder).

    Args:
        channels: channel name -> (H, W) array, as written by :func:`layer_channels` or read back.
        name: the object name whose matte is wanted.
        typename: the Cryptomatte type; may be omitted when ``channels`` hold only one type.

    Returns:
        float32 (H, W): the sum of the coverages of every rank whose ID equals the name's ID.
    """
    levels: dict[str, list[int]] = {}
    for ch in channels:
        m = _RANK_CHANNEL.match(ch)
        if m:
            levels.setdefault(m.group("type"), []).append(int(m.group("level")))
    if typename is None:
        if len(levels) != 1:
            raise ValueError(f"cannot tell the Cryptomatte type: found {sorted(levels) or 'none'}; "
                             f"pass typename=")
        typename = next(iter(levels))
    if typename not in levels:
        raise ValueError(f"no Cryptomatte channels of type {typename!r} (found: "
                         f"{', '.join(sorted(levels)) or 'none'})")
    target = name_hash(name)[1].view(np.uint32)
    out = None
    for level in sorted(levels[typename]):
        for id_c, cov_c in (("R", "G"), ("B", "A")):
            ids = np.asarray(channels[f"{typename}{level:02d}.{id_c}"], dtype=np.float32)
            cov = np.asarray(channels[f"{typename}{level:02d}.{cov_c}"], dtype=np.float32)
            if out is None:
                out = np.zeros(ids.shape, dtype=np.float32)
            out += np.where(ids.view(np.uint32) == target, cov, np.float32(0.0))
    return out
