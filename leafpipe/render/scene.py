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
leaves only where the rebuilds outweigh that (:func:`leaf_instance_pays`). The
instance's bounding box is the group's at build time (placeholder positions at the origin), so the
scene's box -- which only ``envmap``'s bounding sphere reads -- no longer follows the leaves: it
is the same for every frame and every chunking.

Leaves that stand still all shot (landed and settled before its first frame: a pre-roll's carpet)
can go in a second Mitsuba scene, :class:`HeldLeaves`, whose BVH is built once per job; the leaf
mesh then holds only the others (``info.leaf_order``) and the integrator traces both scenes. It
is used where the rebuilds it saves outweigh tracing a second scene (:func:`held_pays`).

Leaf material: ``mask(principledthin)``. The mask's opacity is the atlas silhouette as its own
1-channel ``bitmap`` (bilinear, ``raw``), since ``bitmap`` drops alpha. The base colour is the
product of the leaf's tint, stored as the face attribute ``face_tint`` (read by a ``mesh_attribute``
texture), and the atlas detail map (greyscale vein/mottle multiplier); Mitsuba has no texture
product, so :class:`_ProductTexture` (a small Python ``mi.Texture``, traced into the kernel like any
plugin) multiplies the two. ``diff_trans`` 0.45 makes backlit leaves glow; roughness 0.6. A
species with ``textures`` (:mod:`leafpipe.scene.leaftextures`) has its files resampled into its
atlas column: its albedo replaces the detail (the detail map is then RGB), its opacity the
silhouette, and a translucency map makes ``diff_trans`` a bitmap of the same atlas.

Conventions: world Y up, metres. Colours in the scene are linear Rec.709 (the ``*_rgb`` variants'
working space); the EXR writer converts to the output space. Mitsuba's ``sunsky`` is Z-up, so it
gets ``to_world = rotate(x, -90 deg)`` (checked: zenith radiance then lies at +Y and
``sun_direction`` is a world direction). Mitsuba's ``envmap`` is already Y-up (lat-long).

The image: x to the right, y down (row 0 at the top), as Mitsuba's film and EXR scanlines.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from leafpipe.scene.atlas import SPECIES, species_uv_rect
from leafpipe.scene.leaftextures import check_shot_textures, load_shot_textures, textured_atlas_images
from leafpipe.scene.camera import CameraState, camera_state, fov_x_deg
from leafpipe.scene.lighting import sunsky_dict
from leafpipe.scene.setpieces import BARK_SRGB
from leafpipe.scene.setpieces import diffuse_bsdf as _diffuse
from leafpipe.scene.setpieces import first_line as _first_line
from leafpipe.scene.setpieces import linear_rec709 as _linear
from leafpipe.scene.setpieces import located_error as _located
from leafpipe.scene.setpieces import mesh_shape
from leafpipe.scene.setpieces import set_shape as _set_shape
from leafpipe.scene.setpieces import bark_meshes, trunks
from leafpipe.scene.terrain import ground_floor, shot_terrain, vertex_normals

LEAF_KEY = "leaves"
LEAF_GROUP = "leaf_group"
LEAF_INSTANCE = "leaf_instance"
LEAF_ROUGHNESS = 0.6
LEAF_DIFF_TRANS = 0.45
ATLAS_SIZE = 256
_registered: set[str] = set()


# ----------------------------------------------------------------------------- scene info
@dataclass
class SceneObject:
    """A non-leaf shape: its Cryptomatte name, the Mitsuba shape and its (constant) albedo."""

    name: str
    shape: object
    albedo: np.ndarray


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

    @property
    def sensor_key(self) -> str:
        return "sensor"

    def camera(self, frame: float) -> CameraState:
        return camera_state(self.shot, frame)

    def sensor_to_world(self, frame: float):
        import mitsuba as mi

        c = self.camera(frame)
        return mi.ScalarTransform4f().look_at(c.origin.tolist(), (c.origin + c.forward).tolist(), c.up.tolist())


@dataclass
class HeldLeaves:
    """Leaves that stand still for the whole shot (landed and settled before its first frame), as a
    leaf mesh in a Mitsuba scene of their own whose BVH is built once (:func:`set_held_positions`):
    Mitsuba 3.9.1 rebuilds every geometry of a scene when one shape changes, so leaves that do not
    move are rebuilt with the others in one scene. The integrator traces both scenes and keeps the
    nearer hit (:mod:`leafpipe.render.integrator`)."""

    scene: object
    params: object
    mesh: object                          # a plain mesh (key LEAF_KEY)
    order: np.ndarray                     # (H,) the leaves of its quads (simulation order)


# ----------------------------------------------------------------------------- helpers
def _register_product() -> None:
    import mitsuba as mi

    if mi.variant() in _registered:
        return

    class _ProductTexture(mi.Texture):
        """``a * b`` of two nested textures (Mitsuba ships no texture product)."""

        def __init__(self, props):
            mi.Texture.__init__(self, props)
            self.a = props["a"]
            self.b = props["b"]

        def eval(self, si, active=True):
            return self.a.eval(si, active) * self.b.eval(si, active)

        def eval_1(self, si, active=True):
            return self.a.eval_1(si, active) * self.b.eval_1(si, active)

        def mean(self):
            return self.a.mean() * self.b.mean()

        def traverse(self, cb):
            pass

        def to_string(self):
            return "LeafpipeProduct[]"

    mi.register_texture("leafpipe_product", lambda props: _ProductTexture(props))
    _registered.add(mi.variant())


def _static_arrays(sim_static, n: int, shot) -> tuple[np.ndarray, np.ndarray]:
    """(species index (N,), tint (N, 3) linear Rec.709) from the simulation's per-leaf statics."""

    def get(name):
        if sim_static is None:
            return None
        if isinstance(sim_static, dict):
            return sim_static.get(name)
        return getattr(sim_static, name, None)

    species = get("species")
    if species is None:
        species = np.full(n, SPECIES.index(shot.leaves.species[0].name), np.int32)
    else:
        species = np.asarray(species)
        if species.dtype.kind in "US":
            species = np.array([SPECIES.index(str(s)) for s in species], np.int32)
        species = species.reshape(-1).astype(np.int32)
    tint = get("tint")
    if tint is None:
        tint = np.tile(_linear(shot.leaves.species[0].colours[0]), (n, 1))
    tint = np.asarray(tint, np.float32).reshape(-1, 3)
    if species.shape[0] != n or tint.shape[0] != n:
        raise ValueError(f"sim statics hold {species.shape[0]} species and {tint.shape[0]} tints "
                         f"for {n} leaves")
    return species, tint


def default_texcoords(species: np.ndarray) -> np.ndarray:
    """Quad texcoords (N*4*2,) for the vertex order (stem-left, stem-right, tip-right, tip-left):
    species s covers u in [s/3, (s+1)/3]; v is 0 at the stem and 1 at the tip."""

    rects = np.array([species_uv_rect(i) for i in range(len(SPECIES))], np.float32)
    s = np.asarray(species, np.int64)
    u0, u1 = rects[s, 0:1], rects[s, 1:2]
    z, o = np.zeros_like(u0), np.ones_like(u0)
    return np.concatenate([u0, z, u1, z, u1, o, u0, o], axis=1).astype(np.float32).reshape(-1)


def default_faces(n: int) -> np.ndarray:
    """Two triangles (0, 1, 2), (0, 2, 3) per quad: (N*6,) uint32."""
    base = 4 * np.arange(n, dtype=np.uint32)[:, None]
    return (base + np.array([0, 1, 2, 0, 2, 3], np.uint32)[None]).reshape(-1)


def _mesh(name: str, vertices: np.ndarray, faces: np.ndarray, bsdf_dict: dict):
    import mitsuba as mi

    m = mi.Mesh(name, vertex_count=len(vertices), face_count=len(faces), has_vertex_normals=False)
    p = mi.traverse(m)
    p["vertex_positions"] = mi.Float(np.ascontiguousarray(vertices, np.float32).reshape(-1))
    p["faces"] = mi.UInt32(np.ascontiguousarray(faces, np.uint32).reshape(-1))
    p.update()
    m.set_bsdf(mi.load_dict(bsdf_dict))
    return m


# ----------------------------------------------------------------------------- build
def sensor_dict(shot, frame: float, spp: int) -> dict:
    """The Mitsuba sensor (perspective, or thinlens when ``f_stop > 0``) of the shot at ``frame``."""
    import mitsuba as mi

    cam = shot.camera
    w, h = shot.render.resolution
    c = camera_state(shot, frame)
    d = {"type": "perspective", "fov": fov_x_deg(cam.focal_length_mm, cam.sensor_width_mm), "fov_axis": "x",
         "near_clip": cam.near_clip_m, "far_clip": cam.far_clip_m,
         "to_world": mi.ScalarTransform4f().look_at(c.origin.tolist(), (c.origin + c.forward).tolist(),
                                                     c.up.tolist()),
         "sampler": {"type": "independent", "sample_count": int(spp), "seed": 0},
         "film": {"type": "hdrfilm", "width": int(w), "height": int(h), "pixel_format": "rgb",
                  "rfilter": {"type": "box"}}}
    if cam.f_stop > 0:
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
            raise _located(loaded, ("lighting", "envmap"), f"environment map {str(path)!r} not found")
        d = {"type": "envmap", "filename": str(path), "scale": float(lt.envmap_scale)}
        try:
            mi.load_dict(d)
        except Exception as e:  # noqa: BLE001 - Mitsuba raises RuntimeError / ValueError
            raise _located(loaded, ("lighting", "envmap"),
                           f"cannot read environment map {str(path)!r}: {_first_line(e)}") from None
        return d
    return sunsky_dict(lt, lt.sun_scale, lt.sky_scale)


# Measured at 1M leaves, 480x270, 16 spp (benchmarks/README.md): one rebuild saves ~1.37 s per 1M
# leaves, tracing the instanced leaves costs ~0.13 us more per camera sample.
INSTANCE_BREAK_EVEN_SAMPLES_PER_LEAF_UPDATE = 10.5


def leaf_instance_pays(n_leaves: int, updates_per_frame: int, samples_per_frame: int) -> bool:
    """Whether a frame is faster with the leaves instanced (:func:`build_scene`'s ``leaf_instance``):
    the BVH rebuilds it saves (``n_leaves`` x ``updates_per_frame``) outweigh its slower tracing of
    ``samples_per_frame`` camera samples. Depends only on the shot's settings, so every chunk of a
    job makes the same choice (frames stay bit-identical across chunkings)."""
    return n_leaves * updates_per_frame * INSTANCE_BREAK_EVEN_SAMPLES_PER_LEAF_UPDATE > samples_per_frame


# The leaves' share of a frame, per leaf rebuilt and per camera sample (1M leaves, 2 cores,
# benchmarks/README.md): a plain mesh's rebuild, what instancing saves of it and costs in tracing,
# and what tracing the held leaves' second scene costs.
REBUILD_US_PER_LEAF = 2.5
INSTANCE_SAVES_US_PER_LEAF = 1.37
INSTANCE_TRACE_US_PER_SAMPLE = 0.13
HELD_TRACE_US_PER_SAMPLE = 0.15
HELD_MARGIN = 0.9                    # split only for a clear gain (the constants are rough)


def _leaf_bvh_us(n: int, updates: int, samples: int) -> float:
    """Microseconds a frame spends on the BVH of ``n`` moving leaves: rebuilt ``updates`` times as
    a plain mesh, or instanced (a faster rebuild, a slower trace), whichever is less."""
    plain = n * updates * REBUILD_US_PER_LEAF
    return min(plain, plain - n * updates * INSTANCE_SAVES_US_PER_LEAF + samples * INSTANCE_TRACE_US_PER_SAMPLE)


def held_pays(n_leaves: int, n_held: int, updates_per_frame: int, samples_per_frame: int) -> bool:
    """Whether a frame is faster with the ``n_held`` leaves that stand still in a scene of their own
    (:class:`HeldLeaves`): the rebuilds of the others only, plus a second scene traced by every
    camera sample, against the rebuilds of all, by :data:`HELD_MARGIN` at least. Depends only on
    the shot, so every chunk of a job makes the same choice (frames stay bit-identical across
    chunkings)."""
    split = _leaf_bvh_us(n_leaves - n_held, updates_per_frame, samples_per_frame) \
        + samples_per_frame * HELD_TRACE_US_PER_SAMPLE
    return n_held > 0 and split < HELD_MARGIN * _leaf_bvh_us(n_leaves, updates_per_frame, samples_per_frame)


def check_assets(loaded_shot) -> None:
    """Raise the located :class:`AssetError` of the first missing or unreadable file the shot names
    (environment map, set meshes, terrain, leaf textures), before any simulation or rendering work."""
    emitter_dict(loaded_shot)
    for i in range(len(loaded_shot.shot.set)):
        _set_shape(loaded_shot, i)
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
            ``vertex_texcoords`` (8N) replace the default quad layout (see :func:`default_texcoords`).
        leaf_instance: put the leaf mesh in a shape group referenced by an instance (module
            docstring: a faster BVH rebuild per update); False: a plain top-level mesh.
        held: (N,) bool, the leaves that stand still for the whole shot (:class:`HeldLeaves`; some,
            not all), or None; the main mesh then holds the others (``info.leaf_order``), both in
            the default quad layout, and the held positions are set once (:func:`set_held_positions`).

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
    set_shapes = [_set_shape(loaded_shot, i) for i in range(len(shot.set))]
    terrain = shot_terrain(loaded_shot)
    floor = ground_floor(shot, loaded_shot.base_dir)
    leaf_textures = load_shot_textures(loaded_shot, ATLAS_SIZE)

    # 2. Integrator, sensor, light rig and the static geometry: ground, trunks, set.
    d: dict = {"type": "scene",
               "integrator": {"type": "leafpipe", "max_depth": int(shot.render.max_depth),
                              "clamp": float(shot.render.clamp)},
               "sensor": sensor_dict(shot, shot.frames.start, shot.render.spp),
               "sky": emitter}
    objects = _static_objects(shot, set_shapes, bark_meshes(loaded_shot), terrain, floor)
    for key, o in objects:
        d[key] = o.shape

    # 3. The leaves: one mesh of N quads.
    species, tint = _static_arrays(sim_static, n, shot)
    held = None if held is None else np.asarray(held, bool).reshape(n)
    if held is not None and (held.all() or not held.any()):
        raise ValueError("build_scene: held leaves need moving leaves beside them (some held, not all)")
    order = None if held is None else np.flatnonzero(~held)
    leaf = _leaf_mesh(n, species, tint, sim_static, leaf_textures, order) if n > 0 else _LeafMesh()
    if leaf.mesh is not None:
        d.update(_leaf_entries(leaf.mesh, leaf_instance))

    # 4. The scene, its parameters and what the frame loop and the integrator need to know.
    from leafpipe.render.integrator import register

    register()
    scene = mi.load_dict(d)
    if shot.lighting.type == "sunsky":
        scene.integrator().horizon = horizon_radiance(scene, _linear(shot.ground.colour), floor)
    params = mi.traverse(scene)
    info = SceneInfo(shot=shot, width=int(w), height=int(h), n_leaves=n, leaf_mesh=leaf.mesh,
                     opacity_texture=leaf.opacity, detail_texture=leaf.detail, leaf_species=species,
                     leaf_tint=tint, objects=[o for _, o in objects], leaf_faces=leaf.faces, leaf_order=order,
                     leaf_coords=None if order is None else quad_coordinates(order))
    if leaf.mesh is not None and leaf_instance:
        info.leaf_key = f"{LEAF_GROUP}.{LEAF_KEY}"
        info.leaf_instance = _instance_of(scene)
    if held is not None:
        info.held = _held_leaves(np.flatnonzero(held), species, tint, sim_static, leaf.mesh.bsdf())
    return scene, params, info


def _leaf_entries(mesh, instanced: bool) -> dict:
    """The scene-dict entries of a leaf mesh: in a shape group with an identity instance, or plain."""
    if not instanced:
        return {LEAF_KEY: mesh}
    return {LEAF_GROUP: {"type": "shapegroup", LEAF_KEY: mesh},
            LEAF_INSTANCE: {"type": "instance", "shapegroup": {"type": "ref", "id": LEAF_GROUP}}}


def _instance_of(scene):
    return next(s for s in scene.shapes() if s.id() == LEAF_INSTANCE)


def _held_leaves(order: np.ndarray, species, tint, sim_static, bsdf) -> HeldLeaves:
    """The :class:`HeldLeaves` scene of the leaves ``order``: the main mesh's material, a plain mesh
    (its BVH is built once, so a shape group's faster rebuild buys nothing and it traces faster).
    The held leaves are a function of the shot, so a leaf is in the same scene in every chunk."""
    import mitsuba as mi

    mesh = _quad_mesh(order, tint, _texcoords(sim_static, species, order), bsdf)
    scene = mi.load_dict({"type": "scene", LEAF_KEY: mesh})
    return HeldLeaves(scene=scene, params=mi.traverse(scene), mesh=mesh, order=order)


def set_held_positions(info: SceneInfo, vertex_positions) -> None:
    """Put the held leaves (``info.held``) at their quads of ``vertex_positions`` (12N, simulation
    order; any time of the shot: they do not move) and build their BVH, once."""
    h = info.held
    if h is None:
        return
    h.params[f"{LEAF_KEY}.vertex_positions"] = gather_quads(vertex_positions, quad_coordinates(h.order))
    h.params.update()


def quad_coordinates(order: np.ndarray):
    """The indices (mi.UInt32, 12 per quad) of the coordinates of the quads ``order`` in a flat
    (12N,) vertex buffer (:func:`gather_quads`)."""
    import mitsuba as mi

    return mi.UInt32((12 * np.asarray(order, np.uint32)[:, None] + np.arange(12, dtype=np.uint32)[None]).reshape(-1))


def gather_quads(vertex_positions, coords):
    """The coordinates ``coords`` (:func:`quad_coordinates`; None: all of them) of a flat (12N,)
    numpy or Dr.Jit buffer, as an mi.Float."""
    import drjit as dr
    import mitsuba as mi

    v = vertex_positions if isinstance(vertex_positions, mi.Float) else \
        mi.Float(np.ascontiguousarray(vertex_positions, np.float32).reshape(-1))
    return v if coords is None else dr.gather(mi.Float, v, coords)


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


def _static_objects(shot, set_shapes, barks=(), terrain=None, floor=None) -> list[tuple[str, SceneObject]]:
    """(scene dict key, :class:`SceneObject`) of the ground, the procedural trunks, the set
    pieces (``set_shapes``: their loaded (shape, albedo)) and the from_mesh assets' bark
    (``barks``: :func:`~leafpipe.scene.setpieces.bark_meshes`), in that order. The ground is the
    ``terrain`` (:func:`~leafpipe.scene.terrain.terrain_mesh`, smooth normals) or the flat square;
    the trunks stand on ``floor`` (:func:`~leafpipe.scene.terrain.ground_floor`)."""
    import mitsuba as mi

    g = shot.ground
    ground_albedo = _linear(g.colour)
    if terrain is None:
        ground = mi.load_dict({"type": "rectangle", "bsdf": _diffuse(ground_albedo),
                               "to_world": mi.ScalarTransform4f().translate([0.0, g.height, 0.0])
                               @ mi.ScalarTransform4f().rotate([1, 0, 0], -90.0)
                               @ mi.ScalarTransform4f().scale([g.size_m / 2, g.size_m / 2, 1.0])})
    else:
        ground = mesh_shape("ground", *terrain, _diffuse(ground_albedo), vertex_normals(*terrain))
    objects = [("ground", SceneObject("ground", ground, np.asarray(ground_albedo)))]
    bark = _linear(BARK_SRGB)
    for name, verts, faces in trunks(shot, floor):
        objects.append((name, SceneObject(name, _mesh(name, verts, faces, _diffuse(bark)), np.asarray(bark))))
    for s, (shape, albedo) in zip(shot.set, set_shapes):
        objects.append((f"set_{s.name}", SceneObject(s.name, shape, np.asarray(albedo))))
    for name, verts, faces, albedo in barks:
        objects.append((name, SceneObject(name, _mesh(name, verts, faces, _diffuse(albedo)), np.asarray(albedo))))
    return objects


@dataclass
class _LeafMesh:
    """The leaf mesh and what the AOV pass reads of it (all None without leaves)."""

    mesh: object = None
    opacity: object = None                 # the atlas opacity texture (the mask's)
    detail: object = None                  # the atlas detail texture
    faces: np.ndarray | None = None        # (2N, 3) int64 host copy of the faces


def _leaf_mesh(n: int, species: np.ndarray, tint: np.ndarray, sim_static, textures=None,
               order: np.ndarray | None = None) -> _LeafMesh:
    """The merged leaf mesh of the ``n`` leaves, or of the subset ``order`` (default quad layout), with
    faces and texcoords from ``sim_static`` or the default layout, degenerate placeholder positions
    and ``face_tint``, and its material (module docstring); ``textures`` (species ->
    :class:`leafpipe.scene.leaftextures.SpeciesTextures`) fill their species' atlas columns."""
    import mitsuba as mi

    _register_product()
    images = textured_atlas_images(textures or {}, ATLAS_SIZE, LEAF_DIFF_TRANS)
    diff_trans = LEAF_DIFF_TRANS if "diff_trans" not in images else mi.load_dict(
        {"type": "bitmap", "bitmap": mi.Bitmap(images["diff_trans"]), "filter_type": "bilinear", "raw": True})
    opacity_tex = mi.load_dict({"type": "bitmap", "bitmap": mi.Bitmap(images["opacity"]),
                                "filter_type": "bilinear", "raw": True})
    detail_tex = mi.load_dict({"type": "bitmap", "bitmap": mi.Bitmap(images["detail"]),
                               "filter_type": "bilinear", "raw": True})
    bsdf = mi.load_dict({
        "type": "mask", "opacity": opacity_tex,
        "bsdf": {"type": "principledthin", "roughness": LEAF_ROUGHNESS, "diff_trans": diff_trans,
                 "base_color": {"type": "leafpipe_product",
                                "a": {"type": "mesh_attribute", "name": "face_tint"},
                                "b": detail_tex}}})
    faces = _get(sim_static, "faces")
    if order is None and faces is not None:
        faces = np.asarray(faces, np.uint32).reshape(-1)
    else:
        faces = default_faces(n if order is None else len(order))
    sel = np.arange(n) if order is None else order
    mesh = _quad_mesh(sel, tint, _texcoords(sim_static, species, sel), bsdf, faces)
    return _LeafMesh(mesh, opacity_tex, detail_tex, faces.astype(np.int64).reshape(-1, 3))


def _texcoords(sim_static, species: np.ndarray, order: np.ndarray) -> np.ndarray:
    """The (8 per quad) texcoords of the leaves ``order``: ``sim_static``'s or the default layout."""
    tex = _get(sim_static, "vertex_texcoords")
    if tex is None:
        return default_texcoords(species[order])
    return np.asarray(tex, np.float32).reshape(-1, 8)[order].reshape(-1)


def _quad_mesh(order: np.ndarray, tint: np.ndarray, texcoords: np.ndarray, bsdf, faces=None):
    """A leaf mesh of the quads of the leaves ``order`` (placeholder positions at the origin until
    the first frame), their tints as ``face_tint`` and the leaf material ``bsdf``."""
    import mitsuba as mi

    m = len(order)
    mesh = mi.Mesh(LEAF_KEY, vertex_count=4 * m, face_count=2 * m, has_vertex_normals=False,
                   has_vertex_texcoords=True)
    mp = mi.traverse(mesh)
    mp["faces"] = mi.UInt32(default_faces(m) if faces is None else faces)
    mp["vertex_texcoords"] = mi.Float(np.ascontiguousarray(texcoords, np.float32))
    mp["vertex_positions"] = mi.Float(np.zeros(12 * m, np.float32))
    mp.update()
    mesh.add_attribute("face_tint", 3, mi.Float(np.repeat(np.asarray(tint, np.float32)[order], 2, axis=0).reshape(-1)))
    mesh.set_bsdf(bsdf)
    return mesh


def _get(obj, name):
    if obj is None:
        return None
    if isinstance(obj, dict):
        return obj.get(name)
    return getattr(obj, name, None)


def set_camera(params, info: SceneInfo, frame: float) -> None:
    """Point the sensor at its pose at (fractional) ``frame`` (call ``params.update()`` after)."""
    params["sensor.to_world"] = info.sensor_to_world(frame)


def set_leaf_positions(params, info: SceneInfo, vertex_positions) -> None:
    """Replace the leaf mesh's vertex coordinates from the 12N of all leaves (flat Dr.Jit or numpy
    buffer; the mesh's own quads when it holds the moving leaves only)."""
    if info.n_leaves == 0:
        return
    params[f"{info.leaf_key}.vertex_positions"] = gather_quads(vertex_positions, info.leaf_coords)
