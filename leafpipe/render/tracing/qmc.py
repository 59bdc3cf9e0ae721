"""Owen-scrambled Sobol samples of a pixel: ``render.sampler: sobol``.

The independent sampler draws every random number of a sample apart. With sub-pixel leaves, the
error of a pixel at a few tens of samples is mostly WHERE its samples land: on the film (which
leaves they cover), on the lens (which of the defocused leaves they see) and towards the sun (which
leaves shadow them). Stratifying those dimensions is the oldest lever against that error
(Cook 1986; what Cycles, RenderMan and pbrt do by default). Here each of them is a 2-D pair of
Burley's (2020, "Practical Hash-based Owen Scrambling", JCGT 9(4)) padded, shuffled, Owen-scrambled
Sobol sequence:

* pair ``p`` of the sample with index ``i`` in its pixel is the point ``(VdC(j), Sobol_2(j))`` of
  the first two Sobol dimensions (a (0, 2)-sequence) at ``j = NUS(i, seed_p)``, each coordinate
  then Owen-scrambled with its own seed: ``x = NUS(reverse(VdC(j)), seed_x)``, and so on.
  ``NUS`` is the hash-based nested uniform scramble (bit reversal around a Laine-Karras permutation).
* Scrambling the index only permutes it inside aligned power-of-two blocks, so the first ``2^k``
  samples of a pixel are still a (0, k, 2)-net in every pair (one point in each of ``2^k``
  elementary intervals of any shape), and any first ``n`` are a union of such nets: adaptive
  sampling's passes extend a pixel's samples without breaking them. Different index scrambles
  decorrelate the pairs (the padding).
* The seeds come from (tile seed of the sub-frame, pixel, pair) through TEA: a pixel's samples do not
  depend on the tile it is traced in, the chunk or the thread count; every pixel has its own
  scramble, so the remaining error is uncorrelated from pixel to pixel (no structured artefacts).

The dimensions after the first surface (indirect bounces, Russian roulette) stay the independent
sampler's: they matter little to the error at the spp counts of a film frame, and leaving them
random keeps the estimator's other random numbers exactly those of ``independent``.
"""

from __future__ import annotations

PAIRS = ("pixel", "lens", "emitter", "bsdf", "bsdf_1d")   # the 2-D pairs drawn, in order


def reverse_bits(x):
    """Bit reversal of a Dr.Jit UInt32 (numpy uint32 works too)."""
    x = ((x >> 1) & 0x55555555) | ((x & 0x55555555) << 1)
    x = ((x >> 2) & 0x33333333) | ((x & 0x33333333) << 2)
    x = ((x >> 4) & 0x0F0F0F0F) | ((x & 0x0F0F0F0F) << 4)
    x = ((x >> 8) & 0x00FF00FF) | ((x & 0x00FF00FF) << 8)
    return (x >> 16) | (x << 16)


def laine_karras(x, seed):
    """Burley's (2020) improved Laine-Karras permutation: each output bit depends only on the
    input bits at its own and LOWER positions (multiplications and additions carry upwards)."""
    x = x ^ (x * 0x3D20ADEA)
    x = x + seed
    x = x * ((seed >> 16) | 1)
    x = x ^ (x * 0x05526C56)
    return x ^ (x * 0x53A22864)


def nested_uniform_scramble(x, seed):
    """Owen scrambling in base 2 of 32-bit ``x``: each bit flips by a hash of the bits ABOVE it."""
    return reverse_bits(laine_karras(reverse_bits(x), seed))


def sobol_2(i):
    """The second Sobol dimension (Joe-Kuo direction numbers: ``v_1 = 2^31``, ``v_k = v_{k-1} ^
    (v_{k-1} >> 1)``) of the 32-bit indices ``i`` (UInt32), as 32-bit integers."""
    import drjit as dr

    t = type(i)
    out, v = t(0), 1 << 31
    for b in range(32):
        out = out ^ dr.select((i & (1 << b)) != 0, t(v), t(0))
        v ^= v >> 1
    return out


def _to_unit(x):
    """32-bit integers to floats in [0, 1) (the top 24 bits, so 1 is never reached in float32)."""
    import mitsuba as mi

    return mi.Float(x >> 8) * (1.0 / (1 << 24))


class SobolPixelSamples:
    """The Owen-scrambled Sobol pairs (:data:`PAIRS`) of a wavefront of samples.

    Args:
        pixel: UInt32 per lane, the sample's pixel (row-major).
        index: UInt32 per lane, the sample's index in its pixel's sequence.
        seed: the sequence seed (one per sub-frame).
    """

    def __init__(self, pixel, index, seed: int):
        import drjit as dr
        import mitsuba as mi

        self._key = mi.sample_tea_32(dr.opaque(mi.UInt32, int(seed) & 0xFFFFFFFF), pixel)[0]
        self._index = index

    def pair(self, name: str):
        """The Point2f of pair ``name`` (one of :data:`PAIRS`) of every lane."""
        import drjit as dr
        import mitsuba as mi

        p = PAIRS.index(name)
        seeds = [mi.sample_tea_32(self._key, dr.opaque(mi.UInt32, 3 * p + k))[0] for k in range(3)]
        j = nested_uniform_scramble(self._index, seeds[0])
        x = nested_uniform_scramble(reverse_bits(j), seeds[1])
        y = nested_uniform_scramble(sobol_2(j), seeds[2])
        return mi.Point2f(_to_unit(x), _to_unit(y))
