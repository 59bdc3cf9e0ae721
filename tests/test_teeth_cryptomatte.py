"""Cryptomatte IDs against references that do not go through leafpipe.render.outputs.cryptomatte: typed-in
MurmurHash3_x86_32 values (published vectors, and values computed once with the ``mmh3`` library),
``mmh3`` called here, and the float32 bit fix-up of the specification written out with struct.
"""

from __future__ import annotations

import json
import struct

import mmh3
import numpy as np
import pytest

from leafpipe.render.outputs import cryptomatte as cm

# MurmurHash3_x86_32, seed 0, of the UTF-8 bytes. "", "hello" and the fox are published test
# vectors of the algorithm; the others were computed once with mmh3 and typed in. The leaf_ and
# Crypto names have exponent bits 0 or 255 (they need the fix-up).
HASHES = {
    "": 0x00000000, "hello": 0x248BFA47, "The quick brown fox jumps over the lazy dog": 0x2E4FF723,
    "Hello, world!": 0xC0363E43, "mädchen": 0x6A4E5613, "равнина": 0x9623511E,
    "leaf.0": 0x49CD3895, "leaf.17": 0x6657983C, "leaves": 0x1872FA34, "ground": 0xC5B51EDE,
    "CryptoLeaf": 0xC7143C90, "CryptoObject": 0x3AE39A58,
    "leaf_00199": 0x80004B59, "leaf_00612": 0x0030BA5C, "leaf_00531": 0xFF9A064E, "leaf_00565": 0x7FEC8B2B,
    "CryptoMatte132": 0xFFAA7A15, "CryptoMaterial71": 0x0049A82F,
}


def spec_float_bits(h: int) -> int:
    """Cryptomatte 1.2 "uint32_to_float32": flip bit 23 when the float's exponent bits are all 0
    (zero/denormal) or all 1 (inf/NaN), so every ID is a normal finite float32."""
    exponent = (h >> 23) & 0xFF
    return h ^ (1 << 23) if exponent in (0, 0xFF) else h


def as_float(bits: int) -> np.float32:
    return np.float32(struct.unpack("<f", struct.pack("<I", bits))[0])


def test_typed_values_are_murmur3():
    assert mmh3.hash(b"", 1, signed=False) == 0x514E28B7         # published vector, seed 1
    for name, h in HASHES.items():
        assert mmh3.hash(name.encode("utf-8"), 0, signed=False) == h, name


@pytest.mark.parametrize("name", sorted(HASHES))
def test_name_hash_is_murmur3_with_the_fixup(name):
    h, f = cm.name_hash(name)
    assert int(h) == HASHES[name]
    bits = spec_float_bits(HASHES[name])
    assert f.dtype == np.float32 and int(np.float32(f).view(np.uint32)) == bits
    assert np.isfinite(f) and (abs(f) >= np.finfo(np.float32).tiny)
    assert cm.id_hex(f) == f"{bits:08x}"


def test_name_hashes_and_manifest_equal_the_reference():
    names = sorted(HASHES)
    h, f = cm.name_hashes(names)
    assert [int(x) for x in h] == [HASHES[n] for n in names]
    assert [int(x) for x in f.view(np.uint32)] == [spec_float_bits(HASHES[n]) for n in names]
    assert json.loads(cm.manifest(names)) == {n: f"{spec_float_bits(HASHES[n]):08x}" for n in names}
    # and through mmh3 directly for many names, the render's leaf names included
    many = [f"leaf.{i}" for i in range(5000)]
    _, f = cm.name_hashes(many)
    want = [spec_float_bits(mmh3.hash(n.encode(), 0, signed=False)) for n in many]
    assert f.view(np.uint32).tolist() == want
    assert any(w != mmh3.hash(n.encode(), 0, signed=False) for n, w in zip(many, want, strict=True))   # fix-ups among them


@pytest.mark.parametrize("typename", ["CryptoLeaf", "CryptoObject", "CryptoMatte132", "CryptoMaterial71"])
def test_layer_key_and_metadata(typename):
    """The metadata key is the first 7 hex digits of the type name's float ID (after the fix-up,
    as the reference decoders compute it)."""
    key = f"{spec_float_bits(HASHES[typename]):08x}"[:7]
    assert cm.layer_key(typename) == key
    man = cm.manifest(["leaf.0", "leaf.17"])
    assert cm.metadata(typename, man) == {f"cryptomatte/{key}/name": typename,
                                          f"cryptomatte/{key}/hash": "MurmurHash3_32",
                                          f"cryptomatte/{key}/conversion": "uint32_to_float32",
                                          f"cryptomatte/{key}/manifest": man}
    assert json.loads(man) == {"leaf.0": "49cd3895", "leaf.17": "6657983c"}


def test_matte_of_a_name_picks_its_typed_id():
    """A pixel whose rank 0 holds the float ID of "leaf.17" (typed bits) is in its matte."""
    ids = np.zeros((1, 6, 2), np.float32)
    ids[0, 0] = (as_float(0x6657983C), 0.75)
    ids[0, 1] = (as_float(0x49CD3895), 0.25)
    chans = cm.layer_channels("CryptoLeaf", ids, 1, 1)
    assert cm.matte(chans, "leaf.17")[0, 0] == np.float32(0.75)
    assert cm.matte(chans, "leaf.0")[0, 0] == np.float32(0.25)
