"""The Mitsuba 3 scene of a shot, built once from a plain dict and updated per frame.

:func:`build_scene` assembles camera, sun and sky (or an environment map), ground, procedural
trunks, set meshes and the leaves -- *one* :class:`mitsuba.Mesh` of ``N`` quads (``4N`` vertices,
``2N`` triangles) whose ``vertex_positions`` are replaced every (sub-)frame through
``mi.traverse`` + ``update()`` (which rebuilds the BVH). Never one shape per leaf.

The leaf mesh sits in a ``shapegroup`` (key :data:`LEAF_GROUP`) referenced by one identity
``instance``: Mitsuba 3.9.1's ``Scene::parameters_changed`` rebuilds the whole Embree scene when
any shape is dirty, the top level at ``RTC_BUILD_QUALITY_HIGH`` (spatial splits), a shape group's
nested scene at Embree's default (binned SAH); for a million small quads the nested build is about
3x faster and tracing is as fast (``benchmarks/README.md``). A ray that hits a leaf then has
``pi.instance`` set and ``pi.shape`` null (the integrator tests the instance, and ``prim_index`` is
the leaf mesh's). ``build_scene(..., leaf_instance=False)`` keeps the plain top-level mesh. The
nested BVH is a little slower to trace (about 10 % at 1M leaves), so the frame loop instances the
leaves only where the rebuilds outweigh that (:func:`.bvh_costs.leaf_instance_pays`). The
instance's bounding box is the group's at build time (placeholder positions at the origin), so the
scene's box -- which only ``envmap``'s bounding sphere reads -- no longer follows the leaves: it
is the same for every frame and every chunking.

Leaves that stand still all shot can go in a second Mitsuba scene (:mod:`.held`); the leaf mesh
then holds only the others (``info.leaf_order``). The leaves' material and meshes: :mod:`.leaves`.

Conventions: world Y up, metres. Colours in the scene are linear Rec.709 (the ``*_rgb`` variants'
working space); the EXR writer converts to the output space. Mitsuba's ``sunsky`` is Z-up, so it
gets ``to_world = rotate(x, -90 deg)`` (checked: zenith radiance then lies at +Y and
``sun_direction`` is a world direction). Mitsuba's ``envmap`` is already Y-up (lat-long).

The image: x to the right, y down (row 0 at the top), as Mitsuba's film and EXR scanlines.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from leafpipe.colour import linear_rec709
from leafpipe.errors import first_line, located_error
from leafpipe.render.tracing.held import HeldLeaves, held_leaves
from leafpipe.render.tracing.leafmesh import gather_quads, quad_coordinates
from leafpipe.render.tracing.leaves import ATLAS_SIZE, LEAF_KEY, LeafMesh, leaf_mesh, leaf_statics
from leafpipe.render.tracing.textures import bark_bsdf, ground_bsdf, twosided
from leafpipe.scene.leaftextures import check_shot_textures, load_shot_textures
from leafpipe.scene.backdrop import treeline_mesh
from leafpipe.scene.camera import CameraState, camera_state, exposure_scale
from leafpipe.scene.usdcamera import check_usd_camera
from leafpipe.scene.lighting import sunsky_dict
from leafpipe.scene.materials import BARK_SRGB
from leafpipe.scene.setpieces import bark_meshes, set_mesh_arrays, trunks
from leafpipe.scene.terrain import ground_floor, shot_terrain, vertex_normals

LEAF_GROUP = "leaf_group"
LEAF_INSTANCE = "leaf_instance"


# ----------------------------------------------------------------------------- scene info
@dataclass
class SceneObject:
    """A non-leaf shape: its Cryptomatte name, the Mitsuba shape and its (constant) albedo."""

    name: str
    shape: object
    albedo: np.ndarray
    holdout: bool = False     # ``set[].holdout`` / ``ground.holdout`` (:func:`.integrator._trace`)


@dataclass
class SceneInfo:
    """What the frame loop and the AOV pass need to know about the built scene."""

    shot: object
    width: int
    height: int
    n_leaves: int
    leaf_mesh: object | None
    opacity_texture: object | None
    detail_texture: object | None
    leaf_species: np.ndarray            # (N,) int, index into atlas.SPECIES
    leaf_tint: np.ndarray               # (N, 3) linear Rec.709
    objects: list[SceneObject] = field(default_factory=list)
    leaf_faces: np.ndarray | None = None  # (2N, 3) int64 host copy of the leaf mesh's (constant) faces
    leaf_key: str = LEAF_KEY              # the mesh's key prefix in the scene's parameters
    leaf_instance: object | None = None   # the instance whose hits are leaf hits (None: plain mesh)
    leaf_order: np.ndarray | None = None  # (M,) the leaves of the mesh's quads when it holds a subset
    leaf_coords: object = None            # quad_coordinates(leaf_order), or None (the mesh holds all)
    held: "HeldLeaves | None" = None      # the leaves that stand still all shot, in a scene of their own
    base_dir: object = None               # the shot's folder (a camera.usd file is relative to it)

    @property
    def sensor_key(self) -> str:
        return "sensor"

    def camera(self, frame: float) -> CameraState:
        return camera_state(self.shot, frame, self.base_dir)

    def sensor_to_world(self, frame: float):
        import mitsuba as mi

        c = self.camera(frame)
        return mi.ScalarTransform4f().look_at(c.origin.tolist(), (c.origin + c.forward).tolist(), c.up.tolist())


# ----------------------------------------------------------------------------- helpers
def _mesh(name: str, vertices: np.ndarray, faces: np.ndarray, bsdf_dict: dict, smooth: bool = False,
          normals: np.ndarray | None = None):
    """A Mitsuba mesh of world-space triangles with the BSDF ``bsdf_dict``; ``smooth``: shaded with
    vertex normals computed from the triangles (as Mitsuba's PLY/OBJ loaders do for a file
    without normals), ``normals``: with these (V, 3) vertex normals, else flat."""
    import mitsuba as mi

    m = mi.Mesh(name, vertex_count=len(vertices), face_count=len(faces),
                has_vertex_normals=smooth or normals is not None)
    p = mi.traverse(m)
    p["vertex_positions"] = mi.Float(np.ascontiguousarray(vertices, np.float32).reshape(-1))
    p["faces"] = mi.UInt32(np.ascontiguousarray(faces, np.uint32).reshape(-1))
    if normals is not None:
        p["vertex_normals"] = mi.Float(np.ascontiguousarray(normals, np.float32).reshape(-1))
    p.update()
    if smooth and normals is None:
        m.recompute_vertex_normals()
    m.set_bsdf(mi.load_dict(bsdf_dict))
    return m


def _diffuse(rgb) -> dict:
    """Mitsuba's ``diffuse`` BSDF dict of a linear Rec.709 colour."""
    return {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(rgb)}}


def set_piece_shape(loaded, i: int):
    """``(Mitsuba mesh, albedo)`` of set piece ``i``: its world-space triangles
    (:func:`leafpipe.scene.setpieces.set_mesh_arrays`, the USD cache's too), smooth-shaded, diffuse
    on both sides (a face wound the wrong way still renders; ``validate`` warns of a closed mesh
    wound inwards).

    Raises:
        AssetError: the file is missing, unreadable or holds no faces (located message).
    """
    verts, faces, colour = set_mesh_arrays(loaded, i)
    name = f"set_{loaded.shot.set[i].name}"
    return _mesh(name, verts, faces, twosided(_diffuse(colour)), smooth=True), colour


# ----------------------------------------------------------------------------- build
def sensor_dict(shot, frame: float, spp: int, base_dir=None) -> dict:
    """The Mitsuba sensor (perspective, or thinlens when ``f_stop > 0``) of the shot at ``frame``.
    A ``camera.usd`` camera's rays are the integrator's own (:func:`.integrator.render_tile`): its
    sensor is a plain perspective one that holds the film."""
    import mitsuba as mi

    cam = shot.camera
    w, h = shot.render.resolution
    c = camera_state(shot, frame, base_dir)
    d = {"type": "perspective", "fov": c.fov_x_deg, "fov_axis": "x",
         "near_clip": c.near, "far_clip": c.far,
         "to_world": mi.ScalarTransform4f().look_at(c.origin.tolist(), (c.origin + c.forward).tolist(),
                                                     c.up.tolist()),
         "sampler": {"type": "independent", "sample_count": int(spp), "seed": 0},
         "film": {"type": "hdrfilm", "width": int(w), "height": int(h), "pixel_format": "rgb",
                  "rfilter": {"type": "box"}}}
    if cam.f_stop > 0 and cam.usd is None:
        d["type"] = "thinlens"
        d["aperture_radius"] = (cam.focal_length_mm / 1000.0) / (2.0 * cam.f_stop)
        d["focus_distance"] = cam.focus_distance_m
    return d


def emitter_dict(loaded) -> dict:
    """The light rig: ``sunsky`` rotated for Y up, or ``envmap`` (checked to be readable)."""
    import mitsuba as mi

    lt = loaded.shot.lighting
    if lt.type == "envmap":
        path = loaded.resolve(lt.envmap)
        if not path.is_file():
            raise located_error(loaded, ("lighting", "envmap"), f"environment map {str(path)!r} not found")
        d = {"type": "envmap", "filename": str(path), "scale": float(lt.envmap_scale)}
        try:
            mi.load_dict(d)
        except Exception as e:  # noqa: BLE001 - Mitsuba raises RuntimeError / ValueError
            raise located_error(loaded, ("lighting", "envmap"),
                                f"cannot read environment map {str(path)!r}: {first_line(e)}") from None
        return d
    return sunsky_dict(lt, lt.sun_scale, lt.sky_scale)


def check_assets(loaded_shot) -> None:
    """Raise the located :class:`AssetError` of the first missing or unreadable file the shot names
    (environment map, USD camera, set meshes, terrain, leaf textures), before any simulation or rendering work."""
    emitter_dict(loaded_shot)
    check_usd_camera(loaded_shot)
    for i in range(len(loaded_shot.shot.set)):
        set_mesh_arrays(loaded_shot, i)
    shot_terrain(loaded_shot)
    check_shot_textures(loaded_shot)                # read and checked; build_scene resamples them
    bark_meshes(loaded_shot)


def build_scene(loaded_shot, n_leaves: int, sim_static=None, leaf_instance: bool = True, held=None):
    """Build the shot's Mitsuba scene once.

    Args:
        loaded_shot: a :class:`leafpipe.config.LoadedShot`.
        n_leaves: number of leaf quads of the merged leaf mesh (0: no leaf mesh).
        sim_static: per-leaf statics of the simulation (object or dict with ``species`` -- (N,) atlas
            index or names -- and ``tint`` -- (N, 3) linear Rec.709); optional ``faces`` (6N) and
            ``vertex_texcoords`` (8N) replace the default quad layout (:mod:`.leafmesh`).
        leaf_instance: put the leaf mesh in a shape group referenced by an instance (module
            docstring: a faster BVH rebuild per update); False: a plain top-level mesh.
        held: (N,) bool, the leaves that stand still for the whole shot (:class:`HeldLeaves`; some,
            not all), or None; the main mesh then holds the others (``info.leaf_order``), both in
            the default quad layout, and the held positions are set once (:func:`.held.set_held_positions`).

    The scene names leafpipe's integrator (``"leafpipe"``): register it for the variant first
    (:func:`.integrator.register`; the frame loop does so when it prepares a job).

    Returns:
        ``(scene, params, info)``: the Mitsuba scene, its ``mi.traverse`` parameters and a
        :class:`SceneInfo`. Update ``params[info.leaf_key + '.vertex_positions']`` (12N floats) and
        ``params['sensor.to_world']`` per frame, then ``params.update()``.

    Raises:
        AssetError: a set mesh or the environment map is missing or unreadable (located message).
    """
    import mitsuba as mi

    shot = loaded_shot.shot
    w, h = shot.render.resolution
    n = int(n_leaves)

    # 1. Assets first, so a bad file fails before any heavy work.
    emitter = emitter_dict(loaded_shot)
    set_shapes = [set_piece_shape(loaded_shot, i) for i in range(len(shot.set))]
    terrain = shot_terrain(loaded_shot)
    floor = ground_floor(shot, loaded_shot.base_dir)
    leaf_textures = load_shot_textures(loaded_shot, ATLAS_SIZE)

    # 2. Integrator, sensor, light rig and the static geometry: ground, trunks, set.
    d: dict = {"type": "scene",
               "integrator": {"type": "leafpipe", "max_depth": int(shot.render.max_depth),
                              "rr_depth": int(shot.render.rr_depth), "clamp": float(shot.render.clamp)},
               "sensor": sensor_dict(shot, shot.frames.start, shot.render.spp, loaded_shot.base_dir),
               "sky": emitter}
    objects = _static_objects(shot, set_shapes, bark_meshes(loaded_shot), terrain, floor)
    for key, o in objects:
        d[key] = o.shape

    # 3. The leaves: one mesh of N quads.
    species, tint = leaf_statics(sim_static, n, shot)
    held = None if held is None else np.asarray(held, bool).reshape(n)
    if held is not None and (held.all() or not held.any()):
        raise ValueError("build_scene: held leaves need moving leaves beside them (some held, not all)")
    order = None if held is None else np.flatnonzero(~held)
    leaf = leaf_mesh(n, species, tint, sim_static, leaf_textures, order) if n > 0 else LeafMesh()
    if leaf.mesh is not None:
        d.update(_leaf_entries(leaf.mesh, leaf_instance))

    # 4. The scene, its parameters and what the frame loop and the integrator need to know.
    scene = mi.load_dict(d)
    if shot.lighting.type == "sunsky":
        ground = linear_rec709(shot.ground.colour)
        scene.integrator().horizon = horizon_radiance(scene, ground, floor)
    if shot.world.haze_distance_m > 0:
        scene.integrator().haze = (float(shot.world.haze_distance_m), haze_radiance(scene), float(floor))
    scene.integrator().exposure = exposure_scale(shot.camera)
    params = mi.traverse(scene)
    info = SceneInfo(shot=shot, width=int(w), height=int(h), n_leaves=n, leaf_mesh=leaf.mesh,
                     opacity_texture=leaf.opacity, detail_texture=leaf.detail, leaf_species=species,
                     leaf_tint=tint, objects=[o for _, o in objects], leaf_faces=leaf.faces, leaf_order=order,
                     leaf_coords=None if order is None else quad_coordinates(order), base_dir=loaded_shot.base_dir)
    if leaf.mesh is not None and leaf_instance:
        info.leaf_key = f"{LEAF_GROUP}.{LEAF_KEY}"
        info.leaf_instance = _instance_of(scene)
    if held is not None:
        info.held = held_leaves(np.flatnonzero(held), species, tint, sim_static, leaf.mesh.bsdf())
    return scene, params, info


def _leaf_entries(mesh, instanced: bool) -> dict:
    """The scene-dict entries of a leaf mesh: in a shape group with an identity instance, or plain."""
    if not instanced:
        return {LEAF_KEY: mesh}
    return {LEAF_GROUP: {"type": "shapegroup", LEAF_KEY: mesh},
            LEAF_INSTANCE: {"type": "instance", "shapegroup": {"type": "ref", "id": LEAF_GROUP}}}


def _instance_of(scene):
    return next(s for s in scene.shapes() if s.id() == LEAF_INSTANCE)


def horizon_radiance(scene, albedo, height: float, samples: int = 1 << 16):
    """The radiance of the unshadowed ground far away: ``albedo / pi * E``, ``E`` the irradiance of
    the scene's emitters on an upward-facing point (Monte Carlo, emitter sampling, fixed seed).

    The integrator gives it to rays that leave the scene below the horizon (``sunsky`` is black
    there), so the ground reaches the horizon whatever its size: no band between its edge (or the far
    clip) and the horizon. Returns ``(height, Color3f)``.
    """
    import drjit as dr
    import mitsuba as mi

    it = dr.zeros(mi.Interaction3f, samples)
    it.p = mi.Point3f(0.0, float(height) + 1e-3, 0.0)
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0x1EAF, samples)
    total = mi.Color3f(0.0)
    for emitter in scene.emitters():
        ds, w = emitter.sample_direction(it, sampler.next_2d())
        total += mi.Color3f(w) * dr.maximum(ds.d.y, 0.0)
    e = np.asarray(total, np.float64).mean(axis=1)
    return float(height), mi.Color3f(*(float(x) for x in np.asarray(albedo, np.float64) / np.pi * e))


def haze_radiance(scene, elevation_deg: float = 4.0, samples: int = 256):
    """The colour of the haze: the mean radiance of the scene's emitters (the sky) seen just above the
    horizon, over every azimuth (a fixed ring of directions). Returns a ``Color3f``."""
    import drjit as dr
    import mitsuba as mi

    az = 2.0 * np.pi * (np.arange(samples) + 0.5) / samples
    el = np.radians(elevation_deg)
    d = mi.Vector3f(*(np.stack([np.sin(az) * np.cos(el), np.full(samples, np.sin(el)), np.cos(az) * np.cos(el)])
                      .astype(np.float32)))
    si = dr.zeros(mi.SurfaceInteraction3f, samples)
    si.wi = -d
    total = mi.Color3f(0.0)
    for emitter in scene.emitters():
        total += mi.Color3f(emitter.eval(si))
    e = np.asarray(total, np.float64).mean(axis=1)
    return mi.Color3f(*(float(x) for x in e))


def _static_objects(shot, set_shapes, barks=(), terrain=None, floor=None) -> list[tuple[str, SceneObject]]:
    """(scene dict key, :class:`SceneObject`) of the ground, the procedural trunks, the set
    pieces (``set_shapes``: their loaded (shape, albedo)) and the from_mesh assets' bark
    (``barks``: :func:`~leafpipe.scene.setpieces.bark_meshes`), in that order. The ground is the
    ``terrain`` (:func:`~leafpipe.scene.terrain.terrain_mesh`, smooth normals) or the flat square;
    the trunks stand on ``floor`` (:func:`~leafpipe.scene.terrain.ground_floor`)."""
    import mitsuba as mi

    g = shot.ground
    ground_albedo = linear_rec709(g.colour)
    ground_bsdf_dict = ground_bsdf(ground_albedo) if g.texture == "lawn" else _diffuse(ground_albedo)
    if terrain is None:
        ground = mi.load_dict({"type": "rectangle", "bsdf": ground_bsdf_dict,
                               "to_world": mi.ScalarTransform4f().translate([0.0, g.height, 0.0])
                               @ mi.ScalarTransform4f().rotate([1, 0, 0], -90.0)
                               @ mi.ScalarTransform4f().scale([g.size_m / 2, g.size_m / 2, 1.0])})
    else:
        ground = _mesh("ground", *terrain, ground_bsdf_dict, normals=vertex_normals(*terrain))
    objects = [("ground", SceneObject("ground", ground, np.asarray(ground_albedo), bool(g.holdout)))]
    bark = linear_rec709(BARK_SRGB)
    for name, verts, faces in trunks(shot, floor):
        objects.append((name, SceneObject(name, _mesh(name, verts, faces, bark_bsdf(bark)), np.asarray(bark))))
    for s, (shape, albedo) in zip(shot.set, set_shapes, strict=True):
        objects.append((f"set_{s.name}", SceneObject(s.name, shape, np.asarray(albedo), bool(s.holdout))))
    backdrop = treeline_mesh(shot)
    if backdrop is not None:
        colour = linear_rec709(shot.world.backdrop.colour)
        shape = _mesh("backdrop", *backdrop, twosided(_diffuse(colour)))
        objects.append(("backdrop", SceneObject("backdrop", shape, np.asarray(colour))))
    for name, verts, faces, albedo in barks:
        objects.append((name, SceneObject(name, _mesh(name, verts, faces, bark_bsdf(albedo), smooth=True),
                                          np.asarray(albedo))))
    return objects


def set_camera(params, info: SceneInfo, frame: float) -> None:
    """Point the sensor at its pose at (fractional) ``frame`` (call ``params.update()`` after)."""
    params["sensor.to_world"] = info.sensor_to_world(frame)


def set_leaf_positions(params, info: SceneInfo, vertex_positions) -> None:
    """Replace the leaf mesh's vertex coordinates from the 12N of all leaves (flat Dr.Jit or numpy
    buffer; the mesh's own quads when it holds the moving leaves only)."""
    if info.n_leaves == 0:
        return
    params[f"{info.leaf_key}.vertex_positions"] = gather_quads(vertex_positions, info.leaf_coords)
