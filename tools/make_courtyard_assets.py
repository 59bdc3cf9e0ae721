"""Write the props of scenes/courtyard.yaml (scenes/assets/courtyard_*.obj) and its ground height map
(scenes/assets/courtyard_ground.png): `python tools/make_courtyard_assets.py`.

Every prop is a union of closed prisms: a convex polygon in the x-y plane (side view, y up)
extruded along z, outward-facing triangles. Units are metres; the shot places them.
"""

from pathlib import Path

import numpy as np
from PIL import Image

OUT = Path(__file__).resolve().parents[1] / "scenes" / "assets"


def prism(profile, z0, z1):
    """Vertices and triangles of a convex polygon ``profile`` ((x, y), counter-clockwise seen from
    +z) extruded from z0 to z1."""
    p = np.asarray(profile, np.float64)
    n = len(p)
    v = np.concatenate([np.c_[p, np.full(n, z1)], np.c_[p, np.full(n, z0)]])
    front = [(0, i, i + 1) for i in range(1, n - 1)]                  # +z cap, CCW from +z
    back = [(n, n + i + 1, n + i) for i in range(1, n - 1)]          # -z cap, reversed
    sides = [t for i in range(n) for t in ((i, n + i, n + (i + 1) % n), (i, n + (i + 1) % n, (i + 1) % n))]
    return v, np.array(front + back + sides)


def box(x0, x1, y0, y1, z0, z1):
    return prism([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], z0, z1)


def write_obj(path, parts, comment):
    lines, base = [f"# {comment}", "# written by tools/make_courtyard_assets.py"], 0
    for v, f in parts:              # each triangle its own three vertices: flat-shaded facets
        lines += [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in v[f.reshape(-1)]]
        lines += [f"f {base + 3 * i + 1} {base + 3 * i + 2} {base + 3 * i + 3}" for i in range(len(f))]
        base += 3 * len(f)
    path.write_text("\n".join(lines) + "\n")


def bench():
    """A 1.8 m park bench: a 5 cm seat slab 0.45 m up on four legs (x along the seat)."""
    legs = [box(x, x + 0.06, 0.0, 0.42, z, z + 0.06) for x in (-0.85, 0.79) for z in (-0.22, 0.16)]
    return [box(-0.9, 0.9, 0.42, 0.47, -0.25, 0.25), *legs]


def car():
    """A car-like prop 4 m long (x), 1.7 m wide (z): a body with a flat bonnet and boot at 0.95 m,
    a cabin with a 50 deg windscreen and rear window (leaves slide off) and a flat roof at 1.45 m."""
    body = box(-2.0, 2.0, 0.25, 0.95, -0.85, 0.85)
    rise = 0.5 / np.tan(np.radians(50.0))
    cabin = prism([(-1.0, 0.95), (0.9, 0.95), (0.9 - rise, 1.45), (-1.0 + rise, 1.45)], -0.8, 0.8)
    wheels = [box(x - 0.3, x + 0.3, 0.0, 0.25, z, z + 0.2) for x in (-1.3, 1.3) for z in (-0.85, 0.65)]
    return [body, cabin, *wheels]


def steps():
    """A flight of four steps, 0.15 m risers and 0.35 m treads, 2.4 m wide (z), rising towards -x,
    onto a 1.2 m landing at 0.6 m."""
    return [box(-0.35 * (k + 1) - (1.2 if k == 3 else 0.0), -0.35 * k, 0.0, 0.15 * (k + 1), -1.2, 1.2)
            for k in range(4)]


def shed():
    """A shed 2.4 m x 2 m with a pitched roof, 40 deg a side (leaves slide off it to the ground)."""
    h = 1.1 * np.tan(np.radians(40.0))
    return [box(-1.2, 1.2, 0.0, 2.0, -1.0, 1.0),
            prism([(-1.3, 2.0), (1.3, 2.0), (0.0, 2.0 + h * 1.3 / 1.1)], -1.1, 1.1)]


def heightmap(n=241, size_m=30.0):
    """16-bit PNG over a size_m square (row r at z = -size_m/2 + size_m r/(n-1), column c at x
    likewise, 12.5 cm apart): 1 (the props' level) everywhere but a sunken bed in front of the props
    at (x, z) = (0.5, 2.6): a 2.4 m x 1.2 m flat floor 0.4 m down (the shot's
    ground.heightmap.height_m, value 0) inside banks of 45 degrees, steeper than the shot's
    rest_slope_deg, so leaves that land on a bank slide down and gather on the floor."""
    t = np.linspace(-0.5 * size_m, 0.5 * size_m, n)
    z, x = np.meshgrid(t, t, indexing="ij")
    depth_m, floor = 0.4, (1.2, 0.6)                  # floor half sizes (x, z), metres
    # distance outside the floor rectangle; the bank rises 1 m per metre (45 degrees)
    out = np.hypot(np.maximum(np.abs(x - 0.5) - floor[0], 0.0), np.maximum(np.abs(z - 2.6) - floor[1], 0.0))
    h = np.clip(out / depth_m, 0.0, 1.0)
    return np.round(h * 65535).astype(np.uint16)


if __name__ == "__main__":
    write_obj(OUT / "courtyard_bench.obj", bench(), "courtyard bench")
    write_obj(OUT / "courtyard_car.obj", car(), "courtyard car-like prop")
    write_obj(OUT / "courtyard_steps.obj", steps(), "courtyard steps")
    write_obj(OUT / "courtyard_shed.obj", shed(), "courtyard shed with a 40 deg pitched roof")
    Image.fromarray(heightmap()).save(OUT / "courtyard_ground.png")
