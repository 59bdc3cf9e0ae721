"""Lighting facts shared by the render and the USD cache.

Conventions (also in the config reference and ``docs/images/conventions.png``): world Y up; the
sun's azimuth is measured in the ground plane from +Z towards +X (90 degrees = the sun in the +X
direction), its elevation above the horizon; :func:`sun_direction` is the unit vector *towards*
the sun, so shadows fall along its horizontal opposite.

USD light units (UsdLux): a light's ``intensity * 2**exposure`` times its ``color`` is the
luminance it emits, in nits (cd/m^2); a *normalized* ``DistantLight`` reads it as the illuminance
it delivers, in lux, on a surface facing it. Mitsuba's ``sunsky`` has no photometric unit: its
values are relative radiance (the frames' pixel values). :data:`LUX_PER_MITSUBA_UNIT` ties the two:
one unit of sunsky irradiance is that many lux, pinned so that the zenith sun of a clear sky
(turbidity 3, ``sun_scale`` 1; measured irradiance luminance 1.318) gives 100 000 lux, a
textbook clear-day direct illuminance. ``sun_scale`` and ``sky_scale`` scale the lux and nits
linearly, exactly as they scale the render.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Lux per unit of Mitsuba ``sunsky`` irradiance (nits per unit of its radiance); see the module doc.
LUX_PER_MITSUBA_UNIT = 76000.0
#: Stratified samples per axis of the light-rig integrals (deterministic, no random numbers).
_GRID = 256
#: Luminance weights of linear Rec.709 (ITU-R BT.709 Y row).
_Y709 = np.array([0.2126, 0.7152, 0.0722])


def sun_direction(elevation_deg: float, azimuth_deg: float) -> list[float]:
    """World direction towards the sun (Y up; azimuth clockwise from +Z towards +X, seen from above)."""
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    return [math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)]


@dataclass(frozen=True)
class LightRig:
    """The shot's lights in UsdLux terms (colours linear Rec.709, luminance 1 = white)."""

    sun_lux: float                        # normalized DistantLight intensity (0: no sun)
    sun_colour: tuple[float, float, float]
    dome_nits: float                      # DomeLight intensity
    dome_colour: tuple[float, float, float]
    dome_texture: str | None = None       # absolute path of the envmap (lat-long), or None


def luminance(rgb) -> float:
    """Luminance Y of a linear Rec.709 colour."""
    return float(np.dot(_Y709, np.asarray(rgb, dtype=np.float64)))


def sunsky_irradiance(lighting) -> tuple[np.ndarray, np.ndarray]:
    """Mitsuba ``sunsky`` irradiances of ``lighting`` (a config ``Lighting``), linear Rec.709 RGB.

    Returns:
        ``(sun, sky)``: the sun's irradiance on a surface facing it (sky off) and the sky's on a
        horizontal surface (sun off), both in Mitsuba units, from the emitter's own
        ``sample_direction`` over a stratified grid; the current Mitsuba variant (any ``*_rgb``).
    """
    d = np.asarray(sun_direction(lighting.sun_elevation_deg, lighting.sun_azimuth_deg))
    sun = _irradiance(lighting, 1.0, 0.0, d) * float(lighting.sun_scale)
    sky = _irradiance(lighting, 0.0, 1.0, np.array([0.0, 1.0, 0.0])) * float(lighting.sky_scale)
    return sun, sky


def sunsky_dict(lighting, sun_scale: float, sky_scale: float) -> dict:
    """Mitsuba's ``sunsky`` for ``lighting`` (a config ``Lighting``) at the given scales, rotated
    from its Z up to the shot's Y up: the render's light and the one the USD rig is measured on."""
    import mitsuba as mi

    return {"type": "sunsky", "sun_direction": sun_direction(lighting.sun_elevation_deg, lighting.sun_azimuth_deg),
            "turbidity": float(lighting.turbidity), "sun_scale": float(sun_scale), "sky_scale": float(sky_scale),
            "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90.0)}


def _irradiance(lighting, sun_scale: float, sky_scale: float, normal: np.ndarray) -> np.ndarray:
    import drjit as dr
    import mitsuba as mi

    em = mi.load_dict(sunsky_dict(lighting, sun_scale, sky_scale))
    u = (np.arange(_GRID) + 0.5) / _GRID
    uu, vv = (a.ravel() for a in np.meshgrid(u, u))
    it = dr.zeros(mi.Interaction3f, uu.size)
    ds, weight = em.sample_direction(it, mi.Point2f(uu, vv))
    cos = dr.maximum(0.0, dr.dot(ds.d, mi.Vector3f(*map(float, normal))))
    return np.array([float(np.mean(np.asarray(weight[i] * cos))) for i in range(3)])


def usd_light_rig(lighting, envmap_path: str | None = None) -> LightRig:
    """The shot's lights for USD: sun and dome in lux/nits (module doc), colours of unit luminance.

    ``sunsky``: a sun of the sunsky's sun irradiance and colour, and a uniform dome whose radiance
    is the sky's cosine-weighted mean (``sky irradiance / pi``), so a horizontal surface receives
    the same sky light as in the render. ``envmap``: no sun (the map holds it) and a dome textured
    with ``envmap_path`` at ``envmap_scale`` (the map's values are Mitsuba radiance units).
    """
    if lighting.type == "envmap":
        return LightRig(0.0, (1.0, 1.0, 1.0), LUX_PER_MITSUBA_UNIT * float(lighting.envmap_scale),
                        (1.0, 1.0, 1.0), str(envmap_path or lighting.envmap))
    sun, sky = sunsky_irradiance(lighting)
    dome = sky / math.pi
    # Rounded (1 lux, 0.1 nit, 1e-4 in colour) so float32 differences of the backends do not show.
    return LightRig(round(LUX_PER_MITSUBA_UNIT * luminance(sun)), _unit_colour(sun),
                    round(LUX_PER_MITSUBA_UNIT * luminance(dome), 1), _unit_colour(dome))


def _unit_colour(rgb: np.ndarray) -> tuple[float, float, float]:
    y = luminance(rgb)
    return tuple(round(float(c / y), 4) for c in rgb) if y > 0 else (1.0, 1.0, 1.0)
