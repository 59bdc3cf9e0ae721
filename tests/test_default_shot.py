"""The default shot reads as autumn from its first frame: trees that keep most of their leaves, a
carpet on the lawn, a flurry in flight across the frame, and leaves covering at least 5 % of the
lower third of frame 1001 (measured from the frame's own Cryptomatte leaf coverage, read back with
OpenEXR, at a small resolution: coverage is a fraction of the image, not of pixels), and bark that
renders lit (from the same frame's CryptoObject mattes)."""

from __future__ import annotations

import numpy as np
import OpenEXR
import pytest

from conftest import SCENES
from leafpipe.cli import main


@pytest.fixture(scope="module")
def first_frame(tmp_path_factory, backend_name):
    from leafpipe.config import load_shot
    from leafpipe.scene.camera import camera_state
    from leafpipe.sim import LeafSim

    loaded = load_shot(SCENES / "default.yaml")
    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir, order="id")
    state = sim.to_numpy(sim.state_at(1001), order="id")
    cam = camera_state(loaded.shot, 1001)
    return loaded, sim, state, cam


@pytest.mark.slow
def test_carpet_flurry_and_trees_that_keep_leaves(first_frame):
    loaded, sim, s, cam = first_frame
    rel = np.asarray(sim.cons.release_time)
    released = rel < sim.time_of(1001)
    airborne = released & ~s["landed"]
    assert s["landed"].sum() > 10_000                       # a carpet lies on the lawn at frame one
    uv = cam.project(s["positions"][airborne])
    depth = cam.camera_coords(s["positions"][airborne])[:, 2]
    in_frame = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    assert in_frame.sum() > 1_000                            # a flurry in flight, in frame
    on_cards = np.asarray(sim.cons.emitter) < 3              # the three tree assets
    assert np.mean(~np.isfinite(rel[on_cards])) > 0.6        # most of their leaves stay on the trees


@pytest.mark.slow
def test_leaves_cover_the_lower_third_of_the_first_frame(backend_name, first_frame, tmp_path):
    out = tmp_path / "r"
    assert main(["render", str(SCENES / "default.yaml"), "--frames", "1001", "--res", "160x90", "--spp", "3",
                 "-D", "render.denoise=false", "--out", str(out), "--backend", backend_name]) == 0
    ch = OpenEXR.File(str(out / "garden.1001.exr"), separate_channels=True).parts[0].channels
    cover = sum(np.asarray(ch[f"CryptoLeaf0{r}.{c}"].pixels, np.float64) for r in range(3) for c in "GA")
    lower = cover[2 * cover.shape[0] // 3:]
    assert lower.mean() >= 0.05, lower.mean()
    # the bark renders (the bug: faces wound inwards on a one-sided material, 99 % exactly 0): at most
    # 1 % of its pixels exactly 0, and at least a tenth of the lawn's mean luminance (CryptoObject mattes)
    from leafpipe.bench.look import object_figures

    look = object_figures(out / "garden.1001.exr")
    assert look["bark"]["pixels"] > 50 and look["bark"]["black_fraction"] <= 0.01, look["bark"]
    assert look["bark_to_ground"] >= 0.1, look["bark_to_ground"]
