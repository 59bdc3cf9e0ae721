"""Shared helpers of the image tests (test_render_*.py): tiny shots written as YAML, leaf sources
with known geometry, an independent Cryptomatte decoder, closed-form projection, and small asset
files (OBJ, PLY, constant EXR environment map).

Everything here is a reference built without leafpipe's renderer: the pinhole projection is
written out from the config's focal length and film back, the Cryptomatte IDs come from ``mmh3``
with the specification's exponent rule, and the assets are written by hand or through OpenEXR.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from leafpipe.render.frame import LeafSource, render_frames

FOCAL_MM, SENSOR_MM = 35.0, 36.0


def write_shot(path: Path, *, res=(64, 36), spp=4, aov_spp=4, max_depth=3, shutter="{shutter_deg: 0}",
               camera=None, ground="{height: -50.0, size_m: 1.0}", lighting=None, set_=None,
               colour_space="rec709", compression="zip", fps="24", species="maple", emitters=None,
               extra="") -> Path:
    """A tiny shot: camera 5 m in front of the origin plane looking down -Z (image right = +X,
    up = +Y), sky only (the ground far below and tiny) unless told otherwise; ``colour_space``
    None leaves the shot's default (ACEScg)."""
    camera = camera or "{position: [0.0, 1.0, 5.0], target: [0.0, 1.0, 0.0], focal_length_mm: 35.0}"
    lighting = lighting or "{type: sunsky, sun_elevation_deg: 40.0, sun_azimuth_deg: 20.0}"
    emitters = emitters or "[{name: tree, center: [0.0, 3.0, -2.0], radii: [1.0, 1.0, 1.0], trunk: false}]"
    text = f"""version: 1
name: t
seed: 7
frames: {{start: 1, end: 3, fps: {fps}}}
leaves: {{count: 1, species: [{{name: {species}}}]}}
emitters: {emitters}
ground: {ground}
camera: {camera}
lighting: {lighting}
render: {{resolution: [{res[0]}, {res[1]}], spp: {spp}, aov_spp: {aov_spp}, max_depth: {max_depth}, motion_blur: {shutter}}}
outputs: {{exr: {{{'' if colour_space is None else f'colour_space: {colour_space}, '}compression: {compression}}}}}
{('set: ' + set_) if set_ else ''}
{extra}
"""
    path.write_text(text)
    return path


def load(path, overrides=()):
    from leafpipe.config import load_shot

    return load_shot(path, list(overrides))


class Quads(LeafSource):
    """Leaves given as (N, 4, 3) corners (stem-left, stem-right, tip-right, tip-left), each moving by
    a constant world displacement per frame (positions at frame 1 are the corners)."""

    def __init__(self, corners, species=0, tint=(0.5, 0.3, 0.1), displacement=(0.0, 0.0, 0.0)):
        self.corners = np.asarray(corners, np.float64).reshape(-1, 4, 3)
        self.n_leaves = len(self.corners)
        self.d = np.asarray(displacement, np.float64)
        tint = np.asarray(tint, np.float64)
        self.static = {"species": np.full(self.n_leaves, species),
                       "tint": np.tile(tint, (self.n_leaves, 1)) if tint.ndim == 1 else tint}

    def state(self, frame, offset):
        return float(frame + offset)

    def vertex_positions(self, t):
        return (self.corners + self.d * (t - 1.0)).astype(np.float32).reshape(-1)

    def displacement(self, state, frame, positions):
        return np.tile(self.d, 4 * self.n_leaves).astype(np.float32)


def facing_quad(cx, cy, half, z=0.0):
    """A square leaf in the plane z, facing +Z: u along +X, v (stem to tip) along +Y."""
    return [[cx - half, cy - half, z], [cx + half, cy - half, z], [cx + half, cy + half, z],
            [cx - half, cy + half, z]]


def render_one(loaded, tmp_path, source, frame=1, name="out"):
    """Render one frame through :func:`render_frames` and read it back with OpenEXR."""
    from leafpipe.render.outputs.exr import read_exr

    out = str(Path(tmp_path) / name / "t.####.exr")
    render_frames(loaded, [frame], out, leaf_source=source, log_json=False, progress=False, command_line="test")
    return read_exr(out.replace("####", f"{frame:04d}"))


def focal_px(width, focal_mm=FOCAL_MM, sensor_mm=SENSOR_MM) -> float:
    """Focal length in pixels of the pinhole (film back ``sensor_mm`` across ``width`` pixels)."""
    return width * focal_mm / sensor_mm


def project(points, width, height, eye=(0.0, 1.0, 5.0)) -> np.ndarray:
    """Pixel coordinates (x right, y down, (0, 0) the top-left corner) of world points seen by the
    default camera of :func:`write_shot` (at ``eye``, looking down -Z, up +Y)."""
    p = np.asarray(points, np.float64) - np.asarray(eye, np.float64)
    f = focal_px(width)
    depth = -p[..., 2]
    return np.stack([0.5 * width + f * p[..., 0] / depth, 0.5 * height - f * p[..., 1] / depth], -1)


def rgb(ch, prefix="", names="RGB") -> np.ndarray:
    """(H, W, 3) float64 of channels ``<prefix>R, G, B`` (or the given component ``names``)."""
    return np.stack([ch[f"{prefix}{c}"].astype(np.float64) for c in names], -1)


# ----------------------------------------------------------------------------- Cryptomatte
def crypto_id(name: str) -> np.uint32:
    """The Cryptomatte float ID's bits of ``name`` (specification: MurmurHash3_32, seed 0; an exponent
    of 0 or 255 gets bit 23 flipped so the float is normal)."""
    import mmh3

    h = mmh3.hash(name, 0, signed=False)
    if (h >> 23) & 0xFF in (0, 255):
        h ^= 1 << 23
    return np.uint32(h)


def crypto_matte(ch, name: str, typename: str) -> np.ndarray:
    """Coverage of ``name`` summed over every rank of the ``typename`` layer (a plain decoder)."""
    target = crypto_id(name)
    out = np.zeros(ch[f"{typename}00.R"].shape, np.float64)
    level = 0
    while f"{typename}{level:02d}.R" in ch:
        for idc, covc in (("R", "G"), ("B", "A")):
            ids = np.asarray(ch[f"{typename}{level:02d}.{idc}"], np.float32).view(np.uint32)
            out += np.where(ids == target, ch[f"{typename}{level:02d}.{covc}"].astype(np.float64), 0.0)
        level += 1
    return out


def manifest(header, typename: str) -> dict:
    """The ``typename`` layer's manifest (name -> hex ID) from the header, found by its ``name``."""
    import json

    for k, v in header.items():
        if k.startswith("cryptomatte/") and k.endswith("/name") and v == typename:
            return json.loads(header[k[:-len("name")] + "manifest"])
    raise KeyError(f"no Cryptomatte layer {typename!r} in the header")


# ----------------------------------------------------------------------------- assets
def write_obj_quad(path: Path, corners) -> Path:
    """A one-quad OBJ (two triangles, counter-clockwise seen from the side it faces)."""
    lines = [f"v {x} {y} {z}" for x, y, z in corners] + ["f 1 2 3", "f 1 3 4"]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_ply_quad(path: Path, corners) -> Path:
    """A one-quad ASCII PLY (two triangles)."""
    head = ["ply", "format ascii 1.0", "element vertex 4", "property float x", "property float y",
            "property float z", "element face 2", "property list uchar int vertex_indices", "end_header"]
    body = [f"{x} {y} {z}" for x, y, z in corners] + ["3 0 1 2", "3 0 2 3"]
    path.write_text("\n".join(head + body) + "\n")
    return path


def write_constant_envmap(path: Path, radiance, size=(16, 8)) -> Path:
    """A lat-long EXR environment map of one constant linear RGB radiance (FLOAT channels)."""
    import OpenEXR

    w, h = size
    chans = {c: np.full((h, w), float(v), np.float32) for c, v in zip("RGB", radiance, strict=True)}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, chans).write(str(path))
    return path


def srgb_decode(c) -> np.ndarray:
    """IEC 61966-2-1 sRGB decoding (display value -> linear), written out."""
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def disc_edge_spread(x, diameter) -> np.ndarray:
    """Fraction of a uniform disc of ``diameter`` lying left of the line at signed distance ``x``
    from its centre (the edge spread function of a thin lens's circle of confusion)."""
    r = 0.5 * diameter
    t = np.clip(np.asarray(x, np.float64) / r, -1.0, 1.0)
    return 0.5 + (t * np.sqrt(1.0 - t * t) + np.arcsin(t)) / math.pi
