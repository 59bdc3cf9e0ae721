"""Simulation tests whose expectations come from the shot's YAML numbers and closed forms, not from
the code's own parameters: the wind drift (Eq. (7) with drag) from `leafpipe simulate`'s states,
and leaves resting on the ground within the rest lift, on both sides.
"""

from __future__ import annotations

import numpy as np

from leafpipe.cli import main

# Wind along (3, 0, 4) / 5 at 1.5 m/s, no fluctuation (strength 0, no gusts), W_I = 0.8 for every
# leaf, drag time constant 0.3 s; leaves released in [0, 0.5] s from 60 m (seconds of free fall).
BASE, W_I, TAU, DIRECTION = 1.5, 0.8, 0.3, (0.6, 0.8)
WIND_SHOT = f"""\
version: 1
name: drift
seed: 5
frames: {{start: 1, end: 200, fps: 24}}
leaves:
  count: 40
  wind_susceptibility: {{min: {W_I}, max: {W_I}}}
emitters:
  - {{name: a, center: [0, 60, 0], radii: [1, 0.5, 1], release: {{start_s: 0.0, end_s: 0.5}}}}
wind:
  strength: 0.0
  base_speed_mps: {BASE}
  direction: [3.0, 0.0, 4.0]
  response_time_s: {TAU}
  gust: {{amplitude: 0.0}}
collision: {{enabled: false}}   # the drift alone: the canopy's trunk would deflect leaves (test_collide.py)
"""


def _simulate(tmp_path, shot, name, frames, *defines):
    out = tmp_path / f"{name}.npz"
    argv = ["simulate", str(shot), "--frames", frames, "-o", str(out)]
    for d in defines:
        argv += ["-D", d]
    assert main(argv) == 0
    return np.load(out)


def test_descent_drift_is_the_shots_wind(tmp_path, llvm):
    """`leafpipe simulate` of a shot with a steady wind, less the same shot calm (same leaves, same
    primitive motion): the difference is the wind drift alone. With no fluctuation V_W is the YAML's
    base_speed_mps, so du/dt = (W_I V_W d - u) / tau from u = 0 at the release gives
    u(t) = W_I V_W (1 - exp(-(t - t_rel) / tau)) d: after 2.5 s in the air (t >= 3 s, releases by
    0.5 s) exp(-2.5 / 0.3) = 2.4e-4, so the drift velocity is 0.8 x 1.5 = 1.2 m/s along (0.6, 0.8)
    within 1e-3 relative, and the drift over 1 s is 1.2 m (less tau du, 1e-4 m)."""
    shot = tmp_path / "drift.yaml"
    shot.write_text(WIND_SHOT)
    frames = "73:97"                                       # t = 3 s .. 4 s after the first frame
    windy = _simulate(tmp_path, shot, "windy", frames)
    calm = _simulate(tmp_path, shot, "calm", frames, "wind.base_speed_mps=0")
    assert list(windy["frames"]) == list(range(73, 98))
    assert not windy["landed"].any() and not calm["landed"].any()
    assert np.array_equal(windy["leaf_id"], calm["leaf_id"])
    d = np.array([DIRECTION[0], 0.0, DIRECTION[1]])
    side = np.array([-DIRECTION[1], 0.0, DIRECTION[0]])
    dv = windy["velocities"].astype(np.float64) - calm["velocities"].astype(np.float64)    # (F, N, 3)
    expect = W_I * BASE
    np.testing.assert_allclose(dv @ d, expect, rtol=1e-3)
    assert np.abs(dv @ side).max() < 1e-4 and np.abs(dv[..., 1]).max() < 1e-4          # only along the wind
    dp = windy["positions"].astype(np.float64) - calm["positions"].astype(np.float64)
    drift = (dp[-1] - dp[0]) @ d                                                        # over 1 s
    np.testing.assert_allclose(drift, expect * 1.0, rtol=1e-3)


# ----------------------------------------------------------------------------------------- ground
GROUND = 0.3
# The rest lift: a landed leaf's lowest corner rests 0.5-2.5 mm above the ground (per leaf, so
# leaves of a carpet do not z-fight; docs/motion-model.md, sim/contact.py "kept lift above the
# ground"). A flat leaf has all four corners at that height; 3 mm bounds it with float32 slack.
REST_MAX = 3e-3


def _carpet_shot():
    from leafpipe.config import validate_dict

    raw = {"version": 1, "name": "carpet", "seed": 41, "frames": {"start": 1001, "end": 1060, "fps": 24},
           "leaves": {"count": 400}, "simulation": {"preroll_s": 8.0},
           "ground": {"height": GROUND, "settle_time_s": 0.35},
           "emitters": [{"name": "a", "center": [0.0, 2.5, 0.0], "radii": [1.2, 0.5, 1.2],
                         "release": {"start_s": -8.0, "end_s": -4.0}}],
           "wind": {"strength": 0.6, "base_speed_mps": 0.3}}
    return validate_dict(raw, file="<test>")


def _corners(sim, state):
    """(N, 4, 3) quad corners of every leaf, simulation order (4 vertices a leaf, as rendered)."""
    q = sim.quads(state, normals=False)
    return np.asarray(q.vertex_positions, np.float64).reshape(-1, 4, 3)


def test_carpet_rests_on_the_ground_on_both_sides(llvm):
    """A pre-roll lays a carpet before the first frame: every leaf that landed and settled (landing
    time + settle_time_s before the frame) lies flat with all four corners between the ground and
    REST_MAX above it, none below; a leaf still settling has its lowest corner there too. A leaf
    1 cm under the ground, or 1 cm above it, fails."""
    from leafpipe.sim import LeafSim

    shot = _carpet_shot()
    sim = LeafSim(shot)
    for frame in (1001, 1030):
        st = sim.state_at(frame)
        host = sim.to_numpy(st, order="sim")
        t = sim.time_of(frame)
        y = _corners(sim, st)[..., 1] - GROUND
        landed = host["landed"]
        settled = landed & (host["landing_time"] + 0.35 < t - 1e-3)
        assert settled.sum() > 200, settled.sum()                  # a carpet: most of 400 leaves
        assert y[settled].min() >= 0.0, y[settled].min()            # none below the ground
        assert y[settled].max() <= REST_MAX, y[settled].max()       # flat on it, not floating
        low = y[landed].min(axis=1)
        assert low.min() >= 0.0 and low.max() <= REST_MAX, (low.min(), low.max())
        assert y[~landed].min(initial=0.0) >= -1e-6               # in the air: above the ground
