"""The leaves that stand still all shot in a scene of their own
(:class:`leafpipe.render.tracing.held.HeldLeaves`).

A shot whose pre-roll lays a carpet of leaves before the first frame while a flurry falls during it.
The held leaves are checked against the simulation (their quads are bit-identical at every
sub-frame of the shot), the split render against the one-scene render of the same frame (the same
image up to where the two BVHs' float rounding differs), chunkings against each other (bit for
bit), and the break-even against its cost model by hand.
"""

from __future__ import annotations

import numpy as np
import pytest


SHOT = """version: 1
name: t
seed: 11
frames: {start: 1, end: 4, fps: 24}
leaves:
  count: 600
emitters:
  - {name: carpet, center: [0.0, 0.5, 0.0], radii: [1.2, 0.2, 0.8], trunk: false, weight: 0.5,
     release: {start_s: -6.0, end_s: -5.0}}
  - {name: flurry, center: [0.0, 2.2, 0.0], radii: [1.2, 0.3, 0.8], trunk: false, weight: 0.5,
     release: {start_s: -1.0, end_s: 0.5}}
simulation: {preroll_s: 6.0}
ground: {height: 0.0, size_m: 40.0, colour: "#4b5a2c"}
camera: {position: [0.0, 1.6, 4.0], target: [0.0, 0.6, 0.0], focal_length_mm: 30.0}
lighting: {type: sunsky, sun_elevation_deg: 35.0, sun_azimuth_deg: 30.0}
render: {resolution: [64, 36], spp: 4, max_depth: 3, motion_blur: {shutter_deg: 180, samples: 3}}
outputs: {exr: {colour_space: rec709}}
"""


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    from leafpipe.config import load_shot

    p = tmp_path_factory.mktemp("held") / "s.yaml"
    p.write_text(SHOT)
    return load_shot(p)


def _render(loaded, tmp_path, frames, hold, name):
    from leafpipe.render.outputs.exr import read_exr
    from leafpipe.render.frame import render_frames

    out = str(tmp_path / name / "t.####.exr")
    render_frames(loaded, frames, out, log_json=False, progress=False, command_line="test", hold=hold)
    return {f: read_exr(out.replace("####", f"{f:04d}"))[0] for f in frames}


def test_held_leaves_stand_still_from_the_first_frame(backend_name, loaded):
    from leafpipe.render.frame import SimLeafSource

    src = SimLeafSource(loaded)
    held = src.held()
    assert 0.2 < held.mean() < 0.8                   # the carpet, not the flurry
    quads = []
    for f in (1, 2, 4):
        for off in (-0.25, 0.0, 0.25):
            quads.append(np.asarray(src.vertex_positions(src.state(f, off))).reshape(-1, 12))
    q = np.stack(quads)
    assert np.array_equal(q[:, held], np.broadcast_to(q[:1, held], q[:, held].shape))   # bit for bit
    moved = np.any(q[:, ~held] != q[:1, ~held], axis=(0, 2))
    assert moved.mean() > 0.9                        # the others fall through the frames


@pytest.mark.slow
def test_split_render_matches_one_scene(backend_name, loaded, tmp_path):
    from leafpipe.render.outputs import cryptomatte as cm
    from leafpipe.render.tracing.aovs import leaf_name
    from leafpipe.render.frame import SimLeafSource

    one = _render(loaded, tmp_path, [2], False, "one")[2]
    two = _render(loaded, tmp_path, [2], True, "two")[2]
    rgb1 = np.stack([one[c] for c in "RGB"], -1).astype(np.float64)
    rgb2 = np.stack([two[c] for c in "RGB"], -1).astype(np.float64)
    close = np.all(np.abs(rgb1 - rgb2) <= 1e-3 * np.maximum(np.abs(rgb1), 1e-3), axis=-1)
    assert close.mean() > 0.98                       # the same surfaces, up to BVH rounding
    assert abs(rgb2.mean() - rgb1.mean()) < 1e-3 * rgb1.mean()
    for c in ("CryptoLeaf00.R", "CryptoObject00.R", "Z", "motion.X", "albedo.G"):
        assert np.mean(one[c] == two[c]) > 0.98, c
    assert np.mean((one["A"] > 0) == (two["A"] > 0)) > 0.99
    # the held leaves are in the picture, with their own Cryptomatte ids (the second scene's hits)
    src = SimLeafSource(loaded)
    ids = np.asarray(src.static["leaf_ids"])
    _, held_ids = cm.name_hashes([leaf_name(i) for i in ids[src.held()]])
    seen = np.isin(two["CryptoLeaf00.R"], np.asarray(held_ids, np.float32))
    assert seen.mean() > 0.02                        # 3.8 % of the pixels here


@pytest.mark.slow
def test_split_render_is_bit_identical_across_chunkings(backend_name, loaded, tmp_path):
    whole = _render(loaded, tmp_path, [2, 3], True, "whole")
    alone = _render(loaded, tmp_path, [3], True, "alone")
    assert set(whole[3]) == set(alone[3])
    for c in whole[3]:
        assert np.array_equal(whole[3][c], alone[3][c], equal_nan=True), c


def test_held_pays_cost_model_by_hand():
    from leafpipe.render.tracing.bvh_costs import held_pays

    # 1M leaves, 3/4 held, 960x540 at 16 spp, 3 sub-frames: all instanced 3M x 1.13 us + 8.29M x 0.13 us
    # = 4.47 s, against the 250k others plain 1.88 s (instanced: 2.93 s) + 8.29M x 0.15 us = 3.12 s.
    assert held_pays(1_000_000, 750_000, 3, 960 * 540 * 16)
    # The 70k make-render shot, 41k held, 480x270 at 8 spp: 0.371 s against 0.372 s, not the 10 %
    # the split must save: one scene. 250k others at 480x270 16 spp: 0.91 s against 3.57 s.
    assert not held_pays(70_000, 41_263, 3, 480 * 270 * 8)
    assert held_pays(1_000_000, 750_000, 3, 480 * 270 * 16)
    assert not held_pays(1_000_000, 0, 3, 960 * 540 * 16)


@pytest.mark.parametrize("mask, hold, split", [("some", True, True), ("all", True, False), ("none", True, False),
                                               ("some", False, False)])
def test_split_needs_leaves_on_both_sides(loaded, mask, hold, split):
    from leafpipe.render.frame import LeafSource, _leaf_layout

    class Stub(LeafSource):
        n_leaves = 10

        def held(self):
            return {"some": np.arange(10) < 4, "all": np.ones(10, bool), "none": np.zeros(10, bool)}[mask]

    _, held = _leaf_layout(loaded, Stub(), None, hold)
    assert (held is not None) == split
    if split:
        assert held.sum() == 4
