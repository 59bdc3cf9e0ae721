"""Motion targets of issue 12, checked at small leaf counts with ``leafpipe bench motion``'s own
functions on simulated output arrays (what ``leafpipe simulate`` writes): stage-switch continuity,
release from rest, accelerations, and wind that carries (downwind, never compressive).

Thresholds are the issue's targets; the leaf counts are small, so each is a sample of the figure
the 6000-leaf benchmark reports (docs/motion-model.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import SCENES

LEAVES, SECONDS = 2000, 8.0       # 400 leaves sampled the edge-on share at 18 % where 2000 and the 6000-leaf bench give 13-14 %


def _arrays(shot: str, extra=()):
    from leafpipe.bench.motion import CALM, simulate_arrays
    from leafpipe.config.loader import load_shot

    from leafpipe.bench import every_leaf_falls

    over = [f"leaves.count={LEAVES}", *extra]
    over += every_leaf_falls(load_shot(SCENES / shot, over, workload="simulate").shot)   # as bench motion runs it
    windy = load_shot(SCENES / shot, over, workload="simulate")
    calm = load_shot(SCENES / shot, over + list(CALM), workload="simulate")
    return (simulate_arrays(windy.shot, windy.path.parent, SECONDS),
            simulate_arrays(calm.shot, calm.path.parent, SECONDS), float(windy.shot.frames.rate))


@pytest.fixture(scope="module", params=["default.yaml", "windy_birch.yaml"])
def runs(request, backend_name):
    return _arrays(request.param)


@pytest.mark.slow
def test_switches_and_release_are_continuous(runs):
    """No one-frame speed change above 1 m/s at a stage switch (velocity blended over the window);
    a released leaf starts from rest (median first-frame speed <= 0.5 m/s)."""
    from leafpipe.bench.motion import _masks, switch_and_release

    a, _, fps = runs
    released, air, _, _ = _masks(a)
    sw = switch_and_release(a, released, air, fps)
    assert sw["switch_speed_jump"]["max"] is not None
    assert sw["switch_speed_jump"]["max"] <= 1.0
    assert sw["release_speed"]["p50"] <= 0.5


@pytest.mark.slow
def test_accelerations_stay_physical(runs):
    """|a| <= 1.5 g in 99 % of in-air frames; no one-frame speed change above 1 m/s in the air."""
    from leafpipe.bench.motion import G, _masks, frame_kinematics

    a, _, fps = runs
    _, air, _, _ = _masks(a)
    k = frame_kinematics(a, air, fps)
    acc = k["acc"][k["a_ok"]]
    assert acc.size > 1000
    assert np.percentile(acc, 99) <= 1.5 * G
    assert acc.max() / fps <= 1.0


@pytest.mark.slow
def test_wind_carries_downwind_without_squeezing(runs):
    """At most 5 % of in-air frames upwind of the same leaves in calm air, and the airborne
    along-wind spread at least 0.9 of the calm run's."""
    from leafpipe.bench.motion import _masks, wind_figures

    a, c, _ = runs
    _, air, _, _ = _masks(a)
    w = wind_figures(a, c, air)
    assert w["upwind_share"] <= 0.05
    assert w["spread_ratio"] >= 0.9
    assert w["downwind_offset_m"]["p50"] > 0.0


@pytest.mark.slow
def test_orientation_lives_and_stays_face_down(runs):
    """At most 20 % of in-air frames nearly frozen (< 0.1 rad/s, from the output orientations);
    apart from tumbling (PT), at most 15 % of in-air frames more than 60 degrees from broadside."""
    from leafpipe.bench.motion import EDGE_DEG, FROZEN_RAD_S, _masks, frame_kinematics

    a, _, fps = runs
    _, air, _, label = _masks(a)
    k = frame_kinematics(a, air, fps)
    ok = k["r_ok"]
    assert ok.sum() > 1000
    assert (k["rate"][ok] < FROZEN_RAD_S).mean() <= 0.20
    not_pt = ok & (label != 1)
    assert (k["tilt"][not_pt] > EDGE_DEG).mean() <= 0.15


# ------------------------------------------------------------------------------------ wind direction keys
TURN_KEYS = [{"time_s": 2.5, "direction": [1.0, 0.0, 0.0]}, {"time_s": 3.5, "direction": [0.0, 0.0, 1.0]}]


def _turn_shot(tmp_path):
    """A shot whose wind turns from +X to +Z between 2.5 s and 3.5 s (keys; speed and strength held)."""
    import json

    raw = {"version": 1, "name": "turn", "seed": 5, "frames": {"start": 1, "end": 168, "fps": 24},
           "leaves": {"count": 300, "species": [{"name": "birch", "size_m": [0.05, 0.07], "colours": ["#e6c23a"]}]},
           "emitters": [{"name": "a", "center": [0.0, 7.0, 0.0], "radii": [1.0, 0.5, 1.0],
                         "release": {"start_s": 0.0, "end_s": 0.5}}],
           "wind": {"strength": 0.3, "base_speed_mps": 1.5, "direction": [1.0, 0.0, 0.0], "keys": TURN_KEYS}}
    path = tmp_path / "turn.yaml"
    path.write_text(json.dumps(raw))
    return path


def test_direction_keys_turn_the_shortest_way(backend_name):
    """Between keys at 170 and -170 degrees the wind passes through 180 (not 0), at the smoothstep
    midpoint exactly; before the first key and after the last it holds."""
    import drjit as dr

    from leafpipe import backend
    from leafpipe.sim.params import key_angles
    from leafpipe.sim.wind import wind_direction

    class P:                                  # the only SimParams fields wind_direction reads
        wind_dir = (1.0, 0.0)
        wind_keys = key_angles([(1.0, 1.0, 1.0, (math.cos(math.radians(170)), 0.0, math.sin(math.radians(170)))),
                                (3.0, 1.0, 1.0, (math.cos(math.radians(-170)), 0.0, math.sin(math.radians(-170))))],
                               0.0)

    m = backend.current().module
    dx, dz = wind_direction(P, m.Float([0.0, 2.0, 2.5, 9.0]))
    ang = np.degrees(np.arctan2(np.asarray(dz), np.asarray(dx)))
    # smoothstep(0.75) = 0.84375 of the 20-degree turn from 170 towards 190
    np.testing.assert_allclose(np.mod(ang, 360), [170.0, 180.0, 170.0 + 20 * 0.84375, 190.0], atol=1e-4)
    assert dr.width(dx) == 4


def test_direction_keys_simulate_in_chunks_bit_for_bit(tmp_path, backend_name):
    """``leafpipe simulate --frames`` in two calls (the second starts cold at frame 41, inside the
    turn's run-up) gives the bits of one call over the whole range."""
    from leafpipe.cli import main

    shot = _turn_shot(tmp_path)
    outs = {}
    for name, spec in (("all", "1:96"), ("a", "1:40"), ("b", "41:96")):
        outs[name] = tmp_path / f"{name}.npz"
        assert main(["simulate", str(shot), "--frames", spec, "-o", str(outs[name]), "--backend", backend_name]) == 0
    one, a, b = (np.load(outs[k]) for k in ("all", "a", "b"))
    for key in ("positions", "orientations", "velocities", "angular_velocities", "landed"):
        assert np.array_equal(one[key], np.concatenate([a[key], b[key]])), key
    assert np.array_equal(one["frames"], np.arange(1, 97))


def test_drift_follows_the_keyed_direction(tmp_path, backend_name):
    """The leaves' drift velocity (windy less calm output velocity, same leaves in the air) points
    along the keyed direction before the turn (+X, 0 deg) and after it (+Z, 90 deg), within 15 deg."""
    from leafpipe.bench.motion import CALM, _masks, simulate_arrays
    from leafpipe.config.loader import load_shot

    shot = _turn_shot(tmp_path)
    windy = load_shot(shot, [], workload="simulate")
    calm = load_shot(shot, list(CALM), workload="simulate")
    a = simulate_arrays(windy.shot, windy.path.parent, 7.0)
    c = simulate_arrays(calm.shot, calm.path.parent, 7.0)
    _, air, _, _ = _masks(a)
    both = air & ~c["landed"]
    dv = a["velocities"].astype(np.float64) - c["velocities"].astype(np.float64)
    for (t0, t1), expect in (((1.5, 2.5), 0.0), ((4.5, 6.0), 90.0)):
        sel = both & ((a["t"] >= t0) & (a["t"] < t1))[:, None]
        assert sel.sum() > 1000
        mean = dv[sel].mean(0)
        ang = math.degrees(math.atan2(mean[2], mean[0]))
        assert abs(ang - expect) <= 15.0, (t0, t1, ang)
        assert math.hypot(mean[0], mean[2]) > 0.5              # W_I V_W ~ 1.5 m/s carries them
