"""The bridge from the simulation to the USD cache: shot facts (:func:`cache_meta`), set meshes,
per-leaf constants and per-frame samples of a :class:`leafpipe.sim.LeafSim`, camera samples and
the leaf textures, in the plain data classes of :mod:`leafpipe.usd.layers`."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from leafpipe import __version__, progress
from leafpipe.atomic import atomic_output
from leafpipe.scene.atlas import SPECIES

def cache_dir_of(loaded, out: str | None) -> Path:
    return Path(out) if out else Path(loaded.shot.outputs.usd.dir.replace("{shot}", loaded.shot.name))


def cache_meta(loaded, command_line: str):
    """Shot-level facts for the USD layers (shared by chunk writing and stitching): colours in linear
    Rec.709, the sun in lux and the dome in nits (:func:`leafpipe.scene.lighting.usd_light_rig`)."""
    from leafpipe.scene.camera import usd_exposure
    from leafpipe.scene.lighting import sun_direction, usd_light_rig
    from leafpipe.colour import linear_rec709
    from leafpipe.usd.layers import CacheMeta

    shot = loaded.shot
    mb = shot.render.motion_blur
    half = 0.5 * mb.shutter_deg / 360.0
    lt = shot.lighting
    rig = usd_light_rig(lt, str(loaded.resolve(lt.envmap)) if lt.type == "envmap" else None)
    meshes, colours = set_meshes_and_colours(loaded)
    return CacheMeta(
        shot_name=shot.name, fps=shot.frames.rate, frame_start=shot.frames.start, frame_end=shot.frames.end,
        leafpipe_version=__version__, config_hash=loaded.config_hash(), command_line=command_line,
        shutter_open=-half, shutter_close=half,
        sun_direction=tuple(sun_direction(lt.sun_elevation_deg, lt.sun_azimuth_deg)),
        sun_intensity=rig.sun_lux, sun_colour=rig.sun_colour, ground_size=float(shot.ground.size_m),
        ground_height=float(shot.ground.height), ground_mesh=ground_mesh(loaded), set_meshes=meshes,
        set_colours=colours,
        ground_colour=tuple(linear_rec709(shot.ground.colour)),
        dome_intensity=rig.dome_nits, dome_colour=rig.dome_colour, dome_texture=rig.dome_texture,
        leaf_textures={s: f"textures/{s}.png" for s in SPECIES}, leaf_looks=leaf_looks(loaded),
        camera_exposure=usd_exposure(shot.camera))


def leaf_looks(loaded) -> dict:
    """:attr:`CacheMeta.leaf_looks` of the shot's ``leaves.species[].textures`` (checked first:
    a missing or unreadable file is a located error). Translucency has no UsdPreviewSurface input."""
    from leafpipe.scene.leaftextures import check_shot_textures, has_alpha, texture_files
    from leafpipe.colour import linear_rec709

    check_shot_textures(loaded)
    out = {}
    for name, files in texture_files(loaded).items():
        cols = [linear_rec709(c) for sp in loaded.shot.leaves.species if sp.name == name for c in sp.colours]
        look: dict[str, object] = {role: str(path.resolve()) for role, path in files.items()
                                   if role in ("albedo", "opacity")}
        look["alpha"] = "albedo" in files and has_alpha(files["albedo"])
        look["tint"] = tuple(float(x) for x in np.mean(cols, axis=0))
        out[name] = look
    return out


def ground_mesh(loaded) -> tuple | None:
    """:attr:`CacheMeta.ground_mesh`: the shot's terrain (points, triangles, the render's smooth
    normals), or None for the flat plane."""
    from leafpipe.scene.terrain import shot_terrain, vertex_normals

    t = shot_terrain(loaded)
    return None if t is None else (t[0], t[1], vertex_normals(*t))


def set_meshes_and_colours(loaded) -> tuple[list, dict]:
    """:func:`set_meshes` and each piece's linear Rec.709 albedo by name (trunks: bark, standing on
    the terrain's lowest point as in the render)."""
    from leafpipe.colour import linear_rec709
    from leafpipe.scene.materials import BARK_SRGB
    from leafpipe.scene.setpieces import bark_meshes, set_mesh_arrays, trunks
    from leafpipe.scene.terrain import ground_floor

    shot = loaded.shot
    out, colours = [], {}
    for name, v, f in trunks(shot, ground_floor(shot, loaded.base_dir)):
        out.append((name, v, np.full(len(f), 3, np.int32), f.reshape(-1).astype(np.int32)))
        colours[name] = tuple(linear_rec709(BARK_SRGB))
    for i, s in enumerate(shot.set):
        v, f, colour = set_mesh_arrays(loaded, i)
        out.append((s.name, v, np.full(len(f), 3, np.int32), f.reshape(-1)))
        colours[s.name] = tuple(colour)
    for name, v, f, colour in bark_meshes(loaded):           # the from_mesh assets' non-card geometry
        out.append((name, v, np.full(len(f), 3, np.int32), f.reshape(-1).astype(np.int32)))
        colours[name] = tuple(colour)
    return out, colours


def instancer_static(sim):
    """The per-leaf constants of the cache: one prototype per species the shot's leaves use (in
    atlas order; a species no leaf has gets no prototype and no material), ``proto_index`` into
    them."""
    from leafpipe.usd.layers import InstancerStatic

    st = sim.static_numpy(order="id")     # the same leaf order as to_numpy(order="id")
    used, proto_index = np.unique(st["species"], return_inverse=True)
    return InstancerStatic(
        leaf_id=st["leaf_id"], proto_index=proto_index.astype(np.int32).reshape(-1),
        scales=np.c_[st["size"][:, 0], np.ones(len(st["size"]), np.float32), st["size"][:, 1]].astype(np.float32), tint=st["tint"],
        species=tuple(SPECIES[int(k)] for k in used) or tuple(SPECIES[:1]))


def write_textures(cache_dir: Path) -> None:
    """Leaf textures for the USD materials: RGBA PNGs (vein detail, opacity) from the render's atlas."""
    import mitsuba as mi

    from leafpipe.scene.atlas import SPECIES, leaf_albedo_variation, leaf_opacity

    for s in SPECIES:
        path = cache_dir / "textures" / f"{s}.png"
        if path.exists():
            continue
        rgba = np.concatenate([np.repeat(leaf_albedo_variation(s, 256)[..., None], 3, axis=2),
                               leaf_opacity(s, 256)[..., None]], axis=2)[::-1]  # row 0 = top in PNGs
        bmp = mi.Bitmap(np.ascontiguousarray(rgba, dtype=np.float32), mi.Bitmap.PixelFormat.RGBA)
        bmp = bmp.convert(mi.Bitmap.PixelFormat.RGBA, mi.Struct.Type.UInt8, srgb_gamma=True)
        stream = mi.MemoryStream()        # encoded in memory: Mitsuba's file stream may lose its last
        bmp.write(stream, mi.Bitmap.FileFormat.PNG)   # flush on a full disk without an error
        with atomic_output(path) as tmp:
            tmp.write_bytes(stream.raw_buffer())


def instancer_samples(sim, frames, stats):
    from leafpipe.usd.layers import InstancerSample

    for f in frames:
        progress.frame_started(f)
        t0 = time.perf_counter()
        host = sim.to_numpy(sim.state_at(f), order="id")
        stats.append(time.perf_counter() - t0)
        yield InstancerSample(frame=f, positions=host["positions"], orientations=host["orientations"],
                              velocities=host["velocities"], angular_velocities=host["angular_velocities"])
        progress.frame_done(f)              # the layer asks for the next frame once this one is written


def camera_samples(shot, frames, base_dir=None):
    """The render's camera at each frame; a ``camera.usd`` camera as read (apertures, offsets and
    lens as the file has them, so the cache's camera is the input's)."""
    from leafpipe.scene.camera import camera_state
    from leafpipe.usd.layers import CameraSample

    cam = shot.camera
    w, h = shot.render.resolution
    for f in frames:
        state = camera_state(shot, f, base_dir)
        if cam.usd is not None:
            from leafpipe.scene.usdcamera import usd_camera

            uc = usd_camera(shot, base_dir)
            s = uc.sample(uc.time_code(f, shot.frames.rate))
            yield CameraSample(frame=f, camera_to_world=s.camera_to_world, focal_length_mm=s.focal_length_mm,
                               horizontal_aperture_mm=s.horizontal_aperture_mm,
                               vertical_aperture_mm=s.vertical_aperture_mm, clipping=s.clipping,
                               focus_distance=s.focus_distance, f_stop=s.f_stop,
                               horizontal_offset_mm=s.horizontal_offset_mm, vertical_offset_mm=s.vertical_offset_mm)
            continue
        yield CameraSample(frame=f, camera_to_world=state.camera_to_world(), focal_length_mm=cam.focal_length_mm,
                           horizontal_aperture_mm=cam.sensor_width_mm, vertical_aperture_mm=cam.sensor_width_mm * h / w,
                           clipping=(cam.near_clip_m, cam.far_clip_m), focus_distance=cam.focus_distance_m,
                           f_stop=cam.f_stop)
