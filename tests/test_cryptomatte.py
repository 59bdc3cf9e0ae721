"""Cryptomatte IDs, ranking filter, channel layout and metadata."""

import json
import re
import struct

import numpy as np
import pytest

from leafpipe.render.outputs import cryptomatte as cm

# Test vectors of the reference implementation (Psyop/Cryptomatte, nuke/cryptomatte_utilities_tests.py)
REFERENCE_FLOATS = {
    "hello": 6.0705627102400005616e-17,
    "cube": -4.08461912519e+15,
    "sphere": 2.79018604383e+15,
    "plane": 3.66557617593e-11,
    "равнина": -1.3192631212399999468e-25,   # "plane" in Bulgarian
    "mädchen": 6.2361298211599995797e+25,
}
# Manifest entries of the specification's example ({"bunny":"13851a76", "default":"42c9679f"}).
SPEC_MANIFEST = {"bunny": "13851a76", "default": "42c9679f", "bunny_porcelain_mat": "b24b26d4"}


def _reference_float(h: int) -> float:
    """The spec's conversion, written independently with struct: flip bit 23 if exp is 0 or 255."""
    exp = (h >> 23) & 255
    if exp in (0, 255):
        h ^= 1 << 23
    return struct.unpack("<f", struct.pack("<I", h))[0]


@pytest.mark.parametrize("name,expected", sorted(REFERENCE_FLOATS.items()))
def test_reference_hash_floats(name, expected):
    _, f = cm.name_hash(name)
    assert f.dtype == np.float32
    assert f == np.float32(expected)


@pytest.mark.parametrize("name,hex8", sorted(SPEC_MANIFEST.items()))
def test_spec_manifest_ids(name, hex8):
    h, f = cm.name_hash(name)
    assert cm.id_hex(f) == hex8
    assert json.loads(cm.manifest([name])) == {name: hex8}


def test_manifest_from_precomputed_ids():
    """A manifest built from float IDs hashed earlier (a scene's leaves, once) equals the one that
    hashes the names itself, and its entries are the spec's IDs; mismatched lengths are refused."""
    names = sorted(SPEC_MANIFEST) + ["leaf.17", "leaf.3"]
    _, ids = cm.name_hashes(names)
    assert cm.manifest(names, ids) == cm.manifest(names)
    got = json.loads(cm.manifest(names, ids))
    assert {k: got[k] for k in SPEC_MANIFEST} == SPEC_MANIFEST
    assert list(got) == sorted(names)                      # keys sorted
    with pytest.raises(ValueError):
        cm.manifest(names, ids[:-1])


def test_exponent_fixup_cases():
    # Names whose raw hash has exponent 0 / 255 (found by search): bit 23 must be flipped.
    for name, raw in (("leaf_00199", 0x80004B59), ("leaf_00612", 0x0030BA5C),
                      ("leaf_00531", 0xFF9A064E), ("leaf_00565", 0x7FEC8B2B)):
        h, f = cm.name_hash(name)
        assert int(h) == raw
        assert int(np.float32(f).view(np.uint32)) == raw ^ (1 << 23)
        assert np.isfinite(f) and abs(f) >= np.finfo(np.float32).tiny


def test_conversion_never_nan_inf_denormal():
    rng = np.random.default_rng(12345)
    names = [f"leaf_{i}_{rng.integers(1 << 30)}" for i in range(20000)]
    h, f = cm.name_hashes(names)
    assert np.all(np.isfinite(f))
    assert np.all(np.abs(f) >= np.finfo(np.float32).tiny)  # no zero, no denormal
    # Matches the independent scalar reference bit for bit (on a subset) ...
    for hi, fi in zip(h[:500], f[:500], strict=True):
        assert np.float32(_reference_float(int(hi))).view(np.uint32) == fi.view(np.uint32)
    # ... and the vectorised conversion handles every exponent edge case directly.
    edge = np.array([0, 0x007FFFFF, 0x80000000, 0x7F800000, 0x7FFFFFFF, 0xFF800001, 0x3F800000],
                    dtype=np.uint32)
    ef = cm.uint32_to_float32(edge)
    assert np.all(np.isfinite(ef)) and np.all(np.abs(ef) >= np.finfo(np.float32).tiny)
    assert ef[-1] == np.float32(1.0)  # untouched when the exponent is fine


def _two_objects(width=8, height=6, spp=16):
    """Left part covered by "leaf_a", right by "leaf_b", an edge column split 25/75."""
    rng = np.random.default_rng(7)
    _, (ida, idb) = cm.name_hashes(["leaf_a", "leaf_b"])
    n = width * height
    pix = np.repeat(np.arange(n), spp)
    x = pix % width
    frac = rng.random(pix.size)
    ids = np.where(x < 3, ida, idb).astype(np.float32)
    edge = x == 3
    ids[edge] = np.where(frac[edge] < 0.25, ida, idb)
    weights = rng.uniform(0.5, 1.5, pix.size).astype(np.float32)  # filter weights
    mask_a = np.zeros(n)
    np.add.at(mask_a, pix, np.where(ids == ida, weights, 0.0))
    mask_a /= np.bincount(pix, weights=weights, minlength=n)
    return pix, ids, weights, mask_a.reshape(height, width), width, height


def test_encode_two_objects_coverage_and_mattes():
    pix, ids, weights, mask_a, w, h = _two_objects()
    order = np.random.default_rng(3).permutation(pix.size)  # sample order must not matter
    ranked = cm.encode_layers(pix[order], ids[order], weights[order], w * h, ranks=6)
    assert ranked.shape == (w * h, 6, 2) and ranked.dtype == np.float32
    np.testing.assert_allclose(ranked[:, :, 1].sum(axis=1), 1.0, atol=1e-6)
    assert np.all(np.diff(ranked[:, :, 1], axis=1) <= 0)       # ranks sorted by coverage
    chans = cm.layer_channels("CryptoLeaf", ranked, w, h)
    assert sorted(chans) == sorted(f"CryptoLeaf{l:02d}.{c}" for l in range(3) for c in "RGBA")
    ma = cm.matte(chans, "leaf_a")
    mb = cm.matte(chans, "leaf_b")
    np.testing.assert_allclose(ma, mask_a, atol=1e-6)
    np.testing.assert_allclose(mb, 1.0 - mask_a, atol=1e-6)
    assert np.all(ma[:, :3] == 1.0) and np.all(ma[:, 4:] == 0.0)
    assert 0.05 < ma[:, 3].mean() < 0.5
    assert np.all(cm.matte(chans, "leaf_c") == 0.0)


def test_background_counts_in_weight_but_is_not_ranked():
    _, (ida,) = cm.name_hashes(["leaf_a"])
    pix = np.array([0, 0, 0, 0, 1])
    ids = np.array([ida, ida, ida, 0.0, 0.0], dtype=np.float32)
    ranked = cm.encode_layers(pix, ids, np.ones(5, np.float32), 2, ranks=2)
    np.testing.assert_allclose(ranked[0], [[ida, 0.75], [0.0, 0.0]])
    np.testing.assert_array_equal(ranked[1], 0.0)


def test_rank_truncation_keeps_the_largest():
    names = [f"o{i}" for i in range(8)]
    _, ids = cm.name_hashes(names)
    pix = np.zeros(8, dtype=np.int64)
    weights = np.arange(1, 9, dtype=np.float32)          # o7 heaviest
    ranked = cm.encode_layers(pix, ids, weights, 1, ranks=6)
    np.testing.assert_array_equal(ranked[0, :, 0], ids[::-1][:6])
    np.testing.assert_allclose(ranked[0, :, 1], weights[::-1][:6] / weights.sum(), rtol=1e-6)


def test_metadata_keys():
    man = cm.manifest(["leaf_a", "leaf_b", "leaf_a"])
    md = cm.metadata("CryptoLeaf", man)
    key = cm.layer_key("CryptoLeaf")
    assert re.fullmatch(r"[0-9a-f]{7}", key)
    assert key == cm.id_hex(cm.name_hash("CryptoLeaf")[1])[:7]
    assert md == {f"cryptomatte/{key}/name": "CryptoLeaf",
                  f"cryptomatte/{key}/hash": "MurmurHash3_32",
                  f"cryptomatte/{key}/conversion": "uint32_to_float32",
                  f"cryptomatte/{key}/manifest": man}
    assert json.loads(man) == {n: cm.id_hex(cm.name_hash(n)[1]) for n in ("leaf_a", "leaf_b")}


def test_bad_inputs():
    with pytest.raises(ValueError, match="out of range"):
        cm.encode_layers(np.array([5]), np.ones(1, np.float32), np.ones(1), 3)
    with pytest.raises(ValueError, match="float32"):
        cm.encode_layers(np.array([0]), np.ones(1), np.ones(1), 3)
    with pytest.raises(ValueError, match="type name"):
        cm.metadata("Crypto.Leaf", "{}")


def _reference_ranks(pix, ids, weights, n_pixels, ranks):
    """encode_layers written plainly: per pixel a dict of ID bits -> summed weight (in sample order),
    coverage = sum / pixel total, ranked by coverage descending then ID bits, ID 0 dropped."""
    out = np.zeros((n_pixels, ranks, 2), np.float32)
    bits = ids.view(np.uint32)
    for p in range(n_pixels):
        sel = np.flatnonzero(pix == p)
        total = float(sum(float(weights[i]) for i in sel))
        sums: dict[int, float] = {}
        for i in sel:
            sums[int(bits[i])] = sums.get(int(bits[i]), 0.0) + float(weights[i])
        cov = {b: (s / total if total > 0 else 0.0) for b, s in sums.items() if b != 0}
        cov = {b: c for b, c in cov.items() if c > 0}
        for r, (b, c) in enumerate(sorted(cov.items(), key=lambda bc: (-bc[1], bc[0]))[:ranks]):
            out[p, r] = (np.array([b], np.uint32).view(np.float32)[0], c)
    return out


@pytest.mark.parametrize("seed", range(6))
def test_encode_matches_a_plain_per_pixel_reference(seed):
    # Random samples with equal coverages (ties go by ID bits), weights that are counts, fractions
    # or all zero, the largest and smallest ID bits, and pixels with only background.
    rng = np.random.default_rng(seed)
    n_pix, n = 7, 400
    pool = np.array([0, 1, 7, 0x3F800000, 0x80000001, 0xFFFFFFFE], np.uint32)[: 2 + seed % 5]
    pix = rng.integers(0, n_pix - 1, n)                          # the last pixel gets no sample
    ids = rng.choice(pool, n).view(np.float32)
    weights = [rng.integers(0, 4, n).astype(np.float64), rng.random(n), np.full(n, 0.1), np.zeros(n)][seed % 4]
    ranks = 1 + seed % 4
    got = cm.encode_layers(pix, ids, weights, n_pix, ranks=ranks)
    assert got.tobytes() == _reference_ranks(pix, ids, weights, n_pix, ranks).tobytes()
    only_background = cm.encode_layers(pix, np.zeros(n, np.float32), weights, n_pix, ranks=ranks)
    assert not only_background.any()


def test_manifest_hex_of_every_id():
    # The manifest's hex digits are the float ID's bits, zero-padded, for the bits a float32 may hold.
    bits = np.array([0, 1, 0x00800000, 0x3F800000, 0x7F7FFFFF, 0xFFFFFFFF, 0x0ABCDEF0], np.uint32)
    names = [f"n{i}" for i in range(len(bits))]
    man = json.loads(cm.manifest(names, bits.view(np.float32)))
    assert man == {n: format(int(b), "08x") for n, b in zip(names, bits, strict=True)}
