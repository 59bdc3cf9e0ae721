"""simulation.preroll_s: the simulation starts preroll_s before the shot's first frame, so the leaves
released before it lie on the ground from frame 1; shot times (release windows, wind keys) stay
measured from the first frame and may go down to -preroll_s."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import MINIMAL_SHOT
from leafpipe.config import validate_dict

P = 8.0


def make_shot(preroll=P, window=(-8.0, -2.0), start=1001, count=1500, wind=None, keys=()):
    raw = {
        "version": 1, "name": "preroll", "seed": 41, "frames": {"start": start, "end": 1060, "fps": 24},
        "leaves": {"count": count},
        "simulation": {"preroll_s": preroll},
        "emitters": [{"name": "a", "center": [0.0, 3.0, 0.0], "radii": [1.2, 0.6, 1.2],
                      "release": {"start_s": window[0], "end_s": window[1]}}],
        "wind": {**(wind or {"strength": 0.6, "base_speed_mps": 0.3, "gust": {"amplitude": 0.4}}),
                 "keys": [dict(k) for k in keys]},
    }
    return validate_dict(raw, file="<test>")


def sim_of(shot):
    from leafpipe.sim import LeafSim

    return LeafSim(shot)


def fall_times(sim) -> np.ndarray:
    """Each leaf's fall time expected from the model's descent speeds (simulation order): its drop
    (canopy height less half its size above the ground) over fall_scale x the duration-weighted mean
    descent speed of the dataset records its stages play (docs/motion-model.md), not the landing search."""
    r = sim.reference_inputs()
    drop = np.maximum(r["anchor"][:, 1] - sim.shot.ground.height - 0.5 * r["size"].max(1), 0.05)
    u = np.asarray(sim.dataset.mean_descent, np.float64)[r["labels"], r["variants"]]
    return drop / (r["fall_scale"] * (r["durations"] * u).sum(1))


def test_carpet_at_the_first_frame(backend_name):
    sim = sim_of(make_shot())
    assert sim.time_of(1001) == P
    s = sim.to_numpy(sim.state_at(1001), order="sim")
    rel = sim.reference_inputs()["release_time"]
    assert np.all((rel >= 0.0) & (rel <= 6.0 + 1e-6))         # window [-8, -2] s on the simulation clock
    fall = fall_times(sim)
    land_at = rel + fall
    # The primitives' descent varies around its mean; measured: actual / expected fall 0.93..1.14
    # (p0..p99). Leaves the trunk pushed (10 %: gliding falls reach it) slide down it at 0.7 of
    # their speed (collision.friction): the contact rule, not the model's descent; left out.
    free = np.all(sim.contact_numpy(order="sim")["push"] == 0, axis=1)
    sure, never = free & (rel + 1.1 * fall <= P), free & (rel + 0.9 * fall > P)
    assert sure.sum() > 0.6 * free.sum()                       # the expectation: a carpet
    assert s["landed"][sure].all()
    assert not s["landed"][never].any()
    expected = (land_at <= P).mean()
    assert abs(s["landed"].mean() - expected) < 0.03, (s["landed"].mean(), expected)
    on_ground = s["positions"][s["landed"], 1] < sim.shot.ground.height + 0.1
    assert on_ground.all() and np.all(s["landing_time"][s["landed"]] <= P)


def test_first_frame_equals_a_shot_started_earlier(backend_name):
    """Preroll 8 s with window [-8, -2] and keys at -8/-4 s against no preroll with frames starting
    8 s (192 frames) earlier, window [0, 6] and keys at 0/4 s: the same simulation time for every
    frame. Eq. (6) runs on shot time, so the route is the same only for a steady wind."""
    steady = {"strength": 0.0, "base_speed_mps": 0.4}
    a = sim_of(make_shot(wind=steady, keys=[{"time_s": -8.0, "speed": 0.5}, {"time_s": -4.0, "speed": 2.0}]))
    b = sim_of(make_shot(preroll=0.0, window=(0.0, 6.0), start=1001 - 192, wind=steady,
                         keys=[{"time_s": 0.0, "speed": 0.5}, {"time_s": 4.0, "speed": 2.0}]))
    assert np.array_equal(a.schedule()["release_time"], b.schedule()["release_time"])
    for frame, off in ((1001, 0.0), (1007, 0.25), (1030, -0.4)):
        assert a.time_of(frame, off) == b.time_of(frame, off)
        sa, sb = a.to_numpy(a.state_at(frame, off)), b.to_numpy(b.state_at(frame, off))
        for k in sa:
            assert np.array_equal(sa[k], sb[k]), (frame, off, k)


def test_chunk_start_equals_whole_run(backend_name):
    """A farm chunk starting at frame 1040 (a fresh simulation) against the whole run 1001..1045, with
    a preroll off the wind grid (4.01 s: long enough for the first leaves, falling 2.4-3.6 m at
    0.6-0.9 m/s, to land before the first frame), gusts and a key before the first frame."""
    shot = make_shot(preroll=4.01, window=(-4.0, 1.0), count=400,
                     keys=[{"time_s": -2.0, "speed": 0.6, "direction": [1.0, 0.0, 0.4]}, {"time_s": 1.0}])
    whole = sim_of(shot)
    seq = {}
    for f in range(1001, 1046):
        seq[(f, 0.0)] = whole.to_numpy(whole.state_at(f))
        if f >= 1040:
            seq[(f, 0.25)] = whole.to_numpy(whole.state_at(f, 0.25))
    chunk = sim_of(shot)
    for f in range(1040, 1046):
        for off in (0.0, 0.25):
            got = chunk.to_numpy(chunk.state_at(f, off))
            for k in got:
                assert np.array_equal(got[k], seq[(f, off)][k]), (f, off, k)
    assert seq[(1001, 0.0)]["landed"].any() and not seq[(1001, 0.0)]["landed"].all()


def test_wind_is_a_function_of_shot_time(backend_name):
    """The wind a shot sees does not depend on its preroll, and is defined before the first frame
    (keys and gust phases): two prerolls, the same keys, the same wind at the same shot time."""
    from leafpipe import backend
    from leafpipe.sim.wind import wind_direction, wind_speed

    m = backend.current().module
    keys = [{"time_s": -3.0, "speed": 0.5, "direction": [0.0, 0.0, 1.0]}, {"time_s": 0.5, "speed": 1.5}]
    wind = {"strength": 1.0, "base_speed_mps": 0.6, "gust": {"amplitude": 0.5}}
    t = np.linspace(-3.5, 2.0, 23)
    xs = np.linspace(-2.0, 3.0, 23)
    got = []
    for pre in (3.5, 9.25):
        p = sim_of(make_shot(preroll=pre, window=(-3.0, 0.0), count=8, wind=wind, keys=keys)).params
        tau = m.Float(t + pre)
        v = np.asarray(wind_speed(p, tau, m.Float(xs)))
        d = [np.asarray(c) for c in wind_direction(p, tau)]
        assert np.all(np.isfinite(v)) and np.all(v > 0)
        got.append((v, d))
    (v0, d0), (v1, d1) = got
    # float32 simulation times t + P: ~1e-6 s apart, the wind changes < 10 m/s^2 -> 1e-4 m/s.
    np.testing.assert_allclose(v0, v1, rtol=0, atol=1e-4)
    np.testing.assert_allclose(d0, d1, rtol=0, atol=1e-5)
    assert abs(d0[1][0] - 1.0) < 1e-6                      # before the first key: held (towards +Z)


@pytest.mark.parametrize("field,line", [("emitters.0.release.start_s=-2.5", "emitters[0].release.start_s"),
                                        ("wind.keys=[{time_s: -3}]", "wind.keys[0].time_s")])
def test_times_before_the_preroll_are_refused(shot_file, capsys, field, line):
    from leafpipe.cli import main

    p = shot_file(MINIMAL_SHOT + "simulation: {preroll_s: 2}\n")
    assert main(["validate", str(p), "-D", field]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and line in err[0] and "preroll_s" in err[0], err


def test_times_before_the_preroll_are_located(shot_file, capsys):
    from leafpipe.cli import main

    p = shot_file(MINIMAL_SHOT.replace("radii: [1, 0.5, 1]}", "radii: [1, 0.5, 1],\n     release: {start_s: -1}}"))
    assert main(["validate", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{p}:9:" in err[0] and "emitters[0].release.start_s" in err[0], err


def test_usd_cache_covers_only_the_shot(shot_file, tmp_path, capsys, llvm):
    from pxr import Usd

    from leafpipe.cli import main

    released = "radii: [1, 0.5, 1],\n     release: {start_s: -3, end_s: 1}}"
    p = shot_file(MINIMAL_SHOT.replace("radii: [1, 0.5, 1]}", released) + "simulation: {preroll_s: 3}\n")
    assert main(["cache", str(p), "--out", str(tmp_path / "c")]) == 0
    capsys.readouterr()
    stage = Usd.Stage.Open(str(tmp_path / "c" / "tiny.usdc"))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1.0, 4.0)
