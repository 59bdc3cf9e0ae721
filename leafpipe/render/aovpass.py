"""Our own primary-ray AOV and Cryptomatte pass (Mitsuba's ``aov`` integrator does not fit).

Mitsuba's ``aov`` integrator reports ray distance as depth and ignores ``mask`` opacity, so a
leaf's quad would show as a square in every AOV. Here, per pixel, ``aov_spp`` jittered rays
(box filter, uniform weights) are traced from the sensor's lens centre (``sensor.sample_ray`` with
aperture sample (0.5, 0.5): pinhole rays, so AOVs are sharp even when the beauty has depth of
field). A ray that hits a leaf draws a uniform number against the atlas opacity at the hit's uv and
continues through the leaf when it is above (stochastic transparency, up to ``max_layers`` times),
so coverage and mattes follow the silhouette exactly as the beauty's ``mask`` BSDF does.

Outputs per pixel, in the conventions our compositors asked for:

* ``alpha``: coverage (fraction of samples that stopped on a surface).
* ``depth`` (EXR ``Z``): camera-space depth in metres, the distance along the camera's view axis
  (not the ray length), *closest* sample of the pixel (Arnold's closest filter: no depth halfway
  between a leaf and the ground at silhouettes). Empty pixels get the camera's far clip (default
  1000 m): finite, so it survives the writer's NaN/Inf clamping and reads as "far" in ZDefocus.
* ``normal`` (``N``): world-space shading normal facing the camera, averaged over all samples with
  empty samples counting 0 (premultiplied by alpha, like the beauty).
* ``albedo``: leaf tint x atlas detail, or the shape's albedo; premultiplied like ``normal``.
* ``motion``: forward screen-space motion in pixels per frame, +X right and **+Y up** (Nuke's
  convention), the mean over the pixel's *hit* samples (not premultiplied; 0 where empty). A point
  on a leaf moves by its barycentric blend of per-vertex displacements (rigid motion makes that
  exact: see :func:`rigid_vertex_displacement`, ``v + omega x (p - c)``); static shapes do not move,
  but every point is projected with the next frame's camera, so camera moves show.
* Cryptomatte samples: per sample the pixel, the float ID (0 = nothing) and weight 1, for leaves
  (``leaf.<leaf_id>``) and objects (``leaves``, ``ground``, ``<emitter>_trunk``, set names).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from leafpipe.render import cryptomatte as cm
from leafpipe.render.scene import CameraState, SceneInfo

LEAF_OBJECT = "leaves"


def _rows(v) -> np.ndarray:
    """A Dr.Jit k-vector of n entries (stored (k, n)) as a float64 numpy (n, k) array."""
    return np.ascontiguousarray(np.asarray(v, np.float64).T)


def leaf_name(leaf_id: int) -> str:
    """Cryptomatte name of a leaf."""
    return f"leaf.{int(leaf_id)}"


@dataclass
class AovResult:
    """Per-pixel AOVs (H, W[, C]) and ranked Cryptomatte pairs (H*W, ranks, 2)."""

    alpha: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    motion: np.ndarray
    crypto_leaf: np.ndarray
    crypto_object: np.ndarray
    leaf_names: list[str]          # the leaves seen in the frame, by leaf id
    object_names: list[str]
    leaf_float_ids: np.ndarray | None = None   # their Cryptomatte float IDs (same order), from LeafIds


def rigid_vertex_displacement(vertex_positions, centre, velocity, angular_velocity, dt: float) -> np.ndarray:
    """Per-vertex displacement over ``dt`` of rigidly moving quads: ``(v + omega x (p - c)) dt``.

    Args:
        vertex_positions: (N*4*3,) or (N, 4, 3) quad corners.
        centre, velocity, angular_velocity: (N, 3) leaf centre (m), velocity (m/s), angular
            velocity (rad/s, world frame).
        dt: seconds (one frame: ``1 / fps``).

    Returns:
        float32 (N*4*3,) displacement in metres.
    """
    p = np.asarray(vertex_positions, np.float64).reshape(-1, 4, 3)
    c = np.asarray(centre, np.float64).reshape(-1, 1, 3)
    v = np.asarray(velocity, np.float64).reshape(-1, 1, 3)
    w = np.asarray(angular_velocity, np.float64).reshape(-1, 1, 3)
    return ((v + np.cross(w, p - c)) * dt).astype(np.float32).reshape(-1)


class LeafIds:
    """Cryptomatte float IDs of the leaves (computed once per scene)."""

    def __init__(self, leaf_ids: np.ndarray):
        self.leaf_ids = np.asarray(leaf_ids, np.int64)
        _, self.ids = cm.name_hashes(leaf_name(i) for i in self.leaf_ids)


AOV_TILE_SAMPLES = 1 << 20   # samples traced per tile: bounds the pass's memory at any resolution


def aov_pass(scene, info: SceneInfo, camera: CameraState, next_camera: CameraState, *, spp: int, seed: int,
             leaf_ids: LeafIds | None = None, vertex_displacement=None, max_layers: int = 8,
             ranks: int = cm.DEFAULT_RANKS) -> AovResult:
    """Trace the AOV pass of the scene as it is now (sensor and leaves already updated).

    The image is traced in tiles of whole pixels (about ``AOV_TILE_SAMPLES`` samples each), so the
    per-sample temporaries stay bounded at any resolution and spp; tile ``t`` draws its samples from
    ``(seed, t)``, so the result depends only on the arguments.

    Args:
        scene: the Mitsuba scene of :func:`leafpipe.render.scene.build_scene`.
        info: its :class:`SceneInfo`.
        camera, next_camera: the camera at this frame and at the next one (for motion).
        spp: samples per pixel.
        seed: sampler seed (same seed, same result).
        leaf_ids: Cryptomatte IDs of the leaves (default: leaf ids 0..N-1).
        vertex_displacement: (12N,) per-vertex displacement of the leaves to the next frame, metres
            (None: leaves static).
        max_layers: how many leaves a ray may pass through.

    Returns:
        :class:`AovResult`.
    """
    w, h, spp = info.width, info.height, int(spp)
    n_pix = w * h
    if leaf_ids is None and info.n_leaves:
        leaf_ids = LeafIds(np.arange(info.n_leaves))
    disp = None if vertex_displacement is None else np.asarray(vertex_displacement, np.float64).reshape(-1, 3)
    faces = info.leaf_faces
    tile_pix = max(1, AOV_TILE_SAMPLES // spp)
    tiles = [_aov_tile(scene, info, camera, next_camera, p0, min(n_pix, p0 + tile_pix), spp,
                       (int(seed) * 1000003 + t) & 0xFFFFFFFF, leaf_ids, disp, faces, max_layers, ranks)
             for t, p0 in enumerate(range(0, n_pix, tile_pix))]

    def cat(k):
        return np.concatenate([tile[k] for tile in tiles], axis=0)

    # The leaves seen, in leaf-id order, with the float IDs hashed once per scene (LeafIds).
    seen = np.unique(cat("seen")) if tiles else np.zeros(0, np.int64)
    if seen.size:
        ids_of_seen = leaf_ids.leaf_ids[seen]
        order = np.argsort(ids_of_seen, kind="stable")
        seen, ids_of_seen = seen[order], ids_of_seen[order]
        names, float_ids = [leaf_name(i) for i in ids_of_seen], leaf_ids.ids[seen]
    else:
        names, float_ids = [], np.zeros(0, np.float32)

    return AovResult(alpha=cat("alpha").reshape(h, w).astype(np.float32),
                     depth=cat("depth").reshape(h, w).astype(np.float32),
                     normal=cat("normal").reshape(h, w, 3).astype(np.float32),
                     albedo=cat("albedo").reshape(h, w, 3).astype(np.float32),
                     motion=cat("motion").reshape(h, w, 2).astype(np.float32),
                     crypto_leaf=cat("crypto_leaf"), crypto_object=cat("crypto_object"),
                     leaf_names=names, leaf_float_ids=float_ids,
                     object_names=sorted(set().union(*(tile["object_names"] for tile in tiles))))


def _aov_tile(scene, info, camera, next_camera, pix0: int, pix1: int, spp: int, seed: int, leaf_ids,
              disp, faces, max_layers: int, ranks: int) -> dict:
    """The AOV pass of pixels ``pix0 .. pix1-1`` (row-major): per-pixel arrays and ranked mattes."""
    import drjit as dr
    import mitsuba as mi

    w, h = info.width, info.height
    n_pix = pix1 - pix0
    n = n_pix * spp

    # 1. Jittered camera rays from the lens centre.
    idx = dr.arange(mi.UInt32, n)
    pix = idx // spp + pix0
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(dr.opaque(mi.UInt32, int(seed) & 0xFFFFFFFF), n)   # opaque: no recompiling per seed
    jitter = sampler.next_2d()
    del sampler
    pos = mi.Point2f((mi.Float(pix % w) + jitter.x) / w, (mi.Float(pix // w) + jitter.y) / h)
    sensor = scene.sensors()[0]
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    d0 = mi.Vector3f(ray.d)

    # 2. Intersect, passing stochastically through the transparent parts of leaves: one symbolic
    #    loop over layers (a single kernel per tile), reading only what is used (uv, frame).
    leaf_ptr = mi.ShapePtr(info.leaf_mesh) if info.leaf_mesh is not None else None
    n_obj = len(info.objects)
    flags = mi.RayFlags.Minimal | mi.RayFlags.UV | mi.RayFlags.ShadingFrame
    seed_u = dr.opaque(mi.UInt32, (int(seed) * 131) & 0xFFFFFFFF)
    shapes = [mi.ShapePtr(o.shape) for o in info.objects]

    def body(layer, active, ray, hit, p, nrm, prim, bary, obj, detail):
        pi = scene.ray_intersect_preliminary(ray, active=active)
        si = pi.compute_surface_interaction(ray, flags, active)
        valid = active & si.is_valid()
        through = dr.zeros(mi.Bool, n)
        det = mi.Float(1.0)
        is_leaf = dr.zeros(mi.Bool, n)
        if leaf_ptr is not None:
            is_leaf = valid & (pi.shape == leaf_ptr)
            opacity = info.opacity_texture.eval_1(si, is_leaf)
            u = mi.sample_tea_float32(idx, seed_u + layer, 4)
            through = is_leaf & (u >= opacity)
            det = info.detail_texture.eval_1(si, is_leaf & ~through)
        stop = valid & ~through
        kind = mi.Int32(-1)
        for j, ptr in enumerate(shapes):
            kind = dr.select(pi.shape == ptr, j, kind)
        kind = dr.select(is_leaf, n_obj, kind)
        hit = hit | stop
        p = dr.select(stop, si.p, p)
        nrm = dr.select(stop, mi.Vector3f(si.sh_frame.n), nrm)
        prim = dr.select(stop, pi.prim_index, prim)
        bary = dr.select(stop, pi.prim_uv, bary)
        obj = dr.select(stop, kind, obj)
        detail = dr.select(stop, det, detail)
        # step off the leaf along the ray (spawn_ray's offset, with the geometric normal)
        off = si.n * dr.mulsign(mi.math.RayEpsilon * (1.0 + dr.max(dr.abs(si.p))), dr.dot(si.n, ray.d))
        ray = mi.Ray3f(dr.select(through, mi.Point3f(si.p + off), ray.o), ray.d)
        layer = layer + 1
        active = through & (layer < max_layers)
        return layer, active, ray, hit, p, nrm, prim, bary, obj, detail

    state = (mi.UInt32(0), dr.full(mi.Bool, True, n), ray, dr.zeros(mi.Bool, n), dr.zeros(mi.Point3f, n),
             dr.zeros(mi.Vector3f, n), dr.zeros(mi.UInt32, n), dr.zeros(mi.Point2f, n),
             dr.full(mi.Int32, -1, n), dr.zeros(mi.Float, n))
    _, _, _, hit, p, nrm, prim, bary, obj, detail = dr.while_loop(
        state, lambda layer, active, *rest: active, body, label="leafpipe_aov_layers")
    dr.eval(hit, p, nrm, prim, bary, obj, detail)

    # 3. To numpy: per-sample records, samples of a pixel contiguous.
    hit_np = np.asarray(hit, bool)
    p_np = _rows(p)
    n_np = _rows(nrm)
    d_np = _rows(d0)
    prim_np = np.asarray(prim, np.int64)
    b_np = _rows(bary)
    obj_np = np.asarray(obj, np.int64)
    det_np = np.asarray(detail, np.float64)
    is_leaf_np = hit_np & (obj_np == n_obj)
    leaf_index = np.where(is_leaf_np, prim_np // 2, 0)

    # Normals face the camera.
    flip = np.einsum("ij,ij->i", n_np, d_np) > 0
    n_np = np.where(flip[:, None], -n_np, n_np)
    n_np[~hit_np] = 0.0

    # Albedo: leaf tint x detail, or the object's albedo.
    alb = np.zeros((n, 3))
    if info.n_leaves:
        alb[is_leaf_np] = info.leaf_tint[leaf_index[is_leaf_np]] * det_np[is_leaf_np, None]
    for j, o in enumerate(info.objects):
        sel = hit_np & (obj_np == j)
        alb[sel] = o.albedo

    # Depth along the view axis; motion from the projections at this frame and the next.
    cam = camera.camera_coords(p_np)
    depth = cam[:, 2]
    p_next = p_np.copy()
    if disp is not None and info.n_leaves and is_leaf_np.any():
        f = faces[prim_np[is_leaf_np]]
        b1, b2 = b_np[is_leaf_np, 0:1], b_np[is_leaf_np, 1:2]
        p_next[is_leaf_np] += (1.0 - b1 - b2) * disp[f[:, 0]] + b1 * disp[f[:, 1]] + b2 * disp[f[:, 2]]
    xy0 = camera.project(p_np)
    xy1 = next_camera.project(p_next)
    mv = xy1 - xy0
    mv[:, 1] = -mv[:, 1]          # +Y up (Nuke)
    mv[~hit_np] = 0.0

    # 4. Per-pixel reductions (samples of pixel k are rows k*spp .. k*spp+spp-1).
    hits = hit_np.reshape(n_pix, spp)
    count = hits.sum(axis=1)
    alpha = count / spp
    zs = np.where(hits, depth.reshape(n_pix, spp), np.inf).min(axis=1)
    zs = np.where(count > 0, zs, camera.far)
    normal = n_np.reshape(n_pix, spp, 3).sum(axis=1) / spp
    albedo = alb.reshape(n_pix, spp, 3).sum(axis=1) / spp
    motion = mv.reshape(n_pix, spp, 2).sum(axis=1) / np.maximum(count, 1)[:, None]

    # 5. Cryptomatte: leaves by id, objects by name.
    pix_np = np.arange(n, dtype=np.int64) // spp
    ones = np.ones(n, np.float32)
    leaf_f = np.zeros(n, np.float32)
    seen = np.zeros(0, np.int64)
    if info.n_leaves and is_leaf_np.any():
        leaf_f[is_leaf_np] = leaf_ids.ids[leaf_index[is_leaf_np]]
        seen = np.unique(leaf_index[is_leaf_np]).astype(np.int64)
    obj_names = [o.name for o in info.objects] + [LEAF_OBJECT]
    _, obj_ids = cm.name_hashes(obj_names)
    obj_f = np.zeros(n, np.float32)
    obj_f[hit_np] = obj_ids[obj_np[hit_np]]
    present = sorted({obj_names[k] for k in np.unique(obj_np[hit_np])})
    crypto_leaf = cm.encode_layers(pix_np, leaf_f, ones, n_pix, ranks)
    crypto_object = cm.encode_layers(pix_np, obj_f, ones, n_pix, ranks)

    return {"alpha": alpha, "depth": zs, "normal": normal, "albedo": albedo, "motion": motion,
            "crypto_leaf": crypto_leaf, "crypto_object": crypto_object, "seen": seen,
            "object_names": set(present)}
