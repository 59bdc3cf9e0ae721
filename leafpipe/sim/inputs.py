"""The parts of a shot the simulation reads, as plain frozen data built once (:func:`sim_inputs`).

:class:`leafpipe.sim.LeafSim` takes the validated shot and hands each stage only its part: the
per-leaf draws (:mod:`.streams`) read the :class:`Population` and the :class:`Emitters`, the
kernel constants (:class:`.params.SimParams`) the :class:`WindParams`, the :class:`Clock` and the
:class:`Ground`, the contact tests (:mod:`.collide`) the :class:`Collision`. Values are copied as they are (Python floats), so everything derived from them
is the same, bit for bit, as when it read the shot. Shot times (release windows, wind keys; first
frame = 0) become simulation times here: plus ``simulation.preroll_s`` (:class:`Clock`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class SpeciesRow:
    """One species of the population: its share, mean size and jitter, and its colours."""

    name: str                       # atlas species (maple, oak, birch)
    weight: float
    size_m: tuple[float, float]     # mean (width, length), metres
    size_jitter: float
    colours: tuple[str, ...]        # as written in the shot (parsed by :func:`.streams.species_colours`)
    mass_per_area_gsm: float = 75.0  # g/m^2: with the dataset's reference, the species' fall speed


@dataclass(frozen=True)
class Population:
    """The leaves: count, shot seed, species rows and the ranges of the per-leaf scalars."""

    count: int
    seed: int
    species: tuple[SpeciesRow, ...]
    wind_susceptibility: tuple[float, float]   # (min, max) of W_I
    fall_speed_scale: tuple[float, float]      # (min, max)
    features: Any                              # :class:`leafpipe.config.schema.FeatureSettings`


@dataclass(frozen=True, eq=False)
class Cards:
    """The leaf cards of the ``from_mesh`` emitters, in shot order: card ``k`` is leaf id ``k``."""

    emitter: np.ndarray    # (C,) int: the card's emitter (index into the shot's emitters)
    centres: np.ndarray    # (C, 3) float64 world, metres
    frames: np.ndarray     # (C, 3, 3) float64 columns Tan (width), Nor, Lup (stem -> tip)
    sizes: np.ndarray      # (C, 2) float64 (width, length), metres

    @property
    def count(self) -> int:
        return len(self.emitter)


@dataclass(frozen=True)
class Emitters:
    """The canopies, one entry per emitter in the shot's order (a ``from_mesh`` emitter's centre and
    radii are zeros: its leaves sit on its :class:`Cards`)."""

    weights: tuple[float, ...]
    centres: tuple[tuple[float, float, float], ...]
    radii: tuple[tuple[float, float, float], ...]
    windows: tuple[tuple[float, float], ...]   # release (start_s, end_s) + preroll: simulation time
    profiles: tuple[str, ...]                  # release profile: uniform, ramp_up, ramp_down
    sway: tuple[float, ...]                    # prerelease_sway_m
    fractions: tuple[float, ...] = ()          # release.fraction (empty: every leaf falls)
    cards: Cards | None = None                 # None: no from_mesh emitter
    ellipsoids: tuple[int, ...] | None = None  # the ellipsoid emitters' indices (None: all)
    species_weights: tuple[tuple[float, ...], ...] = ()  # per emitter, the species' weights (0 where it
    #                                                      bears none); empty: every emitter bears all species


@dataclass(frozen=True)
class WindParams:
    """Eq. (6) wind and its optional gusts."""

    direction: tuple[float, float, float]
    strength: float
    base_speed: float
    gust_amplitude: float
    gust_frequency_hz: float
    gust_wavelength_m: float
    wavelength_m: float = 4.0                  # Eq. (6) spatial wavelength
    response_time: float = 0.3                 # drag time constant of the drift velocity
    keys: tuple = ()                           # ((time_s + preroll, speed, strength, direction or None), ...)


@dataclass(frozen=True)
class Clock:
    """The simulation's time settings, seconds."""

    dt: float              # contact grid step (simulation.dt_s)
    wind_dt: float         # wind-drift grid step (simulation.wind_dt_s)
    preroll: float = 0.0   # simulation.preroll_s: simulation time of the shot's first frame


@dataclass(frozen=True, eq=False)
class Ground:
    """The ground plane and how long a landed leaf takes to lie flat; with a terrain, its
    triangles (world-space vertices (V, 3) float32, faces (F, 3) uint32) and the plane at its
    lowest point."""

    height: float
    settle_time: float
    terrain: tuple[Any, Any] | None = None


@dataclass(frozen=True, eq=False)
class Collision:
    """The set the leaves collide with (:class:`leafpipe.scene.colliders.Colliders`, never empty)
    and the ``collision`` settings."""

    colliders: Any
    rest_slope_deg: float
    friction: float


@dataclass(frozen=True)
class SimInputs:
    """Everything the simulation reads from a shot."""

    population: Population
    emitters: Emitters
    wind: WindParams
    clock: Clock
    ground: Ground
    collision: Collision | None = None         # None: nothing to collide with, or collision.enabled false


def _population(shot) -> Population:
    lv = shot.leaves
    rows = tuple(SpeciesRow(name=sp.name, weight=sp.weight, size_m=tuple(sp.size_m), size_jitter=sp.size_jitter,
                            colours=tuple(sp.colours), mass_per_area_gsm=float(sp.mass_per_area_gsm)) for sp in lv.species)
    wi, fs = lv.wind_susceptibility, lv.fall_speed_scale
    return Population(count=int(lv.count), seed=int(shot.seed), species=rows,
                      wind_susceptibility=(wi.min, wi.max), fall_speed_scale=(fs.min, fs.max),
                      features=shot.features)


def _cards(shot, base_dir) -> Cards | None:
    """The cards of the shot's ``from_mesh`` emitters (None if it has none)."""
    from leafpipe.errors import InputError
    from leafpipe.scene.asset import AssetReadError, emitter_asset

    rows = []
    for i, e in enumerate(shot.emitters):
        if e.from_mesh is not None:
            try:
                rows.append((i, emitter_asset(e.from_mesh, base_dir)))
            except AssetReadError as exc:
                raise InputError(f"emitters[{i}].from_mesh.file: {exc}") from None
    if not rows:
        return None
    cards = Cards(emitter=np.concatenate([np.full(a.card_count, i) for i, a in rows]),
                  centres=np.concatenate([a.centres for _, a in rows]),
                  frames=np.concatenate([a.frames for _, a in rows]),
                  sizes=np.concatenate([a.sizes for _, a in rows]))
    return card_subset(cards, int(shot.seed), int(shot.leaves.count))


def card_subset(cards: Cards, seed: int, count: int) -> Cards:
    """The cards that hold leaves: all of them, or with fewer leaves than cards (a light preview of
    a heavy asset) a uniform subset of ``count`` cards, kept in card order: those with the smallest
    keys of the stream ``sim.card_subset`` (a function of the seed and the card's index, so the
    same for every chunk and process)."""
    if count >= cards.count:
        return cards
    from leafpipe import backend, rng

    m = backend.current().module
    keys = np.asarray(rng.leaf_uniforms(seed, m.UInt32(np.arange(cards.count, dtype=np.uint32)),
                                        "sim.card_subset", 1)[0])
    keep = np.sort(np.argsort(keys, kind="stable")[:count])
    return Cards(emitter=cards.emitter[keep], centres=cards.centres[keep], frames=cards.frames[keep],
                 sizes=cards.sizes[keep])


def _emitters(shot, base_dir=None) -> Emitters:
    ems, pre = shot.emitters, float(shot.simulation.preroll_s)
    fractions = tuple(float(x.release.fraction) for x in ems)
    zero = (0.0, 0.0, 0.0)
    cards = _cards(shot, base_dir)
    return Emitters(weights=tuple(x.weight for x in ems),
                    centres=tuple(zero if x.center is None else tuple(x.center) for x in ems),
                    radii=tuple(zero if x.radii is None else tuple(x.radii) for x in ems),
                    windows=tuple((x.release.start_s + pre, x.release.end_s + pre) for x in ems),
                    fractions=fractions if min(fractions) < 1.0 else (),
                    profiles=tuple(x.release.profile for x in ems),
                    sway=tuple(x.release.prerelease_sway_m for x in ems), cards=cards,
                    ellipsoids=None if cards is None else tuple(i for i, x in enumerate(ems) if x.from_mesh is None),
                    species_weights=_species_weights(shot))


def _species_weights(shot) -> tuple[tuple[float, ...], ...]:
    """Per emitter, the leaves.species weights it draws from (its ``species`` only); () when no
    emitter restricts them."""
    spc = shot.leaves.species
    if all(e.species is None for e in shot.emitters):
        return ()
    return tuple(tuple(float(s.weight) if e.species is None or s.name in e.species else 0.0 for s in spc)
                 for e in shot.emitters)


def sim_inputs(shot, base_dir=None) -> SimInputs:
    """The simulation's parts of a validated :class:`leafpipe.config.Shot`.

    Args:
        shot: the validated shot.
        base_dir: the directory ``emitters[].from_mesh.file`` paths are relative to (the shot
            file's; default the current directory).

    Returns:
        :class:`SimInputs`: population, emitters, wind, clock and ground, frozen.
    """
    from leafpipe.scene.terrain import floor_of, terrain_mesh

    w, g, sim = shot.wind, shot.wind.gust, shot.simulation
    pre = float(sim.preroll_s)       # shot times (first frame = 0) -> simulation times (start = 0)
    wind = WindParams(direction=tuple(w.direction), strength=float(w.strength), base_speed=float(w.base_speed_mps),
                      gust_amplitude=float(g.amplitude), gust_frequency_hz=g.frequency_hz,
                      gust_wavelength_m=g.wavelength_m, wavelength_m=float(w.wavelength_m),
                      response_time=float(w.response_time_s),
                      keys=tuple((float(k.time_s) + pre, float(k.speed), float(k.strength),
                                  None if k.direction is None else tuple(float(c) for c in k.direction))
                                 for k in w.keys))
    clock = Clock(dt=float(sim.dt_s), wind_dt=float(sim.wind_dt_s), preroll=pre)
    # the analytic plane at the terrain's lowest point (ground.height without one); the terrain's
    # collider catches the leaves above it
    terrain = terrain_mesh(shot, base_dir)       # read once: the plane at its lowest point, and the heights
    ground = Ground(height=floor_of(shot, terrain), settle_time=float(shot.ground.settle_time_s), terrain=terrain)
    return SimInputs(population=_population(shot), emitters=_emitters(shot, base_dir), wind=wind, clock=clock,
                     ground=ground, collision=_collision(shot, base_dir))


def _collision(shot, base_dir) -> Collision | None:
    """The shot's colliders and collision settings (None: collision.enabled is false or the shot
    has nothing to collide with). Set meshes are read through Mitsuba (the backend's variant)."""
    from leafpipe.scene.colliders import shot_colliders

    c = shot.collision
    if not c.enabled:
        return None
    cols = shot_colliders(shot, base_dir)     # AssetError (exit 2) for a missing or unreadable mesh
    if not cols:
        return None
    return Collision(colliders=cols, rest_slope_deg=float(c.rest_slope_deg), friction=float(c.friction))
