"""emitters[].release.fraction: the share of an emitter's leaves that fall; the rest stay on the tree,
swaying, all shot long (never released, never landed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from leafpipe.config import validate_dict

SWAY_HZ = 0.8          # the prerelease sway of docs/motion-model.md: horizontal at 0.8 Hz, vertical 0.3 x
N = 4000


def make_shot(fractions=(0.3, 0.8), count=N, **extra):
    raw = {
        "version": 1, "name": "fraction", "seed": 23, "frames": {"start": 1, "end": 48, "fps": 24},
        "leaves": {"count": count},
        "emitters": [{"name": "a", "center": [0.0, 3.0, 0.0], "radii": [1.0, 0.6, 1.0],
                      "release": {"start_s": 0.0, "end_s": 0.5, "fraction": fractions[0],
                                  "prerelease_sway_m": 0.02}},
                     {"name": "b", "center": [4.0, 2.5, 1.0], "radii": [0.8, 0.5, 0.8],
                      "release": {"start_s": 0.1, "end_s": 0.4, "fraction": fractions[1]}}],
        "wind": {"strength": 0.6, "base_speed_mps": 0.3},
        **extra,
    }
    return validate_dict(raw, file="<test>")


@pytest.fixture(scope="module")
def sim(backend_name):
    from leafpipe.sim import LeafSim

    return LeafSim(make_shot())


def test_share_released_is_the_fraction(sim):
    rel = np.asarray(sim.cons.release_time)
    em = np.asarray(sim.cons.emitter)
    for e, f in enumerate((0.3, 0.8)):
        sel = em == e
        share = np.isfinite(rel[sel]).mean()
        sigma = math.sqrt(f * (1 - f) / sel.sum())          # binomial standard error
        assert abs(share - f) < 4 * sigma, (e, share, f, sigma)   # 4 sigma: p ~ 6e-5 of a false alarm
        window = (0.0, 0.5) if e == 0 else (0.1, 0.4)
        fin = rel[sel][np.isfinite(rel[sel])]
        assert fin.min() >= window[0] and fin.max() <= window[1] + 1e-6


def test_kept_leaves_sway_at_their_anchor_and_never_land(sim):
    ref = sim.reference_inputs()                             # per-leaf constants, simulation order
    kept = ~np.isfinite(ref["release_time"])
    assert kept.sum() > 1000
    amp, anchor = ref["sway_amp"][kept], ref["anchor"][kept]
    w = 2 * math.pi * SWAY_HZ
    for t in (sim.time_of(48), sim.time_of(48, 0.4), 60.0):   # end of the shot, a sub-frame, long after
        s = sim.to_numpy(sim.state_at_time(t), order="sim")
        assert not s["landed"][kept].any() and np.all(np.isinf(s["landing_time"][kept]))
        d = s["positions"][kept] - anchor
        # Horizontal sway along the wind (x here), vertical bob 0.3 amp: |offset| <= amp (+ float32).
        assert np.all(np.abs(d[:, 0]) <= amp + 1e-5) and np.all(np.abs(d[:, 2]) <= 1e-5)
        assert np.all(np.abs(d[:, 1]) <= 0.3 * amp + 1e-5)
        # Velocity: the sway's derivative, amplitude amp w horizontally, 0.6 amp w vertically; no spin.
        v = s["velocities"][kept]
        assert np.all(np.abs(v[:, 0]) <= amp * w + 1e-5) and np.all(np.abs(v[:, 1]) <= 0.6 * amp * w + 1e-5)
        assert np.abs(v[:, 0]).max() > 0.5 * amp.max() * w   # they do move
        assert np.all(s["angular_velocities"][kept] == 0.0)
        assert np.all(np.isfinite(s["orientations"][kept]))
    # The leaves that fall land as usual (3 m canopies, 60 s).
    assert s["landed"][~kept].mean() > 0.99


@pytest.mark.slow
def test_decision_is_per_leaf_not_per_chunk(sim):
    from leafpipe.sim import LeafSim

    ids = np.arange(7, N, 13, dtype=np.uint32)
    sub = LeafSim(make_shot(), leaf_ids=ids, order="id")
    full = sim.schedule()["release_time"]                    # by leaf id
    assert np.array_equal(np.isinf(np.asarray(sub.cons.release_time)), np.isinf(full[ids]))
    a = sub.to_numpy(sub.state_at(30))
    b = sim.to_numpy(sim.state_at(30))
    for k in a:
        assert np.array_equal(a[k], b[k][ids]), k


def test_fraction_zero_and_one(backend_name):
    from leafpipe.sim import LeafSim

    none = LeafSim(make_shot((0.0, 0.0), count=200))
    assert np.all(np.isinf(np.asarray(none.cons.release_time)))
    assert not none.to_numpy(none.state_at(48))["landed"].any()
    every = LeafSim(make_shot((1.0, 1.0), count=200))
    assert np.all(np.isfinite(np.asarray(every.cons.release_time)))


def test_validate_refuses_a_fraction_outside_0_1(tmp_path, capsys):
    from leafpipe.cli import main

    p = tmp_path / "shot.yaml"
    p.write_text("version: 1\nname: f\nemitters:\n  - name: a\n    center: [0, 4, 0]\n    radii: [1, 1, 1]\n"
                 "    release: {fraction: 1.5}\n")
    assert main(["validate", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{p}:7:" in err[0] and "emitters[0].release.fraction" in err[0], err
