"""The world past the set: a distant tree line as a ring of rolling crowns (plain numpy).

:func:`treeline_mesh` builds, round the camera's first position, a vertical band at
``world.backdrop.distance_m`` whose top is a sum of crown bumps (one a few degrees wide, heights
0.7 to 1.1 times ``height_m``, from ``numpy.random.Generator(PCG64(shot seed))``) over a slow
swell, standing from a metre below the ground. The render shades it two-sided and diffuse; the
haze (``world.haze_distance_m``) fades it into the sky. It is not a collider and not in the USD cache.
"""

from __future__ import annotations

import math

import numpy as np

#: Columns of the ring (one every 0.25 degrees) and crowns in it.
COLUMNS = 1440
CROWNS = 700


def treeline_profile(seed: int, height_m: float, columns: int = COLUMNS) -> np.ndarray:
    """Heights (columns,) of the tree line's top, metres above the ground, round the full circle."""
    rng = np.random.Generator(np.random.PCG64(int(seed) ^ 0x7EE5))
    theta = 2.0 * math.pi * np.arange(columns) / columns
    centres = rng.uniform(0.0, 2.0 * math.pi, CROWNS)
    widths = rng.uniform(0.012, 0.03, CROWNS)                  # radians: 2-5 m crowns at 160 m
    heights = height_m * rng.uniform(0.7, 1.1, CROWNS)
    d = np.angle(np.exp(1j * (theta[:, None] - centres[None, :])))
    bumps = heights * np.sqrt(np.clip(1.0 - (d / widths) ** 2, 0.0, None))   # round tops
    swell = 0.25 * height_m * (1.0 + np.sin(3.0 * theta + rng.uniform(0, 6.3)) * np.sin(7.0 * theta))
    return np.maximum(bumps.max(axis=1), swell + 0.45 * height_m)


def treeline_mesh(shot) -> tuple[np.ndarray, np.ndarray] | None:
    """World-space (vertices (2C, 3) float32, triangles (2C, 3) uint32) of the shot's tree line, or
    None without ``world.backdrop``."""
    from leafpipe.scene.camera import camera_pose

    b = shot.world.backdrop
    if b is None:
        return None
    centre, _ = camera_pose(shot.camera, shot.frames.start)
    top = treeline_profile(shot.seed, b.height_m)
    theta = 2.0 * math.pi * np.arange(len(top)) / len(top)
    x = centre[0] + b.distance_m * np.sin(theta)
    z = centre[2] + b.distance_m * np.cos(theta)
    y0 = float(shot.ground.height)
    verts = np.concatenate([np.stack([x, np.full_like(x, y0 - 1.0), z], 1), np.stack([x, y0 + top, z], 1)])
    n = len(top)
    i = np.arange(n)
    j = (i + 1) % n
    faces = np.concatenate([np.stack([i, j, i + n], 1), np.stack([j, j + n, i + n], 1)])
    return verts.astype(np.float32), faces.astype(np.uint32)
