"""Counter-based randomness keyed by identity: (shot seed, leaf id, stream).

Every per-leaf random quantity in leafpipe is drawn here, through Dr.Jit's Philox4x32 generator with

* key (64-bit seed) = the shot seed,
* counter_0 = the leaf id, counter_1 = a fixed tag naming the quantity (a "stream"),
* counter_2 = the block index (each block yields four uniforms).

So a leaf's values depend on nothing but (seed, leaf id, stream): not on the number of leaves, the
order they were generated in, the chunk of frames or the thread count, and they are the same on the
LLVM and CUDA backends.
"""

from __future__ import annotations

import zlib

from leafpipe import backend


def stream_tag(name: str) -> int:
    """A stable 32-bit tag for a named random stream (CRC-32 of its name)."""
    return zlib.crc32(name.encode("utf-8")) & 0xFFFFFFFF


def leaf_uniforms(seed: int, leaf_ids, stream: str, count: int) -> list:
    """``count`` independent uniforms in [0, 1) per leaf, as a list of backend Float arrays.

    Args:
        seed: the shot seed (0 <= seed < 2**64).
        leaf_ids: backend UInt32 array (or anything it converts from) of leaf ids.
        stream: name of the quantity drawn, e.g. ``"features.labels"``.
        count: number of uniforms per leaf.
    """
    m = backend.current().module
    ids = leaf_ids if isinstance(leaf_ids, m.UInt32) else m.UInt32(leaf_ids)
    tag = m.UInt32(stream_tag(stream))
    out = []
    block = 0
    while len(out) < count:
        gen = m.Philox4x32(m.UInt64(seed & 0xFFFFFFFFFFFFFFFF), ids, tag, m.UInt32(block))
        v = gen.next_float32x4()
        out.extend(v[i] for i in range(4))
        block += 1
    return out[:count]


def leaf_normals(seed: int, leaf_ids, stream: str, count: int) -> list:
    """``count`` independent standard normal variates per leaf (Box-Muller on :func:`leaf_uniforms`)."""
    import drjit as dr

    m = backend.current().module
    u = leaf_uniforms(seed, leaf_ids, stream, 2 * ((count + 1) // 2))
    out = []
    for i in range(0, len(u), 2):
        r = dr.sqrt(-2.0 * dr.log(dr.maximum(1.0 - u[i], 1e-12)))
        phi = 2.0 * dr.pi * u[i + 1]
        out += [r * dr.cos(phi), r * dr.sin(phi)]
    return [m.Float(x) for x in out[:count]]
