"""The benchmark commands print one JSON object of the promised shape, and what `bench sim` times
on both sides (the Dr.Jit kernels and the numpy reference) computes the same leaves.

The timings themselves are not asserted (machine-dependent); the byte counts are checked against
the tally written out in leafpipe.bench.sim's docstring, counted here by hand.
"""

import json

import numpy as np
import pytest

from conftest import SCENES
from leafpipe.cli import main

# Per-leaf bytes of one frame, counted from the bench docstring (4-byte floats):
# every leaf: release time 1 + drift state in 4 + out 4 + output 3 + 4 + 3 + 3 + 1 = 23 floats
# (angular velocity has 3 components since TH/PS yaw with their heading);
# on the tree: + tree constants 8 + orientation 4; in the air: + air constants 16 + its stage's
# packet of 4 x float4 (the 4th holds the switch blend's velocity and spin jumps).
BYTES_ON_TREE = 4 * (23 + 8 + 4)                 # 140
BYTES_IN_AIR = 4 * (23 + 16 + 16)                # 220
# Floor kernel: reads position 3, orientation 4, record position 1, record 1, W_I 1;
# writes position 3, orientation 4, velocity 3.
BYTES_FLOOR = 4 * (3 + 4 + 1 + 1 + 1 + 3 + 4 + 3)   # 80
BENCH = ["--leaves", "3000", "--frames", "3", "--numpy-leaves", "500"]


def _json(capsys):
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.mark.slow
def test_bench_sim_json(capsys, llvm):
    assert main(["bench", "sim", str(SCENES / "default.yaml"), *BENCH, "--json"]) == 0
    r = _json(capsys)
    for k in ("drjit_ms_per_frame", "numpy_ms_per_frame", "ratio", "bytes_per_leaf",
              "measured_bandwidth_gbps", "bandwidth_fraction", "compile_ms", "peak_rss_mb"):
        assert isinstance(r[k], (int, float)) and r[k] >= 0, k
    assert r["leaves"] == 3000 and r["numpy_leaves"] == 500 and r["numpy_scaled_per_leaf"] is True
    assert r["kernels_compiled_after_first"] == 0          # time is opaque: no recompiling per frame
    assert r["packet_width"] == 16
    assert r["bytes_per_leaf_released"] == BYTES_IN_AIR and r["bytes_per_leaf_on_tree"] == BYTES_ON_TREE
    assert BYTES_ON_TREE <= r["bytes_per_leaf"] <= BYTES_IN_AIR
    tree, air = r["regimes"]["on_tree"], r["regimes"]["in_air"]
    assert tree["released_fraction"] < 0.1 and air["released_fraction"] == 1.0
    assert BYTES_ON_TREE <= tree["bytes_per_leaf"] < air["bytes_per_leaf"] == BYTES_IN_AIR
    col = r["colliders"]              # the in-air frames with and without colliders, in the same run
    assert col["set_piece_triangles"] >= 100_000
    import meshio                                        # + the trees' bark: the assets' triangle cells

    bark = sum(len(c.data) for a in ("maple", "oak", "birch")
               for c in meshio.read(SCENES / "assets" / f"{a}.ply").cells if c.type == "triangle")
    assert col["collider_triangles"] == col["set_piece_triangles"] + bark
    assert set(col["colliders"]) == {"bench_block", "maple_tree_bark", "oak_tree_bark", "birch_tree_bark"}
    assert col["ms_per_frame_with"] > 0 and col["ms_per_frame_without"] > 0
    assert col["ratio"] == pytest.approx(col["ms_per_frame_with"] / col["ms_per_frame_without"], rel=2e-3)
    assert col["contact_bytes_per_leaf"] == 4 * 12         # push 3, its rate 3, rest time 1, point 3, normal 2
    fl = r["floor_kernels"]
    assert set(fl) == {"stream", "+table", "+wind", "+rotation", "all", "bytes_per_leaf"}
    assert fl["bytes_per_leaf"] == BYTES_FLOOR


@pytest.mark.slow
def test_bench_sim_drjit_and_numpy_agree(backend_name):
    """The two sides `bench sim` times agree, so its ratio compares equal work: the same set-up as
    the command above (default shot, 3000 leaves; the numpy reference on the first 500 in
    simulation order), at frames a second after half the leaves fell and of its in-air regime (every leaf
    released). Tolerances as in test_sim: Dr.Jit float32 vs numpy float64, positions within
    1e-4 m after ~1 s of flight and 5e-4 m after ~3 s, orientations within 1e-5 (|dot| of the
    quaternions), velocities within 1e-3 m/s; a leaf whose landing falls within rounding of a
    contact step may land one step apart (at most 5 %)."""
    from leafpipe.config.loader import load_shot
    from leafpipe.sim import LeafSim
    from leafpipe.sim.reference import ReferenceSim

    from leafpipe.bench import every_leaf_falls

    loaded = load_shot(SCENES / "default.yaml", ["leaves.count=3000"], "simulate")
    # the bench's own figures run without collisions (its "colliders" part times them)
    loaded = load_shot(SCENES / "default.yaml", ["leaves.count=3000", "collision.enabled=false",
                                                 *every_leaf_falls(loaded.shot)], "simulate")
    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir)
    n = 500
    inputs = sim.reference_inputs()
    start, rate = loaded.shot.frames.start, float(loaded.shot.frames.rate)
    rel_all = np.asarray(sim.cons.release_time)
    f_air = start + int(np.ceil(rel_all.max() * rate)) + 1      # the bench's in-air regime
    f_mid = start + int(np.ceil(np.median(rel_all) * rate)) + 24  # a second after half the leaves fell
    for frame, tol, flight_s in ((f_mid, 1e-4, 1.0), (f_mid + 2, 1e-4, 1.0), (f_air, 5e-4, 3.0)):
        # the reference on the n leaves released nearest flight_s before the frame (simulation order)
        idx = np.sort(np.argsort(np.abs(rel_all - (sim.time_of(frame) - flight_s)), kind="stable")[:n])
        ref = ReferenceSim({k: v[idx] for k, v in inputs.items()}, sim.params, sim.dataset.samples)
        a = {k: v[idx] for k, v in sim.to_numpy(sim.state_at(frame), order="sim").items()}
        b = ref.state_at_time(sim.time_of(frame))
        rel = rel_all[idx]
        flying = (rel < sim.time_of(frame)) & ~a["landed"]
        assert flying.mean() > 0.3, (frame, flying.mean())      # compares leaves in flight
        # leaves that land at other times (float32 vs float64 at a grazing contact) are left out
        same = (a["landed"] == b["landed"]) & np.isclose(a["landing_time"], b["landing_time"], rtol=0, atol=1e-4)
        assert same.mean() >= 0.95, frame
        err = np.abs(a["positions"] - b["position"]).max(axis=1)[same]
        assert err.max() < tol, (frame, err.max())
        dots = np.abs((a["orientations"] * b["orientation"]).sum(axis=1))[same]
        assert dots.min() > 1 - 1e-5, (frame, dots.min())
        v_err = np.abs(a["velocities"] - b["velocity"]).max(axis=1)[same]
        assert v_err.max() < 1e-3, (frame, v_err.max())


@pytest.mark.slow
def test_bench_frame_json(capsys, backend_name):
    assert main(["bench", "frame", str(SCENES / "default.yaml"), "--res", "32x18", "--spp", "1",
                 "--leaves", "200", "--json", "--backend", backend_name]) == 0
    r = _json(capsys)
    st = r["stages"]
    assert set(st) == {"simulate", "geometry", "bvh_update", "render", "aov", "denoise", "write"}
    assert r["total_s"] == pytest.approx(sum(st.values()), abs=2e-3)
    assert r["non_render_share"] == pytest.approx((r["total_s"] - st["render"] - st["aov"]) / r["total_s"], abs=2e-3)
    assert r["aov_share"] == pytest.approx(st["aov"] / r["total_s"], abs=2e-3)
    assert r["peak_rss_mib"] > 0 and r["resolution"] == [32, 18] and r["leaves"] == 200
    seq = r["sequence"]                    # the steady state: the second of two consecutive frames
    assert seq["frames"] == [r["frame"], r["frame"] + 1] and set(seq["stages"]) == set(st)
    assert seq["total_s"] == pytest.approx(sum(seq["stages"].values()), abs=2e-3)
    assert seq["aov_share"] == pytest.approx(seq["stages"]["aov"] / seq["total_s"], abs=2e-3)
