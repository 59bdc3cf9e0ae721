"""Tests of leafpipe.sim: numpy reference agreement, Eq. (5) stage switching, descent speed, Eq. (6)
wind drift, ground contact, determinism (bit-for-bit on LLVM), canopy, leaf-count independence.

Tolerances are stated at each assertion: the Dr.Jit kernels run in float32, the numpy reference in
float64, so positions agree to ~1e-5 m over seconds of flight.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from leafpipe.config import validate_dict


def make_shot(**over):
    raw = {
        "version": 1, "name": "simtest", "seed": 11,
        "frames": {"start": 1, "end": 400, "fps": 24},
        "leaves": {"count": 64, "species": [
            {"name": "maple", "weight": 0.5, "size_m": [0.1, 0.1], "colours": ["#c4471b", "#e0921f"]},
            {"name": "birch", "weight": 0.5, "size_m": [0.05, 0.07], "colours": ["#e6c23a"]}]},
        "emitters": [{"name": "a", "center": [0.0, 4.0, 0.0], "radii": [1.0, 0.6, 1.0],
                      "release": {"start_s": 0.0, "end_s": 1.0}},
                     {"name": "b", "center": [5.0, 3.0, 2.0], "radii": [0.8, 0.8, 0.8], "weight": 0.5,
                      "release": {"start_s": 0.2, "end_s": 0.8, "profile": "ramp_up"}}],
        "wind": {"strength": 0.6, "base_speed_mps": 0.3, "direction": [1.0, 0.0, 0.5]},
        "collision": {"enabled": False},     # the motion model alone (the trunks collide: test_collide.py)
    }
    for k, v in over.items():
        node = raw
        parts = k.split("__")
        for p in parts[:-1]:
            node = node[int(p)] if p.isdigit() else node[p]
        node[parts[-1]] = v
    return validate_dict(raw, file="<test>")


@pytest.fixture(scope="module")
def dataset():
    from leafpipe.motion.dataset import load_dataset

    return load_dataset()


def sim_of(shot, dataset, **kw):
    from leafpipe.sim import LeafSim

    return LeafSim(shot, dataset, **kw)


def calm(**over):
    return make_shot(wind__strength=0.0, wind__base_speed_mps=0.0, **over)


# ------------------------------------------------------------------------------------ reference
def test_matches_numpy_reference(backend_name, dataset):
    from leafpipe.sim.reference import ReferenceSim

    sim = sim_of(make_shot(), dataset)
    ref = ReferenceSim(sim.reference_inputs(), sim.params, dataset.samples)
    landed_seen = 0
    for frame, off in ((13, 0.0), (49, 0.25), (49, 0.0), (200, -0.4)):
        a = sim.to_numpy(sim.state_at(frame, off), order="sim")
        b = ref.state_at_time(sim.time_of(frame, off))
        same = a["landed"] == b["landed"]
        assert same.mean() >= 0.95                       # landing within rounding of a step may differ
        # Measured float32 vs float64 (64 leaves, LLVM): positions <= 1.9e-6 m in the air, 6.9e-6 m
        # landed/resting (frame 200: 62 of 64 landed); 1 - |q.q_ref| <= 3e-7; angular velocity
        # <= 4e-4 rad/s (the heading's atan2 and the record's float32 slope). Tolerances ~10x.
        err = np.abs(a["positions"] - b["position"]).max(axis=1)
        air, rest = same & ~a["landed"], same & a["landed"]
        assert not air.any() or err[air].max() < 2e-5, (frame, off, err[air].max())
        assert not rest.any() or err[rest].max() < 7e-5, (frame, off, err[rest].max())
        dots = np.abs((a["orientations"] * b["orientation"]).sum(axis=1))[same]
        assert dots.min() > 1 - 3e-6
        w_err = np.abs(a["angular_velocities"] - b["angular_velocity"]).max(axis=1)[same]
        assert w_err.max() < 4e-3
        v_err = np.abs(a["velocities"] - b["velocity"]).max(axis=1)[same]
        assert v_err.max() < 1e-3
        landed_seen += int(rest.sum())
    assert landed_seen >= 32                             # resting leaves are compared too


def test_matches_numpy_reference_with_direction_keys(backend_name, dataset):
    """Wind keys that turn the wind (and change its speed) while the leaves fall: the 2-D drift
    agrees with the reference's to the same tolerances as above."""
    from leafpipe.sim.reference import ReferenceSim

    keys = [{"time_s": 0.5, "direction": [1.0, 0.0, 0.5]},
            {"time_s": 2.0, "speed": 2.0, "direction": [-0.3, 0.0, 1.0]},
            {"time_s": 3.0, "direction": [-1.0, 0.0, -0.2]}]
    sim = sim_of(make_shot(wind__keys=keys), dataset)
    ref = ReferenceSim(sim.reference_inputs(), sim.params, dataset.samples)
    for frame, off in ((30, 0.0), (61, 0.25), (90, -0.4)):
        a = sim.to_numpy(sim.state_at(frame, off), order="sim")
        b = ref.state_at_time(sim.time_of(frame, off))
        same = a["landed"] == b["landed"]
        assert same.mean() >= 0.95
        air = same & ~a["landed"]
        assert air.sum() >= 16
        err = np.abs(a["positions"] - b["position"]).max(axis=1)
        assert err[air].max() < 2e-5, (frame, off, err[air].max())
        v_err = np.abs(a["velocities"] - b["velocity"]).max(axis=1)[same]
        assert v_err.max() < 1e-3


# ------------------------------------------------------------------------------------ Eq. (5)
def test_stage_switches_at_cumulative_durations(backend_name, dataset):
    from leafpipe.sim import pose

    sim = sim_of(calm(), dataset)
    ri = sim.reference_inputs()
    # Each leaf's own fall (docs/motion-model.md): drop from its anchor to the ground (less half its
    # larger side) over fall_scale * sum_i T_i U_i, U_i = the record's mean descent (dataset card).
    u = dataset.mean_descent[ri["labels"], ri["variants"]]
    drop = ri["anchor"][:, 1] - 0.0 - 0.5 * ri["size"].max(1)
    fall = (drop / (ri["fall_scale"] * (ri["durations"] * u).sum(1)))[:, None]
    assert fall.min() > 0.5 and fall.max() < 30
    ends = np.asarray([np.asarray(e) for e in sim.traj.stage_end]).T        # (N, 4) seconds after release
    np.testing.assert_allclose(ends, np.cumsum(ri["durations"], 1)[:, :4] * fall, rtol=1e-5, atol=1e-5)
    m = sim._m

    # The record lookup picks stage i's record exactly when ts crosses the end of stage i-1.
    for i in range(4):
        e = ends[:, i]
        for eps, expect in ((-1e-4, i), (1e-4, i + 1)):
            ts = m.Float((e + eps).astype(np.float32))
            rec = pose.stage_record(sim.packed, sim.params, sim.n, ts)
            base = np.asarray(sim.traj.rec_base[expect])
            lab = np.asarray(sim.traj.labels[expect]); var = np.asarray(sim.traj.variants[expect])
            assert np.all(base == (lab * dataset.samples.shape[1] + var) * dataset.samples.shape[2])
            # value from the expected stage's record at its local position
            ph = ri["phases"][:, expect]
            start = 0.0 if expect == 0 else ends[:, expect - 1]
            from leafpipe.motion.dataset import sample

            want = sample(dataset, lab, var, (e + eps - start) / dataset.record_duration_s + ph)
            got = np.stack([np.asarray(rec[j]) for j in range(4)], 1)
            # float32 record position (~1e-3 samples) vs float64: 1e-2 of a sample's change
            assert np.all(np.abs(got - want) <= 2e-3 * (1 + np.abs(want))), np.abs(got - want).max()
    # Long after the planned fall, the leaf still plays its fifth stage's record.
    from leafpipe.motion.dataset import sample

    late = (3 * fall[:, 0]).astype(np.float32)
    rec = pose.stage_record(sim.packed, sim.params, sim.n, m.Float(late))
    got = np.stack([np.asarray(rec[j]) for j in range(4)], 1)
    want = sample(dataset, ri["labels"][:, 4], ri["variants"][:, 4],
                  (late - ends[:, 3]) / dataset.record_duration_s + ri["phases"][:, 4])
    assert np.all(np.abs(got - want) <= 2e-3 * (1 + np.abs(want))), np.abs(got - want).max()


# ------------------------------------------------------------------------------------ physics
def test_descent_speed_without_wind(backend_name, dataset):
    shot = calm(emitters__0__center=[0.0, 40.0, 0.0], emitters__1__center=[5.0, 40.0, 2.0],
                leaves__count=200)
    sim = sim_of(shot, dataset)
    rel = np.asarray(sim.cons.release_time)
    a = sim.to_numpy(sim.state_at(1 + 48), order="sim")        # t = 2 s
    b = sim.to_numpy(sim.state_at(1 + 48 + 96), order="sim")   # t = 6 s
    assert rel.max() < 2.0 and not b["landed"].any()
    speed = (a["positions"][:, 1] - b["positions"][:, 1]) / 4.0
    # Prediction: fall_scale times the time-weighted mean descent U of the records the leaf plays
    # between 2 s and 6 s (stage schedule from LeafSim.schedule, U from the dataset card).
    sch = {k: v[np.argsort(sim.leaf_ids)] if False else v for k, v in sim.schedule().items()}
    order = np.argsort(np.argsort(sim.leaf_ids))                  # id order -> sim order
    start = sch["stage_start"][order]
    stop = np.concatenate([start[:, 1:], np.full((sim.n, 1), np.inf)], 1)
    overlap = np.clip(np.minimum(stop, 6.0) - np.maximum(start, 2.0), 0, None)
    ri = sim.reference_inputs()
    u = dataset.mean_descent[ri["labels"], ri["variants"]]
    predict = ri["fall_scale"] * (overlap * u).sum(1) / 4.0
    # within 5 % (records' vertical oscillation over partial periods: A_y up to 0.6 U at 1.25 Hz is
    # up to A_y / (2 Omega) = 0.04 U s at each end of a 4 U s drop; and switch blends in progress)
    np.testing.assert_allclose(speed, predict, rtol=0.05)
    assert 0.5 <= speed.mean() <= 1.1, speed.mean()


def test_wind_drift_matches_eq6(backend_name, dataset):
    """Horizontal displacement with wind minus without wind == W_I * integral of Eq. (6) along the
    path, for the same leaves (same primitives)."""
    from leafpipe.sim.reference import wind_speed_np

    kw = dict(emitters__0__center=[0.0, 40.0, 0.0], emitters__1__center=[5.0, 40.0, 2.0],
              leaves__count=50, leaves__wind_susceptibility={"min": 1.0, "max": 1.0})
    windy = sim_of(make_shot(wind__strength=1.0, wind__base_speed_mps=0.5, **kw), dataset)
    still = sim_of(calm(**kw), dataset)
    f0, f1 = 1 + 36, 1 + 36 + 72                                 # t = 1.5 s .. 4.5 s (all released)
    d = np.asarray(windy.params.wind_dir)
    pw0 = windy.to_numpy(windy.state_at(f0), order="sim")["positions"]
    pw1 = windy.to_numpy(windy.state_at(f1), order="sim")["positions"]
    ps0 = still.to_numpy(still.state_at(f0), order="sim")["positions"]
    ps1 = still.to_numpy(still.state_at(f1), order="sim")["positions"]
    drift = ((pw1 - pw0) - (ps1 - ps0))[:, [0, 2]]
    # Direction: along the horizontal wind direction (perpendicular part only from rounding).
    along = drift @ d
    perp = drift @ np.array([-d[1], d[0]])
    assert np.abs(perp).max() < 1e-3
    # Magnitude: integrate Eq. (6) in numpy along each leaf's own x (fine trapezoid on the
    # simulated path's along-wind coordinate, sampled at the frames in between).
    ts, xs = [], []
    for f in range(f0, f1 + 1, 3):
        p = windy.to_numpy(windy.state_at(f), order="sim")["positions"]
        ts.append(windy.time_of(f))
        xs.append(p[:, 1] + 0.618 * (p[:, 2] * d[0] - p[:, 0] * d[1]))   # gust position (docs/motion-model.md)
    ts, xs = np.asarray(ts), np.asarray(xs)
    vw = wind_speed_np(windy.params, ts[:, None], xs)
    # Drag: du/dt = (W_I V_W - u) / tau, so the drift is the integral of W_I V_W minus tau (u1 - u0);
    # u is the windy minus calm velocity along the wind.
    def u_at(f):
        return ((windy.to_numpy(windy.state_at(f), order="sim")["velocities"]
                 - still.to_numpy(still.state_at(f), order="sim")["velocities"])[:, [0, 2]] @ d)
    tau = windy.params.response_time
    expect = np.trapezoid(vw, ts, axis=0) - tau * (u_at(f1) - u_at(f0))
    np.testing.assert_allclose(along, expect, rtol=0.02, atol=0.01)   # 2% (path sampled every 3 frames)
    assert along.mean() > 0                                          # F_W = 1 > base: gusts may reverse locally


def test_wind_speed_hand_values(backend_name):
    """V_W = base (1 + b(g / base)), g = F [0.6 cos(2.4 + 0.2 t + x) sin(0.4 + 0.35 t + x) + 0.7 cos(0.3
    + 0.1 t + x) sin(1.2 + 0.35 x)] (Eq. (6)'s fluctuation, x = 2 pi s / wavelength), b(e) = e /
    sqrt(1 + (e/0.8)^2) (docs/motion-model.md), worked out by hand at three points (base 0.5, F 1,
    wavelength 4 m): (t, s) = (0, 0): g = 0.6 cos2.4 sin0.4 + 0.7 cos0.3 sin1.2;
    (t, s) = (10, 1): x = pi/2; (t, s) = (0, 2): x = pi."""
    import drjit as dr

    from leafpipe import backend
    from leafpipe.sim.params import SimParams
    from leafpipe.sim.wind import wind_speed

    m = backend.current().module
    p = SimParams(dt=1 / 120, rate_hz=120.0, n_samples=960, wind_dir=(1.0, 0.0), wind_strength=1.0,
                  wind_base=0.5, gust_amp=0.0, wind_k=2 * math.pi / 4.0)
    # by hand (calculator): 0.6*cos(2.4)*sin(0.4) = 0.6*(-0.737394)*0.389418 = -0.172291;
    # 0.7*cos(0.3)*sin(1.2) = 0.7*0.955336*0.932039 = 0.623291  -> 0.951000
    # t=10, x=pi/2: 0.6*cos(4.4+1.570796)*sin(3.9+1.570796) = 0.6*0.951602*(-0.726866)... see below
    hand = [0.5 - 0.172291 + 0.623291,
            0.5 + 0.6 * math.cos(4.4 + math.pi / 2) * math.sin(3.9 + math.pi / 2)
            + 0.7 * math.cos(1.3 + math.pi / 2) * math.sin(1.2 + 0.35 * math.pi / 2),
            0.5 + 0.6 * math.cos(2.4 + math.pi) * math.sin(0.4 + math.pi) + 0.7 * math.cos(0.3 + math.pi) * math.sin(1.2 + 0.35 * math.pi)]
    assert hand[0] == pytest.approx(0.951000, abs=2e-5)
    # x = pi: cos(A + pi) sin(B + pi) = cos A sin B, so the first product is as at (0, 0); sin(1.2 + 0.35 pi) = 0.746000
    assert hand[2] == pytest.approx(0.5 - 0.172291 - 0.7 * 0.955336 * 0.746000, abs=1e-5)
    # g = 0.451 at (0, 0): e = 0.902, e/0.8 = 1.1275, sqrt(1 + 1.27126) = 1.50707, b = 0.59851 -> 0.799255
    vw = [0.5 * (1 + (e / 0.5) / math.sqrt(1 + (e / 0.5 / 0.8) ** 2)) for e in (h - 0.5 for h in hand)]
    assert vw[0] == pytest.approx(0.799255, abs=2e-5)
    got = wind_speed(p, m.Float([0.0, 10.0, 0.0]), m.Float([0.0, 1.0, 2.0]) * p.wind_k)
    dr.eval(got)
    np.testing.assert_allclose(np.asarray(got), vw, atol=1e-5)
    assert min(vw) >= 0.5 * 0.2                 # the bounded fluctuation never reverses the wind


@pytest.mark.slow
def test_wind_drift_step_accuracy(backend_name, dataset):
    """The default wind step (explicit midpoint at simulation.wind_dt_s = 1/24 s) against the numpy
    reference integrating the same drift ODE at 1/960 s: within 1 mm after 5 s of flight, in strong
    wind (F_W = 1, W_I = 1.2)."""
    import dataclasses

    from leafpipe.sim.reference import ReferenceSim

    shot = make_shot(emitters__0__center=[0.0, 40.0, 0.0], emitters__1__center=[5.0, 40.0, 2.0],
                     leaves__count=100, wind__strength=1.0, wind__base_speed_mps=0.5,
                     leaves__wind_susceptibility={"min": 1.2, "max": 1.2})
    sim = sim_of(shot, dataset)
    assert sim.params.wind_dt == pytest.approx(1 / 24)
    fine = ReferenceSim(sim.reference_inputs(), dataclasses.replace(sim.params, wind_dt=1 / 960), dataset.samples)
    a = sim.to_numpy(sim.state_at(1 + 120), order="sim")                  # t = 5 s
    b = fine.state_at_time(sim.time_of(1 + 120))
    assert not a["landed"].any()
    err = np.abs(a["positions"] - b["position"]).max(axis=1)
    assert err.max() < 1e-3, err.max()                                     # metres


# ------------------------------------------------------------------------------------ ground
def test_no_vertex_below_ground_and_landed_at_rest(backend_name, dataset):
    from leafpipe.sim import quads

    shot = make_shot(emitters__0__center=[0.0, 1.2, 0.0], emitters__0__radii=[0.5, 0.3, 0.5],
                     emitters__1__center=[2.0, 1.0, 0.0], emitters__1__radii=[0.4, 0.2, 0.4],
                     ground={"height": 0.25, "settle_time_s": 0.3}, leaves__count=40)
    sim = sim_of(shot, dataset)
    prev = None
    for f in range(1, 1 + 24 * 8, 4):
        for off in (0.0, 0.37):
            st = sim.state_at(f, off)
            v = np.asarray(quads.build_quads(st, sim.geo.size, sim.geo.species).vertex_positions).reshape(-1, 3)
            assert v[:, 1].min() >= 0.25 - 1e-6, (f, v[:, 1].min())
        st = sim.state_at(f)
        host = sim.to_numpy(st, order="sim")
        lt = host["landing_time"]
        rest = host["landed"] & (lt + 0.3 < sim.time_of(f) - 1e-6)
        assert np.all(host["velocities"][host["landed"]] == 0)
        assert np.all(host["angular_velocities"][host["landed"]] == 0)
        if prev is not None:
            settled = rest & prev["landed"] & (lt + 0.3 < sim.time_of(f - 4) - 1e-6)
            assert np.array_equal(host["positions"][settled], prev["positions"][settled])
            assert np.array_equal(host["orientations"][settled], prev["orientations"][settled])
        prev = host
    assert host["landed"].mean() > 0.9
    # Settled leaves lie flat: normal = +-Y.
    q = host["orientations"][rest]
    ny = 1 - 2 * (q[:, 0] ** 2 + q[:, 2] ** 2)
    assert np.all(np.abs(ny) > 1 - 1e-4)


# ------------------------------------------------------------------------------------ determinism
def test_chunk_determinism_bit_for_bit(backend_name, dataset):
    shot = make_shot()
    seq = sim_of(shot, dataset)
    states = {}
    for f in range(1, 60):
        states[f] = seq.to_numpy(seq.state_at(f))
        if f == 40:
            sub_seq = seq.to_numpy(seq.state_at(40, 0.3))
    alone = sim_of(shot, dataset)
    for f in (59, 40, 17):                                   # seeking backwards restarts from 0
        a = alone.to_numpy(alone.state_at(f))
        for k in a:
            assert np.array_equal(a[k], states[f][k]), (f, k)
    chunk = sim_of(shot, dataset)
    chunk.state_at(31)
    for f in (35, 36, 37):
        a = chunk.to_numpy(chunk.state_at(f))
        for k in a:
            assert np.array_equal(a[k], states[f][k]), (f, k)
    # Sub-frame offsets: alone == in sequence, and they do not disturb the grid cache.
    sub = sim_of(shot, dataset)
    b = sub.to_numpy(sub.state_at(40, 0.3))
    for k in b:
        assert np.array_equal(b[k], sub_seq[k]), k
    c = sub.to_numpy(sub.state_at(41))
    for k in c:
        assert np.array_equal(c[k], states[41][k]), k
    # Leaf order is an implementation detail: id order gives the same bits.
    ido = sim_of(shot, dataset, order="id")
    d = ido.to_numpy(ido.state_at(50))
    for k in d:
        assert np.array_equal(d[k], states[50][k]), k


def test_packet_width_changes_only_rounding(llvm, dataset, monkeypatch):
    """The frame kernels run at 16 lanes (whole-cache-line stores); the width is set only around
    them and restored after. At 8 lanes LLVM picks other instructions for some operations (the
    reciprocal square root), so states agree to float32 rounding, not bit for bit: the width is
    a constant of the simulation, never chosen per run."""
    from leafpipe import backend
    from leafpipe.sim import kernels

    before = backend.llvm_width()
    assert before in (4, 8, 16)
    with backend.llvm_packet_width(16):
        assert backend.llvm_width() == 16
    assert backend.llvm_width() == before
    shot = make_shot()
    states = {}
    for width in (16, 8):
        monkeypatch.setattr(kernels, "SIM_WIDTH", width)
        monkeypatch.setattr(kernels, "_FROZEN", {})        # fresh recordings at this width
        sim = sim_of(shot, dataset)
        states[width] = [sim.to_numpy(sim.state_at(f, off)) for f, off in ((30, 0.0), (31, 0.0), (45, 0.3))]
        assert backend.llvm_width() == before
    for a, b in zip(states[16], states[8], strict=True):
        for k in a:
            if a[k].dtype.kind == "f":
                np.testing.assert_allclose(a[k], b[k], rtol=1e-6, atol=2e-6, err_msg=k)
            else:
                assert np.array_equal(a[k], b[k]), k


def test_no_recompile_per_frame(backend_name, dataset):
    import drjit as dr

    sim = sim_of(make_shot(), dataset)
    sim.state_at(3)
    sim.state_at(4, 0.25)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    for f in range(5, 9):
        sim.state_at(f)
        sim.state_at(f, 0.25)
    hist = dr.kernel_history()
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert hist and all(k.get("cache_hit", True) for k in hist)


def test_leaf_state_independent_of_leaf_count(backend_name, dataset):
    small = sim_of(make_shot(leaves__count=8), dataset)
    big = sim_of(make_shot(leaves__count=300), dataset)
    sub = sim_of(make_shot(leaves__count=300), dataset, leaf_ids=[5, 299, 17])
    a, b, c = (s.to_numpy(s.state_at(45)) for s in (small, big, sub))
    for k in a:
        assert np.array_equal(a[k][5], b[k][5]), k
        assert np.array_equal(c[k][list(c["leaf_id"]).index(5)], b[k][5]), k


# ------------------------------------------------------------------------------------ streams
def test_prerelease_inside_canopy_and_streams(backend_name, dataset):
    shot = make_shot(emitters__0__release={"start_s": 5.0, "end_s": 6.0, "prerelease_sway_m": 0.02},
                     emitters__1__release={"start_s": 5.0, "end_s": 8.0, "profile": "ramp_down"},
                     leaves__count=400)
    sim = sim_of(shot, dataset)
    em = np.asarray(sim.cons.emitter)
    rel = np.asarray(sim.cons.release_time)
    for f, off in ((1, 0.0), (30, 0.4), (100, -0.5)):
        p = sim.to_numpy(sim.state_at(f, off), order="sim")
        for e, x in enumerate(shot.emitters):
            sel = em == e
            r = (p["positions"][sel] - np.asarray(x.center)) / (np.asarray(x.radii) + 0.021)
            assert np.all((r ** 2).sum(1) <= 1.0 + 1e-5)
        assert not p["landed"].any()
    # Release windows and profiles; emitter weights 2:1.
    assert np.all((rel[em == 0] >= 5.0) & (rel[em == 0] <= 6.0))
    assert np.all((rel[em == 1] >= 5.0) & (rel[em == 1] <= 8.0))
    assert np.mean(rel[em == 1] < 6.5) > 0.6                     # ramp_down: mostly early (75% expected)
    assert 0.55 < np.mean(em == 0) < 0.78                        # 2/3 expected, n = 400
    # Species, sizes, tints, W_I.
    st = sim.static
    sp = np.asarray(st["species"])
    assert set(np.unique(sp)) <= {0, 2}                          # maple -> 0, birch -> 2 (atlas columns)
    size = np.stack([np.asarray(st["size"][i]) for i in range(2)], 1)
    assert np.all((size[sp == 0] >= 0.08 - 1e-6) & (size[sp == 0] <= 0.12 + 1e-6))
    tint = np.stack([np.asarray(st["tint"][i]) for i in range(3)], 1)
    assert np.all(tint >= 0) and np.all(tint <= 1.2)
    wi = np.asarray(st["wind_i"])
    assert np.all((wi >= 0.6) & (wi <= 1.2))


def test_simulate_cli(tmp_path, shot_file):
    from leafpipe.cli import main

    path = shot_file("""\
version: 1
name: tiny
seed: 3
frames: {start: 1, end: 12, fps: 24}
leaves: {count: 20}
emitters:
  - {name: tree, center: [0, 3, 0], radii: [1, 0.5, 1]}
""")
    out = tmp_path / "s.npz"
    assert main(["simulate", str(path), "--frames", "1:12x4", "-o", str(out), "--leaves", "9"]) == 0
    d = np.load(out)
    assert d["positions"].shape == (3, 9, 3) and d["orientations"].shape == (3, 9, 4)
    assert d["landed"].dtype == bool and list(d["frames"]) == [1, 5, 9]
    assert list(d["leaf_id"]) == list(range(9))
    assert main(["simulate", str(path), "-o", str(tmp_path / "x.txt")]) == 2
    assert not (tmp_path / "x.txt").exists()
