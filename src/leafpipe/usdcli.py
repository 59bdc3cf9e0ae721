"""``leafpipe cache``: USD caches of the simulated leaves for compositing (Houdini, Nuke, usdview).

Each invocation simulates the requested frames and writes one value-clip layer per contiguous run
of frames (``DIR/clips/<shot>.leaves.####.usdc``, named by its first frame), so farm chunks write in
parallel; ``leafpipe cache --stitch DIR`` composes them under the shot's root layer
``DIR/<shot>.usdc``. Without ``--frames`` the whole shot is written and stitched in one go, which
gives the same stage as any chunking. The cache directory also holds ``leafpipe_cache.json`` (the
shot and overrides that made it, so ``--stitch`` needs no other argument) and the leaf textures.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from . import __version__
from .atomic import atomic_output, remove_stale_temps
from .cli import _overrides, _shot_options, command_line, frames_of, init, load, register
from .errors import InputError, LeafpipeError
from .frames import chunks
from .render.atlas import SPECIES

SIDE_CAR = "leafpipe_cache.json"


def cache_dir_of(loaded, out: str | None) -> Path:
    return Path(out) if out else Path(loaded.shot.outputs.usd.dir.replace("{shot}", loaded.shot.name))


def cache_meta(loaded):
    """Shot-level facts for the USD layers (shared by chunk writing and stitching)."""
    from .render.scene import sun_direction
    from .usdcache import CacheMeta

    shot = loaded.shot
    mb = shot.render.motion_blur
    half = 0.5 * mb.shutter_deg / 360.0
    return CacheMeta(
        shot_name=shot.name, fps=shot.frames.rate, frame_start=shot.frames.start, frame_end=shot.frames.end,
        leafpipe_version=__version__, config_hash=loaded.config_hash(), command_line=command_line(),
        shutter_open=-half, shutter_close=half,
        sun_direction=tuple(sun_direction(shot.lighting.sun_elevation_deg, shot.lighting.sun_azimuth_deg)),
        sun_intensity=float(shot.lighting.sun_scale), ground_size=float(shot.ground.size_m),
        ground_height=float(shot.ground.height), set_meshes=set_meshes(loaded),
        leaf_textures={s: f"textures/{s}.png" for s in SPECIES})


def set_meshes(loaded) -> list:
    """Set geometry for USD: trunks under emitters and the shot's PLY/OBJ meshes, world space."""
    from .render.scene import _set_shape, trunks

    shot = loaded.shot
    out = [(name, v, np.full(len(f), 3, np.int32), f.reshape(-1).astype(np.int32)) for name, v, f in trunks(shot)]
    for i, s in enumerate(shot.set):
        shape, _ = _set_shape(loaded, i)
        v = np.asarray(shape.vertex_positions_buffer(), dtype=np.float32).reshape(-1, 3)
        f = np.asarray(shape.faces_buffer(), dtype=np.int32).reshape(-1, 3)
        out.append((s.name, v, np.full(len(f), 3, np.int32), f.reshape(-1)))
    return out


def instancer_static(sim):
    from .usdcache import InstancerStatic

    st = sim.static_numpy(order="id")     # the same leaf order as to_numpy(order="id")
    return InstancerStatic(
        leaf_id=st["leaf_id"], proto_index=st["species"],
        scales=np.c_[st["size"], np.ones(len(st["size"]), np.float32)].astype(np.float32), tint=st["tint"],
        species=SPECIES)


def write_textures(cache_dir: Path) -> None:
    """Leaf textures for the USD materials: RGBA PNGs (vein detail, opacity) from the render's atlas."""
    import mitsuba as mi

    from .render.atlas import SPECIES, leaf_albedo_variation, leaf_opacity

    for s in SPECIES:
        path = cache_dir / "textures" / f"{s}.png"
        if path.exists():
            continue
        rgba = np.concatenate([np.repeat(leaf_albedo_variation(s, 256)[..., None], 3, axis=2),
                               leaf_opacity(s, 256)[..., None]], axis=2)[::-1]  # row 0 = top in PNGs
        bmp = mi.Bitmap(np.ascontiguousarray(rgba, dtype=np.float32), mi.Bitmap.PixelFormat.RGBA)
        bmp = bmp.convert(mi.Bitmap.PixelFormat.RGBA, mi.Struct.Type.UInt8, srgb_gamma=True)
        with atomic_output(path) as tmp:
            bmp.write(str(tmp))


def _samples(sim, frames, stats):
    from .usdcache import InstancerSample

    for f in frames:
        t0 = time.perf_counter()
        host = sim.to_numpy(sim.state_at(f), order="id")
        stats.append(time.perf_counter() - t0)
        yield InstancerSample(frame=f, positions=host["positions"], orientations=host["orientations"],
                              velocities=host["velocities"], angular_velocities=host["angular_velocities"])


def _cameras(shot, frames):
    from .render.scene import camera_state
    from .usdcache import CameraSample

    cam = shot.camera
    w, h = shot.render.resolution
    for f in frames:
        state = camera_state(shot, f)
        yield CameraSample(frame=f, camera_to_world=state.camera_to_world(), focal_length_mm=cam.focal_length_mm,
                           horizontal_aperture_mm=cam.sensor_width_mm, vertical_aperture_mm=cam.sensor_width_mm * h / w,
                           clipping=(cam.near_clip_m, cam.far_clip_m), focus_distance=cam.focus_distance_m,
                           f_stop=cam.f_stop)


def _clip_is_current(path: Path, loaded, run: list[int]) -> bool:
    """A chunk layer made from the same shot (config hash) with exactly these frames."""
    if not path.exists():
        return False
    try:
        from pxr import Sdf

        layer = Sdf.Layer.OpenAsAnonymous(str(path)) or Sdf.Layer.FindOrOpen(str(path))
        data = dict(layer.customLayerData).get("leafpipe", {})
        return (data.get("configHash") == loaded.config_hash() and int(data.get("chunkStart", -1)) == run[0]
                and int(data.get("chunkEnd", -1)) == run[-1])
    except Exception:  # noqa: BLE001 - an unreadable layer is not current
        return False


def cmd_cache(args) -> int:
    if args.stitch:
        return cmd_stitch(args)
    if not args.shot:
        raise InputError("cache: give a shot file, or --stitch DIR")
    # 1. load and validate the shot, choose the backend
    loaded = load(args, "simulate")
    shot = loaded.shot
    frames = frames_of(args, shot)
    out = cache_dir_of(loaded, args.out)
    suffix = "." + (args.format or shot.outputs.usd.format)
    init(args, loaded)
    # 2. simulate and write one clip layer per contiguous run of frames
    from .sim import LeafSim
    from .usdcache import clip_path, stitch, write_clip_layer

    sim = LeafSim(shot, base_dir=loaded.base_dir)
    static = instancer_static(sim)
    meta = cache_meta(loaded)
    write_textures(out)
    side = {"shot": str(Path(args.shot).resolve()), "overrides": _overrides(args), "format": suffix[1:],
            "config_hash": loaded.config_hash(), "leafpipe_version": __version__}
    with atomic_output(out / SIDE_CAR) as tmp:
        tmp.write_text(json.dumps(side, indent=2) + "\n")
    for run in chunks(frames):
        path = clip_path(out, shot.name, run[0], suffix)
        if not args.force and _clip_is_current(path, loaded, run):
            print(json.dumps({"stage": "cache", "clip": str(path), "skipped": "complete"}))
            continue
        remove_stale_temps(path)  # left by a killed earlier run of this chunk
        sim_s: list[float] = []
        t0 = time.perf_counter()
        write_clip_layer(path, _samples(sim, run, sim_s), static, meta, _cameras(shot, run))
        total = time.perf_counter() - t0
        print(json.dumps({"stage": "cache", "clip": str(path), "frames": f"{run[0]}:{run[-1]}",
                          "simulate_s": round(sum(sim_s), 4), "write_s": round(total - sum(sim_s), 4),
                          "bytes": path.stat().st_size}))
    # 3. a whole-shot run stitches immediately
    if not args.frames:
        root = stitch(out, meta, static, root_format=suffix[1:])
        print(json.dumps({"stage": "stitch", "root": str(root)}))
    return 0


def cmd_stitch(args) -> int:
    from .config import load_shot

    out = Path(args.stitch)
    side_path = out / SIDE_CAR
    if not side_path.exists():
        raise InputError(f"{side_path}: not a leafpipe cache directory (no {SIDE_CAR}; run `leafpipe cache` first)")
    try:
        side = json.loads(side_path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{side_path}: unreadable ({e})") from None
    shot_path = args.shot or side["shot"]
    loaded = load_shot(shot_path, side.get("overrides", []), "features")
    if loaded.config_hash() != side.get("config_hash"):
        raise InputError(f"{side_path}: the shot {shot_path} changed since the clips were written "
                         "(config hash differs); rerun `leafpipe cache` for it")
    init(args, loaded)
    from .sim import LeafSim
    from .usdcache import stitch, validate

    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir)
    root = stitch(out, cache_meta(loaded), instancer_static(sim), root_format=side.get("format", "usdc"))
    problems = validate(root)
    if problems:
        raise LeafpipeError(f"{root}: USD validation failed: {problems[0]}")
    print(json.dumps({"stage": "stitch", "root": str(root), "validation_errors": 0}))
    return 0


@register
def add(sub) -> None:
    p = sub.add_parser("cache", help="write USD caches (per-chunk clip layers; --stitch composes them)",
                       allow_abbrev=False)
    _shot_options(p, frames=True)
    p.set_defaults(func=cmd_cache)
    p.add_argument("--out", metavar="DIR", help="cache directory (default: outputs.usd.dir)")
    p.add_argument("--format", choices=("usdc", "usda"), help="layer format (default: outputs.usd.format)")
    p.add_argument("--force", action="store_true", help="rewrite clip layers that are already complete")
    p.add_argument("--stitch", metavar="DIR", help="compose the clip layers in DIR under the shot's root layer")
    # the shot is optional with --stitch
    for action in p._actions:
        if action.dest == "shot":
            action.nargs = "?"
