"""`leafpipe simulate` streams frames to disk: values equal the library's, chunks equal the whole."""

import numpy as np

from conftest import MINIMAL_SHOT
from leafpipe.cli import main


def test_simulate_streams_exact_states(shot_file, tmp_path, backend_name):
    from leafpipe.config import load_shot
    from leafpipe.sim import LeafSim

    path = shot_file(MINIMAL_SHOT.replace("end: 4", "end: 30"))
    whole, a, b = tmp_path / "w.npz", tmp_path / "a.npz", tmp_path / "b.npz"
    assert main(["simulate", str(path), "--frames", "1:30", "-o", str(whole), "--backend", backend_name]) == 0
    assert main(["simulate", str(path), "--frames", "1:14", "-o", str(a), "--backend", backend_name]) == 0
    assert main(["simulate", str(path), "--frames", "15:30", "-o", str(b), "--backend", backend_name]) == 0
    w, pa, pb = np.load(whole), np.load(a), np.load(b)
    for k in ("positions", "orientations", "velocities", "angular_velocities", "landed"):
        np.testing.assert_array_equal(w[k], np.concatenate([pa[k], pb[k]]))   # chunking changes nothing
    sim = LeafSim(load_shot(path).shot)
    for i in (0, 17, 29):
        ref = sim.to_numpy(sim.state_at(i + 1))
        np.testing.assert_array_equal(w["positions"][i], ref["positions"])
        np.testing.assert_array_equal(w["landed"][i], ref["landed"])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]    # no scratch or temp left
