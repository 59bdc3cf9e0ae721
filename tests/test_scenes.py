"""Every example shot in scenes/ runs headless end to end (tiny settings): render, cache, read back.

Beyond shapes and counts: the leaves cover the fraction of the frame their projected, atlas-masked
areas predict, and the stitched USD cache holds exactly the arrays `leafpipe simulate` writes for
the same frames.
"""


import numpy as np
import pytest

from conftest import SCENES
from imaging import crypto_matte
from leafpipe.cli import main

W, H, SPP = 64, 36, 16
# leaves per shot in the test: the courtyard's slab keeps most of 300 leaves out of a 64x36 frame
LEAVES = {"courtyard.yaml": 2000}


def predicted_leaf_pixels(shot, frame: int) -> tuple[float, float]:
    """Pixel area the leaves of ``shot`` at ``frame`` should cover: the shoelace area of each quad's
    pinhole projection times its species' mean atlas opacity, summed over the leaves wholly in
    frame (low) and over those with a corner in frame (high). Overlaps only lower the truth."""
    from leafpipe.scene.atlas import SPECIES, leaf_opacity
    from leafpipe.scene.camera import camera_state
    from leafpipe.sim import LeafSim

    sim = LeafSim(shot, base_dir=SCENES)
    quads = np.asarray(sim.quads(sim.state_at(frame), normals=False).vertex_positions, np.float64).reshape(-1, 4, 3)
    cam = camera_state(shot, frame, SCENES)
    p, depth = cam.project(quads), cam.camera_coords(quads)[..., 2]
    x, y = p[..., 0], p[..., 1]
    area = 0.5 * np.abs(np.sum(x * np.roll(y, -1, 1) - np.roll(x, -1, 1) * y, axis=1))
    opacity = np.array([leaf_opacity(s, 256).mean() for s in SPECIES])[sim.static_numpy()["species"]]
    seen = (x >= 0) & (x <= W) & (y >= 0) & (y <= H) & (depth > cam.near)
    return float((area * opacity)[seen.all(1)].sum()), float((area * opacity)[seen.any(1)].sum())


@pytest.mark.slow
@pytest.mark.parametrize("scene", sorted(p.name for p in SCENES.glob("*.yaml")))
def test_example_scene_renders_and_caches(scene, tmp_path, capsys, backend_name):
    from leafpipe.config import load_shot
    from leafpipe.render.outputs.exr import read_exr
    from leafpipe.usd.read import read_positions, read_sample

    n = LEAVES.get(scene, 300)
    shot = load_shot(SCENES / scene, [f"leaves.count={n}", f"render.resolution=[{W}, {H}]"]).shot
    f = shot.frames.start + 12
    tiny = ["--leaves", str(n), "--backend", backend_name]
    assert main(["render", str(SCENES / scene), "--frames", str(f), "--res", f"{W}x{H}", "--spp", str(SPP),
                 "--out", str(tmp_path / "r"), *tiny]) == 0, capsys.readouterr().err
    ch, header = read_exr(tmp_path / "r" / f"{shot.name}.{f:04d}.exr")
    assert ch["R"].shape == (H, W) and header["leafpipe/shot"] == shot.name
    # coverage: the leaves' matte sums to the predicted area. Noise: ~70 of the samples hit leaves
    # (12 % relative), so [0.5, 1.5] x the prediction is > 4 sigma; unmasked quads (atlas mean
    # opacity ~0.5) would double it, missing leaves give 0.
    low, high = predicted_leaf_pixels(shot, f)
    covered = float(crypto_matte(ch, "leaves", "CryptoObject").sum())
    assert low > 2.0, (low, high)                   # the frame shows leaves worth measuring
    assert 0.5 * low < covered < 1.5 * high, (covered, low, high)
    # the cache of a shortened shot, in two chunks, stitched
    short = [*tiny, "-D", f"frames.end={f}"]
    for spec in (f"{shot.frames.start}:{f - 5}", f"{f - 4}:{f}"):
        assert main(["cache", str(SCENES / scene), "--frames", spec, "--out", str(tmp_path / "c"), *short]) == 0
    assert main(["cache", "--stitch", str(tmp_path / "c")]) == 0, capsys.readouterr().err
    root = tmp_path / "c" / f"{shot.name}.usdc"
    ids, pos = read_positions(root, f)
    assert len(ids) == n and pos.shape == (n, 3)
    # ... and its samples are `leafpipe simulate`'s arrays for the same frames, leaf by leaf
    npz = tmp_path / "sim.npz"
    assert main(["simulate", str(SCENES / scene), "--frames", f"{shot.frames.start}:{f}", "-o", str(npz),
                 *short]) == 0, capsys.readouterr().err
    sim = np.load(npz)
    for i, frame in enumerate(sim["frames"]):
        ids, s = read_sample(root, int(frame))
        row = {int(k): j for j, k in enumerate(sim["leaf_id"])}
        order = np.array([row[int(k)] for k in ids])
        np.testing.assert_array_equal(s.positions, sim["positions"][i][order])
        np.testing.assert_array_equal(s.velocities, sim["velocities"][i][order])
        # orientations are stored as half (quath): 2^-11 relative, |q| <= 1
        np.testing.assert_allclose(s.orientations, sim["orientations"][i][order], atol=5e-4)
        # angular velocities are stored in degrees/s (float) and read back in rad/s
        np.testing.assert_allclose(s.angular_velocities, sim["angular_velocities"][i][order], rtol=1e-6, atol=1e-6)
