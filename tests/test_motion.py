"""Motion targets of issue 12, checked at small leaf counts with ``leafpipe bench motion``'s own
functions on simulated output arrays (what ``leafpipe simulate`` writes): stage-switch continuity,
release from rest, accelerations, and wind that carries (downwind, never compressive).

Thresholds are the issue's targets; the leaf counts are small, so each is a sample of the figure
the 6000-leaf benchmark reports (docs/motion-model.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from conftest import SCENES

LEAVES, SECONDS = 400, 8.0


def _arrays(shot: str, extra=()):
    from leafpipe.bench.motion import CALM, simulate_arrays
    from leafpipe.config.loader import load_shot

    over = [f"leaves.count={LEAVES}", *extra]
    windy = load_shot(SCENES / shot, over, workload="simulate")
    calm = load_shot(SCENES / shot, over + list(CALM), workload="simulate")
    return (simulate_arrays(windy.shot, windy.path.parent, SECONDS),
            simulate_arrays(calm.shot, calm.path.parent, SECONDS), float(windy.shot.frames.rate))


@pytest.fixture(scope="module", params=["default.yaml", "windy_birch.yaml"])
def runs(request, llvm):
    return _arrays(request.param)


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
