"""Lighting facts shared by the render and the USD cache."""

from __future__ import annotations

import math


def sun_direction(elevation_deg: float, azimuth_deg: float) -> list[float]:
    """World direction towards the sun (Y up; azimuth clockwise from +Z towards +X)."""
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    return [math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)]
