"""Solid (3D) procedural textures of the set: bark and lawn, evaluated where a ray hits, no UVs.

Mitsuba 3.9.1 has no procedural noise texture, so these are Python ``mi.Texture`` plugins (their
``eval`` is traced into the integrator's kernel like any BSDF code; one code path for LLVM and
CUDA). Both are built on :func:`value_noise`: trilinear value noise on the integer lattice, with a
quintic fade, whose lattice values come from an integer hash (:func:`lattice_hash`; the numpy
twin in ``tests/test_textures_solid.py`` checks it). Textures depend only on the world position:
the same frame renders the same picture on every backend and every chunking.

* ``leafpipe_bark`` (:func:`bark_bsdf`): the albedo times a ridged, vertically stretched noise
  (fissures about 4 cm across and 25 cm long) and a slow lichen-grey blotch; mean about the albedo.
* ``leafpipe_lawn`` (:func:`ground_bsdf`): the albedo varied between lush and dry grass in patches
  of a few metres and tens of metres, with a fine clump pattern; ``leafpipe_lawn_normal`` tilts the
  shading normal by clump-scale noise (Mitsuba's ``normalmap``), so the sun rakes across the lawn.

Bark and set pieces are ``twosided`` (:func:`twosided`): a face seen from its back is shaded like
its front instead of black (Mitsuba's one-sided ``diffuse`` is black from behind).
"""

from __future__ import annotations

import numpy as np

_registered: set[str] = set()

#: Odd multipliers of the lattice hash (x, y, z) and of its final mix.
HASH_PRIMES = (0x8DA6B343, 0xD8163841, 0xCB1AB31F)


def lattice_hash(ix, iy, iz):
    """A value in [0, 1) per integer lattice point (Dr.Jit ``UInt32``/``Int32`` arrays)."""
    import mitsuba as mi

    h = mi.UInt32(ix) * HASH_PRIMES[0] ^ mi.UInt32(iy) * HASH_PRIMES[1] ^ mi.UInt32(iz) * HASH_PRIMES[2]
    h = (h ^ (h >> 16)) * 0x7FEB352D
    h = (h ^ (h >> 15)) * 0x846CA68B
    h = h ^ (h >> 16)
    return mi.Float(h >> 8) * (1.0 / (1 << 24))


def _fade(t):
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def value_noise(p):
    """Trilinear value noise in [0, 1) of points ``p`` (``mi.Vector3f``), lattice spacing 1."""
    import drjit as dr
    import mitsuba as mi

    f = dr.floor(p)
    i = mi.Vector3i(f)
    t = p - f
    u = mi.Vector3f(_fade(t.x), _fade(t.y), _fade(t.z))
    out = mi.Float(0.0)
    for dx in (0, 1):
        wx = u.x if dx else 1.0 - u.x
        for dy in (0, 1):
            wy = u.y if dy else 1.0 - u.y
            for dz in (0, 1):
                wz = u.z if dz else 1.0 - u.z
                out += wx * wy * wz * lattice_hash(i.x + dx, i.y + dy, i.z + dz)
    return out


def value_noise_2d(x, z):
    """:func:`value_noise` on the plane y = 0 (exactly its values there), with 4 lattice points
    instead of 8: the lawn's noise."""
    import drjit as dr
    import mitsuba as mi

    fx, fz = dr.floor(x), dr.floor(z)
    ix, iz = mi.Int32(fx), mi.Int32(fz)
    ux, uz = _fade(x - fx), _fade(z - fz)
    zero = mi.Int32(0)
    return ((1.0 - ux) * (1.0 - uz) * lattice_hash(ix, zero, iz) + ux * (1.0 - uz) * lattice_hash(ix + 1, zero, iz)
            + (1.0 - ux) * uz * lattice_hash(ix, zero, iz + 1) + ux * uz * lattice_hash(ix + 1, zero, iz + 1))


def fbm_2d(x, z, octaves: int):
    """:func:`fbm` of :func:`value_noise_2d` (the same octave offsets along x and z)."""
    total, amp, norm = 0.0, 1.0, 0.0
    for k in range(octaves):
        s, o = float(2 ** k), float(17 * k)
        total = total + amp * value_noise_2d(x * s + o, z * s + o)
        norm += amp
        amp *= 0.5
    return total * (1.0 / norm)


def fbm(p, octaves: int):
    """Sum of ``octaves`` octaves of :func:`value_noise` (lacunarity 2, gain 1/2), in [0, 1)."""
    total, amp, norm = 0.0, 1.0, 0.0
    for k in range(octaves):
        total = total + amp * value_noise(p * float(2 ** k) + float(17 * k))
        norm += amp
        amp *= 0.5
    return total * (1.0 / norm)


def bark_pattern(p):
    """Bark brightness (mean about 1) at world points: fissures plus a slow grey blotch."""
    import drjit as dr
    import mitsuba as mi

    q = mi.Vector3f(p.x * 25.0, p.y * 4.0, p.z * 25.0)       # fissures: narrow across, long up the stem
    ridge = 1.0 - dr.abs(2.0 * fbm(q, 2) - 1.0)               # 1 on a ridge, 0 in a fissure
    blotch = value_noise(p * 2.0)
    return (0.35 + 1.1 * ridge * ridge) * (0.8 + 0.4 * blotch)


def lawn_pattern(p):
    """(dryness in [0, 1], brightness about 1) of the lawn at world points."""
    dry = fbm_2d(p.x * (1.0 / 9.0), p.z * (1.0 / 9.0), 2)   # patches of a few to tens of metres
    clumps = value_noise_2d(p.x * 6.0, p.z * 6.0)            # tufts of about 15 cm
    return dry, 0.7 + 0.6 * clumps


def register() -> None:
    """Register ``leafpipe_bark``, ``leafpipe_lawn`` and ``leafpipe_lawn_normal`` for the variant."""
    import mitsuba as mi

    if mi.variant() in _registered:
        return

    class _Solid(mi.Texture):
        def __init__(self, props):
            mi.Texture.__init__(self, props)
            self.rgb = tuple(float(props.get(f"c{k}", 0.5)) for k in range(3))
            self.colour = mi.Color3f(*self.rgb)

        def eval_3(self, si, active=True):
            return mi.Vector3f(self.eval(si, active))

        def eval_1(self, si, active=True):
            return mi.luminance(self.eval(si, active))

        def mean(self):
            return float(np.dot([0.2126, 0.7152, 0.0722], self.rgb))

        def is_spatially_varying(self):
            return True

    class _Bark(_Solid):
        def eval(self, si, active=True):
            return self.colour * bark_pattern(si.p)

    class _Lawn(_Solid):
        def eval(self, si, active=True):
            dry, bright = lawn_pattern(si.p)
            straw = mi.Color3f(self.colour.x * 2.2, self.colour.y * 1.35, self.colour.z * 1.2)
            return (self.colour * (1.0 - 0.6 * dry) + straw * (0.6 * dry)) * bright

    class _LawnNormal(_Solid):
        def eval(self, si, active=True):
            import drjit as dr

            x, z = si.p.x * 20.0, si.p.z * 20.0
            tilt = self.rgb[0]
            nx = tilt * (2.0 * value_noise_2d(x, z) - 1.0)
            ny = tilt * (2.0 * value_noise_2d(x + 31.0, z + 31.0) - 1.0)
            n = dr.normalize(mi.Vector3f(nx, ny, 1.0))
            return mi.Color3f(0.5 * n.x + 0.5, 0.5 * n.y + 0.5, 0.5 * n.z + 0.5)

    mi.register_texture("leafpipe_bark", lambda props: _Bark(props))
    mi.register_texture("leafpipe_lawn", lambda props: _Lawn(props))
    mi.register_texture("leafpipe_lawn_normal", lambda props: _LawnNormal(props))
    _registered.add(mi.variant())


def _colour_props(rgb) -> dict:
    return {f"c{k}": float(x) for k, x in enumerate(np.asarray(rgb, np.float64).ravel()[:3])}


def twosided(bsdf: dict) -> dict:
    """``bsdf`` shaded alike from both sides (Mitsuba's ``twosided``)."""
    return {"type": "twosided", "bsdf": bsdf}


def bark_bsdf(albedo) -> dict:
    """Two-sided diffuse bark of mean albedo ``albedo`` (linear Rec.709), textured (module doc)."""
    register()
    return twosided({"type": "diffuse", "reflectance": {"type": "leafpipe_bark", **_colour_props(albedo)}})


def ground_bsdf(albedo, normal_tilt: float = 0.35) -> dict:
    """The lawn: diffuse with the ``leafpipe_lawn`` albedo under a clump-scale normal map."""
    register()
    return {"type": "normalmap",
            "normalmap": {"type": "leafpipe_lawn_normal", "c0": float(normal_tilt)},
            "bsdf": {"type": "diffuse", "reflectance": {"type": "leafpipe_lawn", **_colour_props(albedo)}}}
