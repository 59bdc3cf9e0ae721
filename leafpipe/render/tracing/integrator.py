"""leafpipe's own path tracer: the beauty and every AOV from the same camera rays, in one pass.

:class:`LeafpipeIntegrator` is a Python ``mi.SamplingIntegrator`` (registered as ``"leafpipe"``)
whose ``sample`` is one symbolic Dr.Jit loop, written the way Mitsuba's own Python integrators
(``prb.py``) are. The light transport is Mitsuba's ``path``: unidirectional path tracing with
next-event estimation, MIS between emitter and BSDF sampling and Russian roulette from
``rr_depth``; a null (``mask`` pass-through) interaction counts as a bounce, as in ``path``, so the
two estimate the same image.

On top of ``path``:

* **AOVs of the sample's first surface.** The first vertex whose BSDF sample is not a null
  pass-through (a leaf's mask decides it with the atlas opacity) is the surface the camera sees
  through that sample; its camera depth, shading normal (facing the camera), albedo (leaf tint x
  atlas detail, or the object's colour), screen motion and Cryptomatte IDs are the sample's AOVs. The
  beauty's own random decision stops the AOV ray, so the AOVs match the beauty sample for sample. A
  lane whose beauty path ended (depth cap) while its AOV ray is still passing through leaves goes
  on for the AOVs only.
* **The horizon.** With ``horizon = (height, radiance)`` set (the scene does it for ``sunsky``,
  which is black below the horizon), a ray that leaves the scene downwards from above the ground
  height sees the far, unshadowed ground (:func:`.mitsuba_scene.horizon_radiance`) instead of
  black: the ground reaches the horizon at any ground size and far clip.
* **Air and exposure.** With ``haze = (distance, radiance, floor height)`` set (``world.haze_distance_m``), the
  radiance of a sample's first surface fades with its distance ``d`` along the camera ray into the
  sky's horizon radiance, ``exp(-d / distance)`` of it kept (aerial perspective; the ground past its
  edge is all haze, the sky none); then the whole sample is scaled by ``exposure`` (the camera's
  EV100). AOVs are neither.
* **Firefly control.** ``clamp > 0`` scales the indirect part of a sample's radiance (everything
  after its first real scattering: what the emitter samples and BSDF samples of the later vertices
  bring) down to a maximum channel value of ``clamp``, like Arnold's
  ``indirect_sample_clamp``; the emitter sample of the first surface (direct sun and sky) and
  emission seen directly are never clamped. The canopy's fireflies are the sun found by BSDF
  sampling through the transparent part of a leaf (``path`` gives that path MIS weight 1, since the
  mask's pass-through is a delta lobe, and its shadow rays stop at any leaf): the clamp caps them.

:func:`render_tile` traces whole-pixel tiles of a sensor with this integrator and returns the
per-sample records (samples of a pixel consecutive) for a fixed-order per-pixel reduction
(:mod:`.accumulate`): no film and no atomics, so a frame is bit-identical across reruns.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import drjit as dr
import numpy as np

from leafpipe.render.outputs import cryptomatte as cm
from leafpipe.render.tracing.aovs import LEAF_OBJECT
from leafpipe.render.tracing.leafmesh import gather_quads

TILE_SAMPLES = 1 << 20      # samples traced per kernel launch: bounds memory at any resolution
_registered: set[str] = set()


@dataclass
class FrameContext:
    """What the AOVs of one (sub-)frame need, as Dr.Jit values (see :func:`frame_context`)."""

    objects: list                   # [(ShapePtr, albedo Color3f, float id Float)] of the static shapes
    leaf_ptr: object = None         # ShapePtr of the leaf mesh, or of its instance (``leaf_instanced``)
    leaf_instanced: bool = False    # leaf hits are ``pi.instance == leaf_ptr`` (else ``pi.shape``)
    leaf_mesh: object = None
    leaf_tint: object = None        # mi.Vector3f of N leaf tints
    leaf_ids: object = None         # mi.Float of N Cryptomatte float IDs
    leaf_object_id: object = None   # mi.Float, the "leaves" object ID
    detail: object = None           # atlas detail texture (1 channel, or RGB with leaf textures)
    displacement: object = None     # mi.Float (12M,) per-vertex displacement of the leaf mesh over one frame, or None
    leaf_order: object = None       # mi.UInt32: the leaf of each of the mesh's quads (None: quad i is leaf i)
    leaf_coords: object = None      # mi.UInt32: their 12 coordinates in a (12N,) buffer, or None (SceneInfo's)
    held_ptr: object = None         # ShapePtr of the held leaves' mesh (plain) in ``held_scene``
    held_order: object = None       # mi.UInt32: the leaf of each held quad
    camera: tuple = ()              # (origin, right, up, forward) mi.Vector3f + focal px, w, h, offset x, y (Float)
    next_camera: tuple = ()
    own_rays: bool = False          # camera rays from ``camera`` and ``lens`` (a camera.usd camera), not the sensor
    lens: tuple = ()                # (aperture radius, focus distance, near, far) Float, with ``own_rays``
    holdouts: list = field(default_factory=list)   # ShapePtrs of the holdout shapes (set/ground ``holdout``)
    hide_background: bool = False   # ``lighting.background: hidden``: camera rays that leave see black
    hide_horizon: bool = False      # the far ground is held out too (``ground.holdout``), or hidden


def _opaque_vec(v):
    import drjit as dr
    import mitsuba as mi

    return mi.Vector3f(*(dr.opaque(mi.Float, float(x)) for x in np.asarray(v, np.float64)))


def camera_values(cam) -> tuple:
    """A :class:`leafpipe.scene.camera.CameraState` as opaque Dr.Jit values (no recompilation when
    the camera moves): ``(origin, right, up, forward, focal_px, width, height, offset_x_px, offset_y_px)``."""
    import drjit as dr
    import mitsuba as mi

    return (_opaque_vec(cam.origin), _opaque_vec(cam.right), _opaque_vec(cam.up), _opaque_vec(cam.forward),
            dr.opaque(mi.Float, float(cam.focal_px)), dr.opaque(mi.Float, float(cam.width)),
            dr.opaque(mi.Float, float(cam.height)), dr.opaque(mi.Float, float(cam.offset_x_px)),
            dr.opaque(mi.Float, float(cam.offset_y_px)))


def lens_values(cam) -> tuple:
    """The thin lens of a :class:`leafpipe.scene.camera.CameraState` as opaque Dr.Jit values:
    ``(aperture radius, focus distance, near, far)``."""
    import drjit as dr
    import mitsuba as mi

    return tuple(dr.opaque(mi.Float, float(x)) for x in (cam.aperture_radius_m, max(cam.focus_distance, 1e-6),
                                                         cam.near, cam.far))


def _project(cam: tuple, p):
    """Continuous pixel coordinates (x right, y down) of world points ``p`` (``CameraState.project``)."""
    import drjit as dr
    import mitsuba as mi

    o, r, u, f, fpx, w, h, ox, oy = cam
    d = p - o
    z = dr.dot(d, f)
    z = dr.select(dr.abs(z) < 1e-12, 1e-12, z)
    return mi.Vector2f(0.5 * w + ox + fpx * dr.dot(d, r) / z, 0.5 * h - oy - fpx * dr.dot(d, u) / z)


def camera_rays(ctx: FrameContext, pos, aperture):
    """Camera rays of the context's camera (``CameraState.project`` inverted, thin lens when its
    aperture radius is positive) through film points ``pos`` in [0, 1]^2 (x right, y down), lens
    samples ``aperture`` in [0, 1]^2; as Mitsuba's ``thinlens``: from the lens point towards the
    point of the focus plane the pinhole ray meets, starting at the near clip."""
    import mitsuba as mi

    o, r, u, f, fpx, w, h, ox, oy = ctx.camera
    radius, focus, near, far = ctx.lens
    x = (pos.x * w - 0.5 * w - ox) / fpx
    y = (0.5 * h - oy - pos.y * h) / fpx
    d_pin = x * r + y * u + f                       # unit depth along the view axis
    disk = mi.warp.square_to_uniform_disk_concentric(aperture) * radius
    lens = disk.x * r + disk.y * u
    d = dr.normalize(d_pin * focus - lens)
    cos = dr.dot(d, f)
    return mi.Ray3f(o + lens + d * (near / cos), d, (far - near) / cos, 0.0, mi.Color0f())


@dataclass
class SampleAovs:
    """Per-sample AOV records (Dr.Jit arrays, one entry per sample)."""

    hit: object          # Bool: the sample stopped on a surface
    depth: object        # Float: camera depth of that surface (0 where empty)
    normal: object       # Vector3f: shading normal facing the camera (0 where empty)
    albedo: object       # Color3f
    motion: object       # Vector2f: pixels per frame, +Y up (0 where empty)
    leaf_id: object      # Float: Cryptomatte ID of the leaf (0 off leaves)
    object_id: object    # Float: Cryptomatte ID of the object (0 where empty)
    leaf_index: object   # UInt32: the leaf (quad) index, 0 off leaves
    shadow_lit: object = None    # Color3f: direct light of a holdout sample, leaves casting shadows (0 elsewhere)
    shadow_free: object = None   # Color3f: the same without the leaves' shadows (with holdouts only)


class LeafpipeIntegrator:
    """Placeholder replaced by the Mitsuba subclass built in :func:`register` (needs a variant)."""


def register():
    """Define and register the ``"leafpipe"`` integrator for the current variant; returns its class."""
    import mitsuba as mi

    if mi.variant() in _registered:
        return _CLASSES[mi.variant()]
    cls = _make_class()
    mi.register_integrator("leafpipe", lambda props: cls(props))
    _registered.add(mi.variant())
    _CLASSES[mi.variant()] = cls
    return cls


_CLASSES: dict = {}


def _make_class():
    import mitsuba as mi

    class _Leafpipe(mi.SamplingIntegrator):
        """Path tracing (Mitsuba's ``path``) with first-surface AOVs and an indirect clamp."""

        def __init__(self, props):
            mi.SamplingIntegrator.__init__(self, props)
            self.max_depth = int(props.get("max_depth", 6))
            self.rr_depth = int(props.get("rr_depth", 5))
            self.clamp = float(props.get("clamp", 0.0))
            self.context: FrameContext | None = None
            self.horizon = None     # (ground height, radiance): rays leaving below it see the far ground
            self.haze = None        # (distance m, radiance, floor y): aerial perspective of the first surface
            self.exposure = 1.0     # the camera's exposure (:func:`leafpipe.scene.camera.exposure_scale`)
            self.held_scene = None  # a second scene (the held leaves, :class:`.held.HeldLeaves`) traced too

        def aov_names(self):
            return []

        def to_string(self):
            return f"LeafpipeIntegrator[max_depth={self.max_depth}, rr_depth={self.rr_depth}, clamp={self.clamp}]"

        def sample(self, scene, sampler, ray, medium=None, active=True):
            L, valid, _ = self.trace(scene, sampler, ray, active)
            return L, valid, []

        def trace(self, scene, sampler, ray, active=True, first=None):
            """``(radiance, valid, SampleAovs or None)`` of the camera rays ``ray``; ``first =
            (emitter 2-D, BSDF 1-D, BSDF 2-D)`` replaces the sampler's draws at the first vertex."""
            return _trace(self, scene, sampler, mi.Ray3f(ray), mi.Bool(active), first)

    return _Leafpipe


def _clamped(x, c: float):
    """``x`` scaled so its largest channel is at most ``c`` (hue kept); ``c <= 0``: unchanged."""
    import drjit as dr

    if c <= 0.0:
        return x
    m = dr.max(x)
    return x * dr.select(m > c, c / dr.maximum(m, 1e-30), 1.0)


def _mis(a, b):
    import drjit as dr

    a2 = a * a
    return dr.detach(dr.select(a > 0, a2 / (a2 + b * b), 0.0), True)


def _null(bs):
    import mitsuba as mi

    return mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)


@dr.syntax
def _trace(integ, scene, sampler, ray, active, u_first=None):
    """The symbolic loop of :class:`LeafpipeIntegrator` (``path`` plus AOVs and the clamp); ``u_first``
    (or None): the samples of the first vertex, drawn by the caller (:mod:`.qmc`)."""
    import mitsuba as mi

    ctx, held = integ.context, integ.held_scene
    holdouts = ctx is not None and bool(ctx.holdouts)
    hide_bg = ctx is not None and ctx.hide_background
    hide_horizon = ctx is not None and ctx.hide_horizon and integ.horizon is not None
    n = dr.width(ray.o)
    max_depth, rr_depth = integ.max_depth, integ.rr_depth
    bsdf_ctx = mi.BSDFContext()
    depth = mi.UInt32(0)
    L_direct = mi.Spectrum(0.0)
    L_indirect = mi.Spectrum(0.0)
    beta = mi.Spectrum(1.0)
    eta = mi.Float(1.0)
    alive = mi.Bool(active)              # the beauty path goes on
    aov_open = mi.Bool(active)           # the AOV ray has not stopped on a surface yet
    scatters = mi.UInt32(0)              # real (non-null) scatterings so far
    valid_ray = mi.Bool(False)
    prev_si = dr.zeros(mi.SurfaceInteraction3f, n)
    prev_pdf = mi.Float(1.0)
    prev_delta = mi.Bool(True)
    rec = _empty_record(n)
    travel = mi.Float(0.0)               # camera ray length so far, through null pass-throughs
    seen_at = mi.Float(0.0)              # distance of the first surface (inf: the ground past the edge)
    shadow_lit, shadow_free = mi.Color3f(0.0), mi.Color3f(0.0)     # holdout direct light (with holdouts)
    loop = mi.Bool(active)
    while dr.hint(loop, max_iterations=-1, label="leafpipe_path"):
        pi = scene.ray_intersect_preliminary(ray, coherent=(depth == 0), active=loop)
        if dr.hint(held is not None, mode="scalar"):      # the nearer of the two scenes' hits
            near = mi.Ray3f(ray)
            near.maxt = dr.minimum(ray.maxt, pi.t)       # only a hit before the main scene's counts
            pi_held = held.ray_intersect_preliminary(near, coherent=(depth == 0), active=loop)
            pi = dr.select(pi_held.t < pi.t, pi_held, pi)
        si = pi.compute_surface_interaction(ray, mi.RayFlags.All, loop)
        valid = loop & si.is_valid()
        bsdf = si.bsdf(ray)

        # Emission found by BSDF sampling (or seen directly), MIS-weighted against emitter sampling.
        ds = mi.DirectionSample3f(scene, si=si, ref=prev_si)
        em_pdf = scene.pdf_emitter_direction(prev_si, ds, alive & ~prev_delta)
        Le = beta * _mis(prev_pdf, em_pdf) * ds.emitter.eval(si, alive & (prev_pdf > 0))
        if dr.hint(integ.horizon is not None, mode="scalar"):
            below = alive & ~si.is_valid() & (ray.d.y < 0.0) & (ray.o.y > integ.horizon[0])
            Le = dr.select(below, beta * integ.horizon[1], Le)
        if dr.hint(hide_bg or hide_horizon, mode="scalar"):      # what the camera sees where no surface is
            gone = aov_open & ~si.is_valid()
            if dr.hint(not hide_bg, mode="scalar"):         # the far ground only: below the horizon
                gone &= (ray.d.y < 0.0) & (ray.o.y > integ.horizon[0])
            Le = dr.select(gone, 0.0, Le)
        L_direct += dr.select(alive & (scatters == 0), Le, 0.0)
        L_indirect += dr.select(alive & (scatters > 0), Le, 0.0)

        # Emitter sampling.
        active_next = alive & valid & (depth + 1 < max_depth)
        hold = mi.Bool(False)
        if dr.hint(holdouts, mode="scalar"):        # the camera's first surface is a holdout: the path ends
            hold = aov_open & valid & _on_shapes(pi.shape, ctx.holdouts)   # (also where the beauty path ended)
            active_next &= ~hold
        active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
        u_em = sampler.next_2d()
        if dr.hint(u_first is not None, mode="scalar"):
            u_em = dr.select(depth == 0, u_first[0], u_em)
        if dr.hint(holdouts, mode="scalar"):        # ... and gives the shadow layer its two direct lights
            lit, free = _holdout_light(scene, held, ctx, si, bsdf, bsdf_ctx, u_em, hold)
            shadow_lit = dr.select(hold, lit, shadow_lit)
            shadow_free = dr.select(hold, free, shadow_free)
        ds, em_weight = scene.sample_emitter_direction(si, u_em, held is None, active_em)
        if dr.hint(held is not None, mode="scalar"):      # the shadow ray, as Mitsuba's, in both scenes
            shadow = si.spawn_ray_to(ds.p)
            blocked = scene.ray_test(shadow, active_em)
            blocked |= held.ray_test(shadow, active_em & ~blocked)
            em_weight[blocked] = 0.0
        active_em &= ds.pdf != 0.0
        wo = si.to_local(ds.d)
        bsdf_val, bsdf_pdf = bsdf.eval_pdf(bsdf_ctx, si, wo, active_em)
        mis_em = dr.select(ds.delta, 1.0, _mis(ds.pdf, bsdf_pdf))
        Lr = dr.select(active_em, beta * mis_em * bsdf_val * em_weight, 0.0)
        L_direct += dr.select(scatters == 0, Lr, 0.0)
        L_indirect += dr.select(scatters > 0, Lr, 0.0)

        # BSDF sampling; its null-or-not decides where the AOV ray stops.
        u_lobe, u_dir = sampler.next_1d(), sampler.next_2d()
        if dr.hint(u_first is not None, mode="scalar"):
            u_lobe, u_dir = dr.select(depth == 0, u_first[1], u_lobe), dr.select(depth == 0, u_first[2], u_dir)
        bs, bsdf_weight = bsdf.sample(bsdf_ctx, si, u_lobe, u_dir, valid)
        null = _null(bs)
        first = aov_open & valid & ~null
        if dr.hint(ctx is not None, mode="scalar"):
            rec = _record(ctx, rec, first & ~hold, pi, si, ray)      # a holdout is no coverage
        if dr.hint(integ.haze is not None, mode="scalar"):
            travel += dr.select(aov_open & valid, si.t, 0.0)
            seen_at = dr.select(first, travel, seen_at)
            past_edge = aov_open & ~valid & (ray.d.y < 0.0) & (ray.o.y > integ.haze[2])   # not from under it
            seen_at = dr.select(past_edge, dr.inf, seen_at)
            seen_at = dr.select(aov_open & ~valid & ~past_edge & (ray.d.y < 0.0), travel, seen_at)
        valid_ray |= valid & ~null
        aov_open &= valid & null

        # Path state.
        ray = si.spawn_ray(si.to_world(bs.wo))
        beta *= bsdf_weight
        eta *= bs.eta
        scatters[active_next & ~null] = scatters + 1
        prev_si = dr.detach(si, True)
        prev_pdf = bs.pdf
        prev_delta = mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
        depth[loop] = depth + 1
        beta_max = dr.max(mi.unpolarized_spectrum(beta))
        active_next &= beta_max != 0.0
        rr_prob = dr.minimum(beta_max * eta * eta, 0.95)
        rr_active = depth >= rr_depth
        beta[rr_active] *= dr.rcp(rr_prob)
        active_next &= ~rr_active | (sampler.next_1d() < rr_prob)
        alive = active_next
        loop = alive | aov_open
    L = _camera_response(integ, L_direct + _clamped(L_indirect, integ.clamp), seen_at)
    aovs = _finish(rec) if ctx is not None else None
    if dr.hint(holdouts, mode="scalar"):
        aovs.shadow_lit, aovs.shadow_free = shadow_lit, shadow_free
    return L, valid_ray, aovs


def _on_shapes(shape, ptrs):
    """Whether ``shape`` (a ShapePtr) is one of ``ptrs``."""
    on = shape == ptrs[0]
    for p in ptrs[1:]:
        on |= shape == p
    return on


SHADOW_SAMPLES = 4          # emitter samples of the shadow layer per holdout sample (R2-rotated copies of one)
_R2 = (0.7548776662466927, 0.5698402909980532)      # the R2 sequence's steps (plastic number)


def _holdout_light(scene, held, ctx: FrameContext, si, bsdf, bsdf_ctx, u, active):
    """``(with leaves, without leaves)``: the direct light a holdout point reflects towards the
    camera, from :data:`SHADOW_SAMPLES` emitter samples: ``u`` (the sample the path's own emitter
    sampling draws) and its R2 rotations, so no lane's random numbers change. The shadow rays count
    the set's own shadows in both (they are in the plate already) and the leaves' in the first only,
    through their cut-out (a leaf passes ``1 - opacity`` of the light, :func:`_shadow_past_leaves`).
    Their per-pixel ratio is the shadow layer."""
    import mitsuba as mi

    lit, free = mi.Color3f(0.0), mi.Color3f(0.0)
    for k in range(SHADOW_SAMPLES):
        uk = mi.Point2f(u.x + k * _R2[0], u.y + k * _R2[1])
        uk -= dr.floor(uk)
        ds, w = scene.sample_emitter_direction(si, uk, False, active)
        on = active & (ds.pdf != 0.0)
        c = bsdf.eval(bsdf_ctx, si, si.to_local(ds.d), on) * w
        passed, blocked = _shadow_past_leaves(scene, held, ctx, si, ds, on)
        free += dr.select(on & ~blocked, c, 0.0)
        lit += dr.select(on & ~blocked, c * passed, 0.0)
    return lit / SHADOW_SAMPLES, free / SHADOW_SAMPLES


@dr.syntax
def _shadow_past_leaves(scene, held, ctx: FrameContext, si, ds, active):
    """``(passed, blocked)`` of the shadow ray from ``si`` to ``ds.p``: the share of light the
    leaves it crosses let through (the product of their ``1 - opacity``, the mask's null
    transmission, in both scenes) and whether anything but a leaf blocks it. Mitsuba's own shadow
    rays stop at a leaf's quad whatever its cut-out; this steps past each leaf."""
    import mitsuba as mi

    ray = si.spawn_ray_to(ds.p)
    passed = mi.Float(1.0)
    blocked = mi.Bool(False)
    open_ = mi.Bool(active)
    while dr.hint(open_, max_iterations=-1, label="leafpipe_shadow_past_leaves"):
        pi = scene.ray_intersect_preliminary(ray, coherent=False, active=open_)
        leaf = mi.Bool(False)
        if dr.hint(ctx.leaf_ptr is not None, mode="scalar"):
            on = pi.shape
            if dr.hint(ctx.leaf_instanced, mode="scalar"):
                on = pi.instance
            leaf = on == ctx.leaf_ptr
        if dr.hint(held is not None, mode="scalar"):       # the nearer of the two scenes' hits
            near = mi.Ray3f(ray)
            near.maxt = dr.minimum(ray.maxt, pi.t)
            pi_held = held.ray_intersect_preliminary(near, coherent=False, active=open_)
            nearer = pi_held.t < pi.t
            pi = dr.select(nearer, pi_held, pi)
            leaf |= nearer
        hit = open_ & pi.is_valid()
        leaf &= hit
        blocked |= hit & ~leaf
        nxt = pi.compute_surface_interaction(ray, mi.RayFlags.All, leaf)
        passed[leaf] *= dr.mean(mi.unpolarized_spectrum(nxt.bsdf().eval_null_transmission(nxt, leaf)))
        ray = dr.select(leaf, nxt.spawn_ray_to(ds.p), ray)
        open_ = leaf & (passed > 0.0)
    return passed, blocked


def _camera_response(integ, L, seen_at):
    """``L`` through the air and the camera: the haze (``L`` fades as ``exp(-d / distance)`` into
    the haze radiance with the first surface's distance ``d``; the sky, ``d = 0``, is not hazed)
    and then the exposure scale."""
    if integ.haze is not None:
        distance, radiance, _ = integ.haze
        t = dr.exp(-seen_at * (1.0 / distance))
        L = L * t + radiance * (1.0 - t)
    return L * integ.exposure if integ.exposure != 1.0 else L


def _empty_record(n):
    import mitsuba as mi

    return (dr.zeros(mi.Bool, n), dr.zeros(mi.Float, n), dr.zeros(mi.Vector3f, n), dr.zeros(mi.Color3f, n),
            dr.zeros(mi.Vector2f, n), dr.zeros(mi.Float, n), dr.zeros(mi.Float, n), dr.zeros(mi.UInt32, n))


def _record(ctx: FrameContext, rec, first, pi, si, ray):
    """``rec`` with the AOVs of the lanes ``first`` (their ray stopped on ``si`` now) filled in."""
    import mitsuba as mi

    hit, depth, normal, albedo, motion, leaf_id, object_id, leaf_index = rec
    o, r, u, f = ctx.camera[:4]
    d_cam = dr.dot(si.p - o, f)
    nrm = mi.Vector3f(si.sh_frame.n)
    nrm = dr.select(dr.dot(nrm, ray.d) > 0, -nrm, nrm)
    alb, oid = mi.Color3f(0.0), mi.Float(0.0)
    for ptr, a, fid in ctx.objects:
        on = pi.shape == ptr
        alb = dr.select(on, a, alb)
        oid = dr.select(on, fid, oid)
    p_next = mi.Vector3f(si.p)
    lid, lidx = mi.Float(0.0), mi.UInt32(0)
    if ctx.leaf_ptr is not None:
        hit_ptr = pi.instance if ctx.leaf_instanced else pi.shape
        on_mesh = first & (hit_ptr == ctx.leaf_ptr)
        li = pi.prim_index // 2
        if ctx.leaf_order is not None:
            li = dr.gather(mi.UInt32, ctx.leaf_order, li, on_mesh)
        is_leaf = on_mesh
        if ctx.held_ptr is not None:
            on_held = first & (pi.shape == ctx.held_ptr)      # a plain mesh in its own scene
            li = dr.select(on_held, dr.gather(mi.UInt32, ctx.held_order, pi.prim_index // 2, on_held), li)
            is_leaf = on_mesh | on_held
        tint = dr.gather(mi.Color3f, ctx.leaf_tint, li, is_leaf)
        alb = dr.select(is_leaf, tint * ctx.detail.eval(si, is_leaf), alb)   # grey or RGB detail
        oid = dr.select(is_leaf, ctx.leaf_object_id, oid)
        lid = dr.select(is_leaf, dr.gather(mi.Float, ctx.leaf_ids, li, is_leaf), 0.0)
        lidx = dr.select(is_leaf, li, 0)
        if ctx.displacement is not None:            # the held leaves do not move
            p_next += dr.select(on_mesh, _leaf_displacement(ctx, pi, on_mesh), 0.0)
    mv = _project(ctx.next_camera, p_next) - _project(ctx.camera, si.p)
    mv = mi.Vector2f(mv.x, -mv.y)               # +Y up (Nuke)
    return (hit | first, dr.select(first, d_cam, depth), dr.select(first, nrm, normal),
            dr.select(first, alb, albedo), dr.select(first, mv, motion), dr.select(first, lid, leaf_id),
            dr.select(first, oid, object_id), dr.select(first, lidx, leaf_index))


def _leaf_displacement(ctx: FrameContext, pi, active):
    """The barycentric blend of the hit triangle's per-vertex displacements (exact for rigid motion)."""
    import mitsuba as mi

    fi = ctx.leaf_mesh.face_indices(pi.prim_index, active)
    b1, b2 = pi.prim_uv.x, pi.prim_uv.y
    d0 = dr.gather(mi.Vector3f, ctx.displacement, fi.x, active)
    d1 = dr.gather(mi.Vector3f, ctx.displacement, fi.y, active)
    d2 = dr.gather(mi.Vector3f, ctx.displacement, fi.z, active)
    return (1.0 - b1 - b2) * d0 + b1 * d1 + b2 * d2


def _finish(rec) -> SampleAovs:
    import mitsuba as mi

    hit, depth, normal, albedo, motion, leaf_id, object_id, leaf_index = rec
    return SampleAovs(hit, depth, normal, albedo, mi.Vector2f(dr.select(hit, motion, 0.0)), leaf_id,
                      object_id, leaf_index)


# ----------------------------------------------------------------------------- tiles of samples
def frame_context(info, leaf_ids=None) -> FrameContext:
    """The constant part of the AOV context of a scene (shapes, albedos, Cryptomatte IDs).

    Args:
        info: the scene's :class:`leafpipe.render.tracing.mitsuba_scene.SceneInfo`.
        leaf_ids: its :class:`leafpipe.render.tracing.aovs.LeafIds` (None without leaves).
    """
    import mitsuba as mi

    names = [o.name for o in info.objects] + [LEAF_OBJECT]
    _, obj_ids = cm.name_hashes(names)
    objects = [(mi.ShapePtr(o.shape), mi.Color3f(*(float(x) for x in np.asarray(o.albedo, np.float64))), mi.Float(float(obj_ids[j])))
               for j, o in enumerate(info.objects)]
    cam = getattr(getattr(info, "shot", None), "camera", None)
    shot = getattr(info, "shot", None)
    ctx = FrameContext(objects=objects, own_rays=getattr(cam, "usd", None) is not None,
                       holdouts=[mi.ShapePtr(o.shape) for o in info.objects if getattr(o, "holdout", False)])
    if shot is not None:
        ctx.hide_background = shot.lighting.background == "hidden"
        ctx.hide_horizon = ctx.hide_background or bool(shot.ground.holdout)
    if info.n_leaves:
        inst = getattr(info, "leaf_instance", None)
        ctx.leaf_instanced = inst is not None
        ctx.leaf_ptr = mi.ShapePtr(inst if ctx.leaf_instanced else info.leaf_mesh)
        ctx.leaf_mesh, ctx.detail = info.leaf_mesh, info.detail_texture
        ctx.leaf_tint = mi.Color3f(*np.asarray(info.leaf_tint, np.float32).T)
        ctx.leaf_ids = mi.Float(np.asarray(leaf_ids.ids, np.float32))
        ctx.leaf_object_id = mi.Float(float(obj_ids[-1]))
        order, held = getattr(info, "leaf_order", None), getattr(info, "held", None)
        if order is not None:
            ctx.leaf_order, ctx.leaf_coords = mi.UInt32(np.asarray(order, np.uint32)), info.leaf_coords
        if held is not None:
            ctx.held_ptr = mi.ShapePtr(held.mesh)
            ctx.held_order = mi.UInt32(np.asarray(held.order, np.uint32))
    return ctx


def set_frame(ctx: FrameContext, camera, next_camera, displacement=None) -> None:
    """Point the context at one (sub-)frame: its camera, the next frame's, the leaves' displacement."""
    ctx.camera, ctx.next_camera = camera_values(camera), camera_values(next_camera)
    if ctx.own_rays:
        ctx.lens = lens_values(camera)
    # the leaf mesh's quads of the (12N,) displacement of all leaves
    ctx.displacement = None if displacement is None or ctx.leaf_ptr is None else \
        gather_quads(displacement, ctx.leaf_coords)


def tiles(n_pix: int, spp: int) -> list[tuple[int, int]]:
    """Whole-pixel tiles ``(first pixel, end pixel)`` of about :data:`TILE_SAMPLES` samples each."""
    step = max(1, TILE_SAMPLES // max(1, int(spp)))
    return [(p0, min(n_pix, p0 + step)) for p0 in range(0, n_pix, step)]


def _draw_2d(sampler, qmc, pair: str):
    """A 2-D sample: the independent sampler's draw (always drawn, so its stream is the same either
    way), replaced by the Sobol pair ``pair`` with ``qmc``."""
    u = sampler.next_2d()
    return u if qmc is None else qmc.pair(pair)


def render_tile(scene, integrator, width: int, height: int, pix0: int, pix1: int, spp: int, seed: int,
                pixel_filter: str = "box", pixels: np.ndarray | None = None,
                sequence: tuple[int, int] | None = None) -> dict:
    """Trace ``spp`` samples of pixels ``pix0 .. pix1-1`` (row-major), samples of a pixel consecutive.

    Camera rays are offset from the pixel centre by the pixel filter's density
    (:mod:`.pixelfilter`: uniform in the pixel for ``box``), with the lens sampled when the sensor
    has one; ``seed`` fixes every random number (the sampler of lane ``i`` is seeded from
    ``(seed, i)``), so a tile depends only on its arguments. ``pixels`` (row-major indices, numpy)
    replaces the range ``pix0 .. pix1-1`` (adaptive sampling's active pixels, :mod:`.adaptive`).
    ``sequence = (seed, first index)`` (``render.sampler: sobol``) draws the film, lens and first
    surface's emitter and BSDF samples from each pixel's Owen-scrambled Sobol sequence
    (:mod:`.qmc`) instead, sample ``s`` of a pixel at index ``first index + s``: the sequence
    depends on the pixel and ``seed``, not on the tile.

    Returns:
        evaluated Dr.Jit per-sample arrays (``n = (pix1 - pix0) * spp`` entries): ``rgb``
        (Color3f), and with a frame context ``hit`` (Bool), ``depth``, ``normal`` (Vector3f),
        ``albedo`` (Color3f), ``motion`` (Vector2f), ``leaf_id`` / ``object_id`` (float32
        Cryptomatte IDs), ``leaf_index`` (UInt32); :class:`leafpipe.render.tracing.accumulate.FrameSums`
        reduces them per pixel.
    """
    import mitsuba as mi

    from leafpipe.render.tracing.pixelfilter import offsets

    n_pix = (pix1 - pix0) if pixels is None else len(pixels)
    spp = int(spp)
    n = n_pix * spp
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(dr.opaque(mi.UInt32, int(seed) & 0xFFFFFFFF), n)
    lane_pix = dr.arange(mi.UInt32, n) // dr.opaque(mi.UInt32, spp)
    if pixels is None:
        pix = lane_pix + dr.opaque(mi.UInt32, pix0)
    else:
        pix = dr.gather(mi.UInt32, mi.UInt32(np.asarray(pixels, np.uint32)), lane_pix)
    qmc = None
    if sequence is not None:                        # render.sampler: sobol (its seed, the first index)
        from leafpipe.render.tracing.qmc import SobolPixelSamples

        index = dr.arange(mi.UInt32, n) % dr.opaque(mi.UInt32, spp) + dr.opaque(mi.UInt32, int(sequence[1]))
        qmc = SobolPixelSamples(pix, index, sequence[0])
    jitter = _draw_2d(sampler, qmc, "pixel")
    px, py = mi.Float(pix % width), mi.Float(pix // width)
    if pixel_filter == "box":       # today's bits: the jitter added to the pixel's corner
        pos = mi.Point2f((px + jitter.x) / width, (py + jitter.y) / height)
    else:
        off = offsets(pixel_filter, jitter)
        pos = mi.Point2f((px + 0.5 + off.x) / width, (py + 0.5 + off.y) / height)
    sensor = scene.sensors()[0]
    ctx = integrator.context
    if ctx is not None and ctx.own_rays:             # a camera.usd camera: its offsets and animated lens
        aperture = _draw_2d(sampler, qmc, "lens")
        sampler.next_1d()                            # the wavelength sample Mitsuba's sensors draw
        ray, weight = camera_rays(ctx, pos, aperture), 1.0
    else:
        aperture = _draw_2d(sampler, qmc, "lens") if sensor.needs_aperture_sample() else mi.Point2f(0.5)
        ray, weight = sensor.sample_ray(0.0, sampler.next_1d(), pos, aperture)
    first = None if qmc is None else (qmc.pair("emitter"), qmc.pair("bsdf_1d").x, qmc.pair("bsdf"))
    L, _, aovs = integrator.trace(scene, sampler, ray, first=first)
    L = L * weight
    out = {"rgb": L}
    if aovs is not None:
        out.update({k: getattr(aovs, k) for k in ("hit", "depth", "normal", "albedo", "motion", "leaf_id",
                                                   "object_id", "leaf_index")})
        if aovs.shadow_lit is not None:
            out["shadow_lit"], out["shadow_free"] = aovs.shadow_lit, aovs.shadow_free
    dr.eval(*out.values())
    dr.sync_thread()            # LLVM kernels run asynchronously: the tracing ends here, not in the reduction
    return out
