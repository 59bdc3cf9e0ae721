"""The paper's data streams (Li et al. 2015, Sec. 5) as structure-of-arrays Dr.Jit data.

* :class:`GeometricStreams` -- size, tint, species: what geometry reconstruction and shading read.
* :class:`TrajectoryStreams` -- the 15-dimensional feature D = {S_1..S_5} (labels, durations,
  phases) plus the dataset variant of each stage, and the values the kernel derives from them once
  (stage end times, record offsets).
* :class:`MotionConstants` -- the per-leaf constants of the motion: canopy anchor, release time,
  heading, wind susceptibility W_I, fall-speed scale, sway phase/amplitude.
* :class:`LeafState` -- the location and velocity streams: position, orientation quaternion (xyzw),
  velocity, angular velocity, landed flag, landing time.

All are plain dataclasses whose fields are Dr.Jit arrays, so Dr.Jit traverses them as PyTrees
(``dr.eval``, ``dr.while_loop`` state). Every per-leaf random value comes from
:func:`leafpipe.rng.leaf_uniforms` on the named streams below, keyed by (shot seed, leaf id): a
leaf's constants do not depend on the leaf count or on any other leaf.

Choices where the paper is silent (all documented in the report / docs):

* canopy position: uniform in the emitter's ellipsoid (radius ``u^(1/3)``, uniform direction);
  emitter chosen by weight (inverse CDF); anchors are lifted above the ground if a canopy dips
  into it.
* release time: inverse CDF on the emitter's window: uniform ``a + (b-a) u``; ``ramp_up`` (density
  rising linearly from 0) ``a + (b-a) sqrt(u)``; ``ramp_down`` ``a + (b-a)(1 - sqrt(1-u))``, in
  simulation time (the window plus ``simulation.preroll_s``); +inf (never) for the leaves that
  ``release.fraction`` keeps on the tree: those whose ``sim.release_fraction`` uniform is at or
  above it.
* heading psi ~ U[0, 2 pi): the vertical plane the planar primitive plays in (record +x maps to
  ``(cos psi, 0, -sin psi)``, a rotation by psi about +Y); initial tilt about the flutter axis
  ~ U[-30, 30] degrees (hanging leaves are not all level).
* size: the species' mean times one factor ``1 + jitter (2u - 1)`` for both axes (keeps the
  species' aspect ratio).
* tint: one of the species' colours (uniform choice), decoded sRGB -> linear Rec.709, times a
  brightness factor in [0.85, 1.15] and red/blue factors in [0.96, 1.04].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from leafpipe import backend, rng
from leafpipe.errors import InputError
from leafpipe.scene.atlas import SPECIES as ATLAS_SPECIES
from leafpipe.sim.inputs import Emitters, Population

N_STAGES = 5
SPECIES_ORDER = ATLAS_SPECIES                # atlas columns: species s covers u in [s/3, (s+1)/3]
N_SPECIES_ATLAS = len(SPECIES_ORDER)
PLANAR_LABELS = (0, 1, 2, 3)                  # SD, PT, TC, PF: flutter axis = local z
TILT_MAX_RAD = math.radians(30.0)
SWAY_HZ = 0.8                                 # prerelease sway frequency (vertical bob at 2x)
SWAY_VERTICAL = 0.3                           # vertical bob amplitude relative to horizontal sway
LIFT_MIN_M, LIFT_RANGE_M = 0.0005, 0.002     # per-leaf rest height above the ground (no z-fighting)

STREAMS = ("sim.emitter", "sim.position", "sim.release", "sim.heading", "sim.species", "sim.size",
           "sim.tint", "sim.wind_i", "sim.fall_speed", "sim.sway", "sim.release_fraction")


@dataclass
class GeometricStreams:
    """Geometry-reconstruction inputs (Fig. 8): per-leaf size, tint, species."""

    size: Any        # Array2f (width along Tan, length along Lup), metres
    tint: Any        # Array3f linear Rec.709
    species: Any     # UInt32 atlas column (0 maple, 1 oak, 2 birch)
    row: Any = None  # UInt32 the leaf's entry in leaves.species


@dataclass
class TrajectoryStreams:
    """Feature D (Sec. 4.2) per leaf, and what the kernel derives from it once."""

    labels: list     # 5 x UInt32 primitive 0..5
    variants: list   # 5 x UInt32
    durations: list  # 5 x Float T_i (fractions of the leaf's own fall, sum 1)
    phases: list     # 5 x Float P_i in [0, 1)
    stage_end: list  # 4 x Float: seconds after release at which stages 1..4 end
    rec_base: list   # 5 x UInt32: index (in samples of 4 floats) of the stage's record start
    rec_offset: list  # 5 x Float: P_i * S - start_i * rate_hz (record position = ts * rate + this)


@dataclass
class MotionConstants:
    """Per-leaf constants of the motion."""

    leaf_id: Any      # UInt32
    emitter: Any      # UInt32
    anchor: Any       # Array3f canopy position (before sway)
    release_time: Any  # Float seconds after the simulation start (+inf: stays on the tree)
    heading: Any      # Array2f (cos psi, sin psi)
    wind_i: Any       # Float W_I of Eq. (7)
    fall_scale: Any   # Float
    sway_phase: Any   # Float radians
    sway_amp: Any     # Float metres (the emitter's prerelease_sway_m)
    lift: Any         # Float metres: rest height of the leaf's centre above the ground when flat
    flight_q: Any = None  # Array4f: the orientation its fall starts from (heading, tilt); on a
    #                       from_mesh card it differs from the card's (q0): the release turns it over


@dataclass
class LeafState:
    """Location and velocity streams of N leaves at one time."""

    position: Any          # Array3f centre C, metres
    orientation: Any       # Array4f unit quaternion (x, y, z, w): leaf local -> world
    velocity: Any          # Array3f m/s
    angular_velocity: Any  # Array3f rad/s (world frame)
    landed: Any            # Bool (from LeafSim: the lazy expression landing_time < inf)
    landing_time: Any      # Float seconds after the shot start (+inf while not landed)


# ----------------------------------------------------------------------------- helpers
def _inverse_cdf_index(m, u, weights) -> Any:
    """Index j with probability weights[j]/sum: the number of float32 thresholds <= u."""
    w = np.asarray(weights, dtype=np.float64)
    import drjit as dr

    c = np.cumsum(w / w.sum())[:-1].astype(np.float32)
    idx = dr.zeros(m.UInt32, dr.width(u))

    for cj in c:
        idx = idx + dr.select(u >= float(cj), m.UInt32(1), m.UInt32(0))
    return idx


def _table_gather(m, table, idx, width: int):
    """Gather rows of a small host table (K, width) at idx as an Array{width}f / Float."""
    import drjit as dr

    flat = m.Float(np.ascontiguousarray(table, dtype=np.float32).ravel())
    if width == 1:
        return dr.gather(m.Float, flat, idx)
    return dr.gather(getattr(m, f"Array{width}f"), flat, idx)


def species_colours(species) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(colour table (C, 3) linear Rec.709, per-species offset, per-species count) of the
    :class:`.inputs.SpeciesRow` rows ``species``."""
    from leafpipe.colour import parse_colour

    cols, off, cnt = [], [], []
    for sp in species:
        off.append(len(cols))
        cnt.append(len(sp.colours))
        for c in sp.colours:
            try:
                cols.append(parse_colour(c, "rec709"))
            except ValueError as e:
                raise InputError(f"leaves.species[{sp.name}].colours: {e}") from None
    return np.asarray(cols, dtype=np.float32), np.asarray(off), np.asarray(cnt)


# ----------------------------------------------------------------------------- build
def _as_ids(m, leaf_ids):
    return leaf_ids if isinstance(leaf_ids, m.UInt32) else m.UInt32(np.asarray(leaf_ids, dtype=np.uint32))


def _emitter_index(m, seed: int, emitters: Emitters, ids):
    """The leaf's emitter: leaf ids below the card count sit on the ``from_mesh`` cards (card k is
    leaf k); the rest are drawn by weight among the ellipsoid emitters (all of them without cards)."""
    import drjit as dr

    u = rng.leaf_uniforms(seed, ids, "sim.emitter", 1)[0]
    cards = emitters.cards
    if cards is None:
        return _inverse_cdf_index(m, u, emitters.weights)
    ell = emitters.ellipsoids
    e_ell = m.UInt32(0)
    if ell:
        local = _inverse_cdf_index(m, u, [emitters.weights[j] for j in ell])
        e_ell = m.UInt32(_table_gather(m, np.asarray(ell, np.float32)[:, None], local, 1))
    e_card = m.UInt32(_table_gather(m, cards.emitter.astype(np.float32)[:, None], _card_row(m, cards, ids), 1))
    return dr.select(ids < cards.count, e_card, e_ell)


def _card_row(m, cards, ids):
    """The leaves' card index, clamped into the table (only leaves with ``id < count`` use it)."""
    import drjit as dr

    return dr.minimum(ids, m.UInt32(cards.count - 1))


def _on_cards(m, cards, ids, anchor, size, q0):
    """(anchor, size, q0) with the leaves on ``from_mesh`` cards (``id < count``) set from their card:
    its centre, its size and the rotation taking the leaf frame (:mod:`.quads`: local x = Tan, y = Nor,
    -z = Lup) onto the card's frame."""
    import drjit as dr

    if cards is None:
        return anchor, size, q0
    f = cards.frames
    rot = np.stack([f[:, :, 0], f[:, :, 1], -f[:, :, 2]], axis=2)          # columns: local x, y, z
    mat = m.Matrix3f(*[m.Float(rot[:, i, j].astype(np.float32)) for i in range(3) for j in range(3)])
    quat = dr.matrix_to_quat(mat)
    qtab = np.stack([np.asarray(quat[k], np.float32) for k in range(4)], axis=1)
    row, on = _card_row(m, cards, ids), ids < cards.count
    return (dr.select(on, _table_gather(m, cards.centres, row, 3), anchor),
            dr.select(on, _table_gather(m, cards.sizes, row, 2), size),
            dr.select(on, _table_gather(m, qtab, row, 4), q0))


def _release_time(m, seed: int, emitters: Emitters, ids, e):
    """Release time from the emitter's window and profile (inverse CDF)."""
    import drjit as dr

    ur = rng.leaf_uniforms(seed, ids, "sim.release", 1)[0]
    win = _table_gather(m, emitters.windows, e, 2)
    prof = _table_gather(m, [[{"uniform": 0.0, "ramp_up": 1.0, "ramp_down": 2.0}[x]] for x in emitters.profiles], e, 1)
    frac = dr.select(prof == 1.0, dr.sqrt(ur), dr.select(prof == 2.0, 1.0 - dr.sqrt(1.0 - ur), ur))
    t = win[0] + (win[1] - win[0]) * frac
    if not emitters.fractions:                 # every leaf falls (release.fraction 1 everywhere)
        return t
    # release.fraction: a leaf falls if its own uniform is below its emitter's fraction; the rest
    # never release (+inf: the frame kernels keep them on the tree's branch, swaying, forever).
    keep = rng.leaf_uniforms(seed, ids, "sim.release_fraction", 1)[0]
    return dr.select(keep < _table_gather(m, [[x] for x in emitters.fractions], e, 1), t, math.inf)


def release_times(seed: int, emitters: Emitters, leaf_ids):
    """Release times (Float) of the given leaves (UInt32): the same values :func:`build_streams` uses.

    Args:
        seed: the shot seed.
        emitters: the shot's canopies.
        leaf_ids: backend UInt32 or array-like leaf ids.
    """
    m = backend.current().module
    ids = _as_ids(m, leaf_ids)
    return _release_time(m, seed, emitters, ids, _emitter_index(m, seed, emitters, ids))


def _canopy_position(m, seed: int, emitters: Emitters, ids, e):
    """Uniform position in the leaf's emitter ellipsoid."""
    import drjit as dr

    up = rng.leaf_uniforms(seed, ids, "sim.position", 3)
    r = dr.cbrt(up[0])
    cos_t = 1.0 - 2.0 * up[1]
    sin_t = dr.sqrt(dr.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = 2.0 * math.pi * up[2]
    sp, cp = dr.sincos(phi)
    unit = m.Array3f(r * sin_t * cp, r * cos_t, r * sin_t * sp)
    centre = _table_gather(m, emitters.centres, e, 3)
    radii = _table_gather(m, emitters.radii, e, 3)
    return centre + radii * unit


def _tint(m, seed: int, species, ids, s_local):
    """One of the species' colours, with brightness and red/blue jitter (linear Rec.709)."""
    import drjit as dr

    table, off, cnt = species_colours(species)
    ut = rng.leaf_uniforms(seed, ids, "sim.tint", 4)
    cntf = _table_gather(m, cnt[:, None].astype(np.float32), s_local, 1)
    offu = m.UInt32(_table_gather(m, off[:, None].astype(np.float32), s_local, 1))
    pick = offu + dr.minimum(m.UInt32(ut[0] * cntf), m.UInt32(cntf) - 1)
    base_col = _table_gather(m, table, pick, 3)
    bright = 0.85 + 0.3 * ut[1]
    return m.Array3f(base_col[0] * bright * (0.96 + 0.08 * ut[2]), base_col[1] * bright,
                     base_col[2] * bright * (0.96 + 0.08 * ut[3]))


def _species_index(m, pop: Population, emitters: Emitters, ids, e):
    """The leaf's species entry: by weight, among the species its emitter bears
    (``emitters.species_weights``; every species when that is empty)."""
    import drjit as dr

    u = rng.leaf_uniforms(pop.seed, ids, "sim.species", 1)[0]
    if not emitters.species_weights:
        return _inverse_cdf_index(m, u, [x.weight for x in pop.species])
    thresholds = []          # per emitter the float32 thresholds _inverse_cdf_index would use
    for w in emitters.species_weights:
        w = np.asarray(w, dtype=np.float64)
        # a species the emitter does not bear (weight 0) has an empty interval: equal thresholds
        thresholds.append(np.cumsum(w / w.sum())[:-1].astype(np.float32))
    table = np.asarray(thresholds, np.float32)
    idx = dr.zeros(m.UInt32, dr.width(u))
    for j in range(table.shape[1]):
        idx = idx + dr.select(u >= _table_gather(m, table[:, j:j + 1], e, 1), m.UInt32(1), m.UInt32(0))
    return idx


def _mass_scale(m, pop: Population, dataset, s_local):
    """Each leaf's speed factor from its species' mass per area: sqrt(sigma / sigma_ref), sigma_ref
    the mass per area of the leaf whose falls the dataset's records are (terminal speed
    sqrt(2 sigma g / (rho_air C_D)) ~ sqrt(sigma): docs/motion-model.md)."""
    ref = float(dataset.params.reference_mass_per_area_gsm)
    return _table_gather(m, [[math.sqrt(x.mass_per_area_gsm / ref)] for x in pop.species], s_local, 1)


def _geometry(m, pop: Population, emitters: Emitters, ids, e) -> GeometricStreams:
    """Species by weight (among those the leaf's emitter bears), size (species mean times one
    jitter factor) and tint."""
    seed, spc = pop.seed, pop.species
    s_local = _species_index(m, pop, emitters, ids, e)
    atlas_col = np.array([SPECIES_ORDER.index(x.name) for x in spc], dtype=np.float32)[:, None]
    species = m.UInt32(_table_gather(m, atlas_col, s_local, 1))
    us = rng.leaf_uniforms(seed, ids, "sim.size", 1)[0]
    mean = _table_gather(m, [x.size_m for x in spc], s_local, 2)
    jit = _table_gather(m, [[x.size_jitter] for x in spc], s_local, 1)
    size = mean * (1.0 + jit * (2.0 * us - 1.0))
    return GeometricStreams(size=m.Array2f(size), tint=_tint(m, seed, spc, ids, s_local), species=species,
                            row=s_local)


def leaf_fall_time(m, f, dataset, drop, fall_scale):
    """Each leaf's own fall duration (Eq. (4)'s T_i are fractions of it): the height ``drop`` it
    falls over its mean descent speed ``fall_scale * sum_i T_i U_i``, U_i the descent speed of the
    record stage i plays (``dataset.mean_descent``)."""
    n_var = int(dataset.samples.shape[1])
    u_table = np.asarray(dataset.mean_descent, dtype=np.float32).reshape(-1, 1)
    speed = m.Float(0.0)
    for i in range(N_STAGES):
        speed = speed + f.durations[i] * _table_gather(m, u_table, f.labels[i] * n_var + f.variants[i], 1)
    return drop / (fall_scale * speed)


def _trajectory(m, pop: Population, dataset, drop, fall_scale, ids) -> TrajectoryStreams:
    """Feature D of the leaves and the kernel's derived per-stage values; the stage lengths are
    fractions of each leaf's own fall (:func:`leaf_fall_time`)."""
    from leafpipe.motion.features import compute_features_dr

    n_var = int(dataset.samples.shape[1])
    n_samp = int(dataset.samples.shape[2])
    rate = float(dataset.rate_hz)
    f = compute_features_dr(pop.seed, ids, pop.features, n_variants=n_var)
    fall = leaf_fall_time(m, f, dataset, drop, fall_scale)
    ends, acc = [], m.Float(0.0)
    starts = []
    for i in range(N_STAGES):
        starts.append(acc * fall)
        acc = acc + f.durations[i]
        if i < N_STAGES - 1:
            ends.append(m.Float(acc * fall))
    rec_base = [(f.labels[i] * n_var + f.variants[i]) * n_samp for i in range(N_STAGES)]
    rec_off = [f.phases[i] * float(n_samp) - starts[i] * rate for i in range(N_STAGES)]
    return TrajectoryStreams(labels=list(f.labels), variants=list(f.variants), durations=list(f.durations),
                             phases=list(f.phases), stage_end=ends, rec_base=rec_base, rec_offset=rec_off)


def _initial_orientation(m, psi, tilt):
    """R_y(psi) * R_z(tilt) as a quaternion (local z = flutter axis of the planar primitive)."""
    import drjit as dr

    sh, ch = dr.sincos(0.5 * psi)
    st, ct = dr.sincos(0.5 * tilt)
    # (x, y, z, w) of (0, sh, 0, ch) * (0, 0, st, ct) = (sh st, sh ct, ch st, ch ct)
    return m.Array4f(sh * st, sh * ct, ch * st, ch * ct)


def build_streams(pop: Population, emitters: Emitters, ground_height: float, dataset, leaf_ids):
    """Per-leaf streams of the given leaves, evaluated.

    Args:
        pop: the leaves (seed, species, scalar ranges, feature settings).
        emitters: the canopies.
        ground_height: ground plane height, or a function (x, z) -> height (Dr.Jit Floats: the
            terrain under each anchor); hanging leaves are kept above it, and their drop to it sets
            their trajectory.
        dataset: the motion dataset (its shape and rate).
        leaf_ids: backend UInt32 or array-like leaf ids.

    Returns:
        (GeometricStreams, TrajectoryStreams, MotionConstants, q0 Array4f). Each leaf's values are
        a pure function of (population, emitters, ground, dataset, leaf id).
    """
    import drjit as dr

    m = backend.current().module
    ids = _as_ids(m, leaf_ids)
    seed = pop.seed
    U = lambda name, k: rng.leaf_uniforms(seed, ids, name, k)  # noqa: E731
    e = _emitter_index(m, seed, emitters, ids)
    anchor = _canopy_position(m, seed, emitters, ids, e)
    release = _release_time(m, seed, emitters, ids, e)
    sway_amp = _table_gather(m, [[x] for x in emitters.sway], e, 1)
    # Heading (plane of the planar primitive) and initial tilt.
    uh = U("sim.heading", 2)
    psi = 2.0 * math.pi * uh[0]
    s_psi, c_psi = dr.sincos(psi)
    tilt = (2.0 * uh[1] - 1.0) * TILT_MAX_RAD
    geo = _geometry(m, pop, emitters, ids, e)
    # W_I, fall-speed scale, sway phase, rest lift.
    (wi_min, wi_max), (fs_min, fs_max) = pop.wind_susceptibility, pop.fall_speed_scale
    wind_i = wi_min + (wi_max - wi_min) * U("sim.wind_i", 1)[0]
    fall_scale = (fs_min + (fs_max - fs_min) * U("sim.fall_speed", 1)[0]) * _mass_scale(m, pop, dataset, geo.row)
    usw = U("sim.sway", 1)[0]
    lift = LIFT_MIN_M + LIFT_RANGE_M * usw
    q_flight = _initial_orientation(m, psi, tilt)
    anchor, geo.size, q0 = _on_cards(m, emitters.cards, ids, anchor, geo.size, q_flight)
    # Hanging leaves stay above the ground even if a canopy dips into it (a terrain: the ground
    # under each anchor).
    ground = ground_height if isinstance(ground_height, float | int) else ground_height(anchor[0], anchor[2])
    half = 0.5 * dr.maximum(geo.size[0], geo.size[1])
    anchor = m.Array3f(anchor[0], dr.maximum(anchor[1], ground + half + sway_amp * SWAY_VERTICAL + lift),
                       anchor[2])
    drop = dr.maximum(anchor[1] - ground - half, 0.05)
    traj = _trajectory(m, pop, dataset, drop, fall_scale, ids)
    cons = MotionConstants(leaf_id=m.UInt32(ids), emitter=m.UInt32(e), anchor=anchor, release_time=release,
                           heading=m.Array2f(c_psi, s_psi), wind_i=wind_i, fall_scale=fall_scale,
                           sway_phase=2.0 * math.pi * usw, sway_amp=sway_amp, lift=lift,
                           flight_q=None if emitters.cards is None else q_flight)
    dr.eval(geo, traj, cons, q0)
    return geo, traj, cons, q0


# ----------------------------------------------------------------------------- closed-form primitive motion
def motion_table(samples: np.ndarray, rate_hz: float) -> np.ndarray:
    """Per-record table for the closed-form primitive motion, float32 (6, V, S + 1, 8).

    Entry n of a record holds ``(v_x, v_y, v_z, w)`` at sample n (n = S wraps to sample 0) and the
    cumulative integrals ``(X, Y, Z, Theta)`` of those values from sample 0 to sample n: the exact
    integral of the linearly interpolated record (trapezoid at ``rate_hz``, accumulated in float64).
    Entry S is one whole loop, so ``C(u + k S) = C(u) + k C(S)`` for a record that plays on.
    """
    s = np.asarray(samples, dtype=np.float64)
    v = np.concatenate([s, s[:, :, :1]], axis=2)                       # (6, V, S + 1, 4)
    seg = 0.5 * (v[:, :, 1:] + v[:, :, :-1]) / float(rate_hz)
    cum = np.concatenate([np.zeros_like(v[:, :, :1]), np.cumsum(seg, axis=2)], axis=2)
    return np.ascontiguousarray(np.concatenate([v, cum], axis=3), dtype=np.float32)
