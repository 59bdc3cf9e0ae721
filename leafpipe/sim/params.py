"""Shot-wide constants of the simulation kernels (:class:`SimParams`), from the shot's parts."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from leafpipe.sim.inputs import Clock, Ground, WindParams

# The gust harmonics of Eq. (6)'s fluctuation (their amplitude shares are :data:`.wind.GUST_WEIGHT`).
GUST_FREQ = (1.0, 1.618, 2.618)      # frequency multipliers of wind.gust.frequency_hz
GUST_WAVE = (1.0, 0.618, 0.382)      # wavelength multipliers of wind.gust.wavelength_m


@dataclass(frozen=True)
class SimParams:
    """Shot-wide constants baked into the kernels as literals (same shot -> same kernel)."""

    dt: float                            # contact grid step (simulation.dt_s)
    rate_hz: float
    n_samples: int
    wind_dir: tuple[float, float]        # horizontal unit (x, z)
    wind_strength: float                 # F_W
    wind_base: float                     # Eq. (6) constant (0.5 in the paper)
    gust_amp: float
    gust_omega: tuple[float, ...] = field(default=())   # rad/s per harmonic
    gust_k: tuple[float, ...] = field(default=())       # rad/m per harmonic
    gust_phase: tuple[float, ...] = field(default=())   # rad per harmonic (from the shot seed)
    ground: float = 0.0
    settle_time: float = 0.35
    wind_dt: float = 1.0 / 24.0          # wind-drift grid step (simulation.wind_dt_s)
    wind_k: float = 2 * math.pi / 4.0    # rad/m: Eq. (6) spatial argument 2 pi s / wavelength_m
    response_time: float = 0.3           # drag time constant of the drift velocity, s
    wind_keys: tuple = ()                # ((time_s, speed, strength, angle), ...): multipliers and the
    #                                      horizontal direction's angle atan2(z, x), unwrapped key to key
    preroll: float = 0.0                 # simulation time of the shot's first frame: Eq. (6) reads shot time
    release_turn: bool = False           # leaves on from_mesh cards: the fall starts from the flight
    #                                      orientation and the release turns them from the card to it
    collide: Any = None                  # :class:`.collide.CollideParams` where the shot has colliders

    @staticmethod
    def build(wind: WindParams, clock: Clock, ground: Ground, dataset,
              gust_phases=(0.0, 0.0, 0.0), release_turn: bool = False) -> "SimParams":
        """The kernels' constants of a shot.

        Args:
            wind: the shot's wind (direction projected to the horizontal and normalised here).
            clock: contact and wind grid steps.
            ground: ground height and settle time.
            dataset: the motion dataset (``rate_hz``, ``samples`` (6, V, S, 4)).
            gust_phases: phase (rad) of each gust harmonic.
            release_turn: the shot has leaves on from_mesh cards (:func:`.pose.release_turn`).
        """
        dx, dz = float(wind.direction[0]), float(wind.direction[2])
        norm = math.hypot(dx, dz)
        return SimParams(
            dt=clock.dt,
            rate_hz=float(dataset.rate_hz), n_samples=int(dataset.samples.shape[2]),
            wind_dir=(dx / norm, dz / norm), wind_strength=wind.strength,
            wind_base=wind.base_speed, gust_amp=wind.gust_amplitude,
            gust_omega=tuple(2 * math.pi * wind.gust_frequency_hz * f for f in GUST_FREQ),
            gust_k=tuple(2 * math.pi / (wind.gust_wavelength_m * f) for f in GUST_WAVE),
            gust_phase=tuple(float(p) for p in gust_phases),
            ground=ground.height, settle_time=ground.settle_time, wind_dt=clock.wind_dt,
            wind_k=2 * math.pi / wind.wavelength_m, response_time=wind.response_time,
            wind_keys=key_angles(wind.keys, math.atan2(dz, dx)), preroll=clock.preroll,
            release_turn=bool(release_turn))


def key_angles(keys, base_angle: float) -> tuple:
    """Wind keys ``(time_s, speed, strength, direction or None)`` as ``(time_s, speed, strength,
    angle)``: the horizontal direction's angle atan2(z, x) (``base_angle``, wind.direction's, where
    a key has none), each key's within pi of the previous one's, so that interpolating the angles
    turns the wind the shortest way round."""
    out, prev = [], None
    for t, sp, st, d in keys:
        a = base_angle if d is None else math.atan2(float(d[2]), float(d[0]))
        if prev is not None:
            a = prev + math.remainder(a - prev, 2 * math.pi)
        out.append((t, sp, st, a))
        prev = a
    return tuple(out)
