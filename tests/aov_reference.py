"""The retired primary-ray AOV and Cryptomatte pass, kept as the tests' independent reference.

The frame loop takes every AOV from the integrator's own samples (``leafpipe.render.tracing.integrator``);
this pass traces its own pinhole rays, with its own loop over leaf layers and its own host-side
reductions, so the tests compare the two (coverage, depth) within Monte Carlo error. It reads the
scene of ``build_scene(..., leaf_instance=False)`` (it tests ``pi.shape``).

It was written because Mitsuba's ``aov`` integrator reports ray distance as depth and ignores ``mask`` opacity, so a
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
  exact: ``v + omega x (p - c)``); static shapes do not move,
  but every point is projected with the next frame's camera, so camera moves show.
* Cryptomatte samples: per sample the pixel, the float ID (0 = nothing) and weight 1, for leaves
  (``leaf.<leaf_id>``) and objects (``leaves``, ``ground``, ``<emitter>_trunk``, set names).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from leafpipe.render.outputs import cryptomatte as cm
from leafpipe.render.tracing.aovs import LEAF_OBJECT, AovResult, LeafIds
from leafpipe.scene.camera import CameraState


def _rows(v) -> np.ndarray:
    """A Dr.Jit k-vector of n entries (stored (k, n)) as a float64 numpy (n, k) array."""
    return np.ascontiguousarray(np.asarray(v, np.float64).T)


AOV_TILE_SAMPLES = 1 << 20   # samples traced per tile: bounds the pass's memory at any resolution


def aov_pass(scene, info, camera: CameraState, next_camera: CameraState, *, spp: int, seed: int,
             leaf_ids: LeafIds | None = None, vertex_displacement=None, max_layers: int = 8,
             ranks: int = cm.DEFAULT_RANKS) -> AovResult:
    """Trace the AOV pass of the scene as it is now (sensor and leaves already updated).

    The image is traced in tiles of whole pixels (about ``AOV_TILE_SAMPLES`` samples each), so the
    per-sample temporaries stay bounded at any resolution and spp; tile ``t`` draws its samples from
    ``(seed, t)``, so the result depends only on the arguments.

    Args:
        scene: the Mitsuba scene of :func:`leafpipe.render.tracing.mitsuba_scene.build_scene`.
        info: its ``SceneInfo``.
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
    names, float_ids = leaf_ids.manifest_of(seen)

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
    n_pix = pix1 - pix0
    idx, ray, d0 = _camera_rays(scene, info, pix0, n_pix, spp, seed)
    hits = _intersect_layers(scene, info, idx, ray, seed, max_layers)
    s = _Samples.from_trace(hits, d0, n_obj=len(info.objects))
    depth, motion = _depth_and_motion(s, info, camera, next_camera, disp, faces)
    out = _pixel_reductions(s, depth, _sample_albedo(s, info), motion, n_pix, spp, camera.far)
    out.update(_cryptomatte_ranks(s, info, leaf_ids, n_pix, spp, ranks))
    return out


def _camera_rays(scene, info, pix0: int, n_pix: int, spp: int, seed: int):
    """Jittered primary rays from the lens centre, ``spp`` per pixel (samples of a pixel contiguous).

    Returns:
        ``(idx, ray, d0)``: the sample index (UInt32), the rays and a copy of their directions.
    """
    import drjit as dr
    import mitsuba as mi

    w, h = info.width, info.height
    n = n_pix * spp
    idx = dr.arange(mi.UInt32, n)
    pix = idx // spp + pix0
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(dr.opaque(mi.UInt32, int(seed) & 0xFFFFFFFF), n)   # opaque: no recompiling per seed
    jitter = sampler.next_2d()
    del sampler
    pos = mi.Point2f((mi.Float(pix % w) + jitter.x) / w, (mi.Float(pix // w) + jitter.y) / h)
    sensor = scene.sensors()[0]
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    return idx, ray, mi.Vector3f(ray.d)


def _intersect_layers(scene, info, idx, ray, seed: int, max_layers: int) -> tuple:
    """Intersect, passing stochastically through the transparent parts of leaves: one symbolic loop
    over layers (a single kernel per tile), reading only what is used (uv, frame).

    A ray that hits a leaf continues past it when a uniform number (``sample_tea_float32`` of the
    sample index and ``seed * 131 + layer``) is at least the atlas opacity at the hit's uv, up to
    ``max_layers`` surfaces.

    Returns:
        Evaluated Dr.Jit arrays of the surface each sample stopped on: ``(hit, p, normal,
        prim_index, prim_uv, object, detail)``; object ``j`` is ``info.objects[j]``,
        ``len(info.objects)`` the leaf mesh, -1 nothing; detail is the atlas detail (1 off leaves).
    """
    import drjit as dr
    import mitsuba as mi

    n = dr.width(idx)
    body = _layer_step(scene, info, idx, seed, max_layers)
    state = (mi.UInt32(0), dr.full(mi.Bool, True, n), ray, dr.zeros(mi.Bool, n), dr.zeros(mi.Point3f, n),
             dr.zeros(mi.Vector3f, n), dr.zeros(mi.UInt32, n), dr.zeros(mi.Point2f, n),
             dr.full(mi.Int32, -1, n), dr.zeros(mi.Color3f, n))
    _, _, _, hit, p, nrm, prim, bary, obj, detail = dr.while_loop(
        state, lambda layer, active, *rest: active, body, label="leafpipe_aov_layers")
    dr.eval(hit, p, nrm, prim, bary, obj, detail)
    return hit, p, nrm, prim, bary, obj, detail


def _layer_step(scene, info, idx, seed: int, max_layers: int):
    """The body of :func:`_intersect_layers`' loop: one surface per active ray."""
    import drjit as dr
    import mitsuba as mi

    n = dr.width(idx)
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
        det = mi.Color3f(1.0)
        is_leaf = dr.zeros(mi.Bool, n)
        if leaf_ptr is not None:
            is_leaf = valid & (pi.shape == leaf_ptr)
            opacity = info.opacity_texture.eval_1(si, is_leaf)
            u = mi.sample_tea_float32(idx, seed_u + layer, 4)
            through = is_leaf & (u >= opacity)
            det = info.detail_texture.eval(si, is_leaf & ~through)     # grey or RGB detail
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

    return body


@dataclass
class _Samples:
    """Per-sample records of a tile as numpy (samples of a pixel contiguous)."""

    hit: np.ndarray          # (n,) bool: stopped on a surface
    p: np.ndarray            # (n, 3) hit point
    normal: np.ndarray       # (n, 3) shading normal facing the camera, 0 where empty
    prim: np.ndarray         # (n,) triangle index in its shape
    bary: np.ndarray         # (n, 2) barycentrics (prim_uv)
    obj: np.ndarray          # (n,) object index (see _intersect_layers)
    detail: np.ndarray       # (n, 3) atlas detail
    is_leaf: np.ndarray      # (n,) bool: stopped on a leaf
    leaf_index: np.ndarray   # (n,) leaf (quad) index, 0 off leaves

    @classmethod
    def from_trace(cls, hits: tuple, d0, n_obj: int) -> "_Samples":
        """From :func:`_intersect_layers`' arrays and the ray directions."""
        hit, p, nrm, prim, bary, obj, detail = hits
        hit_np = np.asarray(hit, bool)
        p_np = _rows(p)
        n_np = _rows(nrm)
        d_np = _rows(d0)
        prim_np = np.asarray(prim, np.int64)
        b_np = _rows(bary)
        obj_np = np.asarray(obj, np.int64)
        det_np = _rows(detail).astype(np.float64)
        is_leaf_np = hit_np & (obj_np == n_obj)
        leaf_index = np.where(is_leaf_np, prim_np // 2, 0)
        flip = np.einsum("ij,ij->i", n_np, d_np) > 0
        n_np = np.where(flip[:, None], -n_np, n_np)
        n_np[~hit_np] = 0.0
        return cls(hit_np, p_np, n_np, prim_np, b_np, obj_np, det_np, is_leaf_np, leaf_index)


def _sample_albedo(s: _Samples, info) -> np.ndarray:
    """(n, 3) albedo per sample: leaf tint x atlas detail, or the object's albedo; 0 where empty."""
    alb = np.zeros((s.hit.shape[0], 3))
    if info.n_leaves:
        alb[s.is_leaf] = info.leaf_tint[s.leaf_index[s.is_leaf]] * s.detail[s.is_leaf]
    for j, o in enumerate(info.objects):
        alb[s.hit & (s.obj == j)] = o.albedo
    return alb


def _depth_and_motion(s: _Samples, info, camera, next_camera, disp, faces) -> tuple[np.ndarray, np.ndarray]:
    """Per sample: depth along the view axis, and the motion (pixels, +Y up; 0 where empty) from the
    projections at this frame and, moved by the barycentric blend of ``disp``, the next."""
    depth = camera.camera_coords(s.p)[:, 2]
    p_next = s.p.copy()
    if disp is not None and info.n_leaves and s.is_leaf.any():
        f = faces[s.prim[s.is_leaf]]
        b1, b2 = s.bary[s.is_leaf, 0:1], s.bary[s.is_leaf, 1:2]
        p_next[s.is_leaf] += (1.0 - b1 - b2) * disp[f[:, 0]] + b1 * disp[f[:, 1]] + b2 * disp[f[:, 2]]
    mv = next_camera.project(p_next) - camera.project(s.p)
    mv[:, 1] = -mv[:, 1]          # +Y up (Nuke)
    mv[~s.hit] = 0.0
    return depth, mv


def _pixel_reductions(s: _Samples, depth, albedo, motion, n_pix: int, spp: int, far: float) -> dict:
    """Per-pixel alpha, closest depth (``far`` where empty), premultiplied normal and albedo, and the
    mean motion of the hit samples (samples of pixel k are rows k*spp .. k*spp+spp-1)."""
    hits = s.hit.reshape(n_pix, spp)
    count = hits.sum(axis=1)
    zs = np.where(hits, depth.reshape(n_pix, spp), np.inf).min(axis=1)
    return {"alpha": count / spp,
            "depth": np.where(count > 0, zs, far),
            "normal": s.normal.reshape(n_pix, spp, 3).sum(axis=1) / spp,
            "albedo": albedo.reshape(n_pix, spp, 3).sum(axis=1) / spp,
            "motion": motion.reshape(n_pix, spp, 2).sum(axis=1) / np.maximum(count, 1)[:, None]}


def _cryptomatte_ranks(s: _Samples, info, leaf_ids, n_pix: int, spp: int, ranks: int) -> dict:
    """Ranked Cryptomatte pairs of the tile (leaves by id, objects by name, weight 1 per sample), the
    leaf indices seen and the object names present."""
    n = s.hit.shape[0]
    pix_np = np.arange(n, dtype=np.int64) // spp
    ones = np.ones(n, np.float32)
    leaf_f = np.zeros(n, np.float32)
    seen = np.zeros(0, np.int64)
    if info.n_leaves and s.is_leaf.any():
        leaf_f[s.is_leaf] = leaf_ids.ids[s.leaf_index[s.is_leaf]]
        seen = np.unique(s.leaf_index[s.is_leaf]).astype(np.int64)
    obj_names = [o.name for o in info.objects] + [LEAF_OBJECT]
    _, obj_ids = cm.name_hashes(obj_names)
    obj_f = np.zeros(n, np.float32)
    obj_f[s.hit] = obj_ids[s.obj[s.hit]]
    present = sorted({obj_names[k] for k in np.unique(s.obj[s.hit])})
    return {"crypto_leaf": cm.encode_layers(pix_np, leaf_f, ones, n_pix, ranks),
            "crypto_object": cm.encode_layers(pix_np, obj_f, ones, n_pix, ranks),
            "seen": seen, "object_names": set(present)}
