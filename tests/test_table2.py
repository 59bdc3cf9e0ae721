"""`bench table2`: approach 1's stored trajectories reproduce the simulation they were stored from,
and the report has the paper's figures beside ours."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import SCENES


def test_stored_trajectories_replay_the_simulation(backend_name):
    """Approach 1 (precompute, store aligned at release, gather per frame) gives, at every frame,
    exactly the positions and orientations LeafSim computes for that frame."""
    from leafpipe.bench import every_leaf_falls
    from leafpipe.bench.table2 import approach1_update, precompute_trajectories
    from leafpipe.config import load_shot
    from leafpipe.sim import LeafSim

    loaded = load_shot(SCENES / "default.yaml", ["leaves.count=300"])
    loaded = load_shot(SCENES / "default.yaml", ["leaves.count=300", *every_leaf_falls(loaded.shot)])   # as bench table2
    fps = float(loaded.shot.frames.rate)
    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir)
    traj, rel, start = precompute_trajectories(sim, fps)
    assert traj.shape[1:] == (300, 7) and traj.shape[0] > 24
    out = np.empty((300, 7), np.float32)
    check = LeafSim(loaded.shot, base_dir=loaded.base_dir)
    for frame in (start + int(rel.max()), start + int(rel.max()) + 37, start + int(rel.max()) + traj.shape[0] - 1):
        host = check.to_numpy(check.state_at(frame), order="sim")
        approach1_update(traj, rel, start, frame, out)
        assert np.array_equal(out[:, :3], host["positions"]) and np.array_equal(out[:, 3:], host["orientations"])


@pytest.mark.slow
def test_report_has_rows_and_the_paper(tmp_path):
    r = subprocess.run([sys.executable, "-m", "leafpipe", "bench", "table2", "--counts", "200,400", "--frames", "2",
                        "--json", "--plot", str(tmp_path / "t2.png")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert [row["leaves"] for row in rep["rows"]] == [200, 400]
    for row in rep["rows"]:
        for key in ("approach1", "leafpipe"):
            assert {"ms_per_frame", "bytes_per_leaf", "peak_rss_mb", "estimated", "fps", "cpu_pct"} <= row[key].keys()
            assert row[key]["ms_per_frame"] > 0 and row[key]["fps"] == round(1e3 / row[key]["ms_per_frame"], 2)
        # approach 1 holds at least its stored trajectory: 7 float32 per frame of the longest fall
        assert row["approach1"]["bytes_per_leaf"] >= 28 * row["approach1"]["trajectory_frames"]
    assert [p["leaves"] for p in rep["paper"]] == [1000, 10000, 50000, 100000, 1000000]
    assert rep["paper"][0]["approach2"]["fps"] == 450 and rep["paper"][4]["approach1"]["fps"] == 0.05
    assert (tmp_path / "t2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rows_too_big_for_memory_are_estimated_not_run(monkeypatch):
    from leafpipe.bench import table2

    calls = []

    def fake(fn, *args):
        calls.append((fn.__name__, args[2]))
        return {"ms_per_frame": 2.0, "fps": 500.0, "bytes_per_leaf": 10_000.0, "peak_rss_mb": 1.0, "cpu_pct": 50.0,
                "estimated": False}

    monkeypatch.setattr(table2, "_in_child", fake)
    monkeypatch.setattr("leafpipe.config.machine_memory_bytes", lambda: 2 * 10_000 * 1_000)   # budget: 1000 leaves
    rep = table2.run_table2("unused.yaml", counts=(100, 1000, 5000), frames=1)
    assert ("_approach1", 5000) not in calls and ("_approach2", 5000) in calls
    est = rep["rows"][2]["approach1"]
    assert est["estimated"] and est["estimated_from_leaves"] == 1000 and est["ms_per_frame"] == 10.0
