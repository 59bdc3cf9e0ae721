"""`leafpipe cache`: chunked clip layers + --stitch agree with the simulation and with one-shot writing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import MINIMAL_SHOT
from leafpipe.cli import main

SHOT = MINIMAL_SHOT.replace("end: 4", "end: 9").replace("count: 50", "count: 40") + \
    "render: {resolution: [64, 36]}\n"


@pytest.fixture
def shot(shot_file):
    return shot_file(SHOT)


def test_chunks_stitch_equal_simulation_and_single_run(shot, tmp_path, capsys, backend_name):
    from leafpipe.usd.read import read_sample
    from leafpipe.usd.validate import validate

    chunked, whole, sim_npz = tmp_path / "chunked", tmp_path / "whole", tmp_path / "sim.npz"
    for spec in ("1:3", "4:4", "5:9"):
        assert main(["cache", str(shot), "--frames", spec, "--out", str(chunked), "--backend", backend_name]) == 0
    assert main(["cache", "--stitch", str(chunked)]) == 0
    assert main(["cache", str(shot), "--out", str(whole), "--backend", backend_name]) == 0
    assert main(["simulate", str(shot), "--frames", "1:9", "-o", str(sim_npz), "--backend", backend_name]) == 0
    capsys.readouterr()
    sim = np.load(sim_npz)
    root_c, root_w = chunked / "tiny.usdc", whole / "tiny.usdc"
    assert validate(root_c) == [] and validate(root_w) == []
    for i, f in enumerate(range(1, 10)):
        ids_c, s_c = read_sample(root_c, f)
        ids_w, s_w = read_sample(root_w, f)
        np.testing.assert_array_equal(ids_c, sim["leaf_id"])             # ids stable across chunks
        np.testing.assert_array_equal(ids_c, ids_w)
        np.testing.assert_array_equal(s_c.positions, s_w.positions)       # chunking changes nothing
        np.testing.assert_allclose(s_c.positions, sim["positions"][i], rtol=0, atol=1e-6)
        np.testing.assert_allclose(s_c.velocities, sim["velocities"][i], rtol=0, atol=1e-5)
        # orientations are stored as half floats: 1e-3 is the half-precision step near 1
        np.testing.assert_allclose(s_c.orientations, sim["orientations"][i], rtol=0, atol=2e-3)


def test_missing_chunk_is_reported(shot, tmp_path, capsys, llvm):
    out = tmp_path / "c"
    assert main(["cache", str(shot), "--frames", "1:3", "--out", str(out)]) == 0
    assert main(["cache", str(shot), "--frames", "6:9", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["cache", "--stitch", str(out)]) == 2
    err = capsys.readouterr().err
    assert "4:5" in err and "missing" in err
    assert not (out / "tiny.usdc").exists()


def test_complete_chunks_are_skipped_and_changed_shot_invalidates(shot, tmp_path, capsys, llvm):
    out = tmp_path / "c"
    assert main(["cache", str(shot), "--frames", "1:3", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["cache", str(shot), "--frames", "1:3", "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[0])["skipped"] == "complete"
    assert main(["cache", str(shot), "--frames", "1:3", "--out", str(out), "--force"]) == 0
    assert "skipped" not in capsys.readouterr().out
    assert main(["cache", str(shot), "--frames", "1:3", "--out", str(out), "-D", "seed=99"]) == 0
    assert "skipped" not in capsys.readouterr().out


def test_stitch_without_cache_dir_is_input_error(tmp_path, capsys):
    assert main(["cache", "--stitch", str(tmp_path)]) == 2
    assert "not a leafpipe cache directory" in capsys.readouterr().err


def test_cache_set_and_camera_agree_with_the_render(tmp_path, capsys, backend_name):
    """Trunks and camera in the cache are the render's own (one source for both)."""
    from pxr import Usd, UsdGeom

    from leafpipe.config import load_shot
    from leafpipe.scene.camera import camera_state
    from leafpipe.scene.setpieces import trunks

    shot_path = tmp_path / "s.yaml"
    shot_path.write_text(SHOT + "camera: {position: [1.0, 2.0, 6.0], target: [0.0, 1.5, 0.0]}\n")
    out = tmp_path / "c"
    assert main(["cache", str(shot_path), "--out", str(out), "--backend", backend_name]) == 0
    capsys.readouterr()
    shot = load_shot(shot_path).shot
    stage = Usd.Stage.Open(str(out / "tiny.usdc"))
    (name, verts, _), = trunks(shot)
    pts = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/Set/{name}")).GetPointsAttr().Get())
    np.testing.assert_allclose(pts, verts, rtol=0, atol=1e-6)
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    m = np.asarray(cam.ComputeLocalToWorldTransform(3)).T       # USD row vectors -> column vectors
    np.testing.assert_allclose(m, camera_state(shot, 3).camera_to_world(), rtol=0, atol=1e-5)


def test_leaf_in_the_exr_is_where_the_cache_puts_it(tmp_path, capsys, backend_name):
    """Render and cache agree: each leaf's Cryptomatte matte sits where the cache's position projects."""
    from leafpipe.config import load_shot
    from leafpipe.render.outputs import cryptomatte as cm
    from leafpipe.render.outputs.exr import read_exr
    from leafpipe.scene.camera import camera_state
    from leafpipe.usd.read import read_positions

    text = SHOT.replace("count: 40", "count: 12\n  species: [{name: maple, size_m: [0.5, 0.5]}]") + \
        "camera: {position: [0.0, 3.0, 6.0], target: [0.0, 3.0, 0.0]}\n"
    text = text.replace("render: {resolution: [64, 36]}", "render: {resolution: [256, 144], spp: 1, aov_spp: 8, "
                                                          "motion_blur: {shutter_deg: 0}}")
    shot_path = tmp_path / "s.yaml"
    shot_path.write_text(text)
    f = 6
    assert main(["render", str(shot_path), "--frames", str(f), "--out", str(tmp_path / "r"), "--backend", backend_name]) == 0
    assert main(["cache", str(shot_path), "--out", str(tmp_path / "c"), "--backend", backend_name]) == 0
    capsys.readouterr()
    ch, _ = read_exr(tmp_path / "r" / f"tiny.{f:04d}.exr")
    ids, pos = read_positions(tmp_path / "c" / "tiny.usdc", f)
    px = camera_state(load_shot(shot_path).shot, f).project(pos.astype(np.float64))
    yy, xx = np.mgrid[0:144, 0:256] + 0.5
    checked = 0
    for leaf_id, p in zip(ids, px, strict=True):
        m = cm.matte(ch, f"leaf.{int(leaf_id)}", "CryptoLeaf")
        if m.sum() < 15:                      # hidden behind others, edge-on or off screen
            continue
        centroid = np.array([(m * xx).sum(), (m * yy).sum()]) / m.sum()
        assert np.linalg.norm(centroid - p) < 6.0, (leaf_id, centroid, p)   # a leaf is ~20 px wide here
        checked += 1
    assert checked >= 3


def test_stitched_root_equals_usdutils_stitchclips(shot, tmp_path, capsys, llvm):
    """Our root's value clips give exactly what UsdUtils.StitchClips makes of the same chunk layers."""
    from pxr import Sdf, Usd, UsdGeom, UsdUtils

    from leafpipe.usd.read import read_positions

    out = tmp_path / "c"
    for spec in ("1:4", "5:9"):
        assert main(["cache", str(shot), "--frames", spec, "--out", str(out)]) == 0
    assert main(["cache", "--stitch", str(out)]) == 0
    capsys.readouterr()
    clips = sorted(str(p) for p in (out / "clips").glob("tiny.leaves.*.usdc"))
    result = Sdf.Layer.CreateNew(str(tmp_path / "stitched.usda"))
    assert UsdUtils.StitchClips(result, clips, "/World/Leaves", 1, 9)
    result.Save()
    stage = Usd.Stage.Open(result)
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Leaves"))
    for f in (1, 4, 5, 7.5, 9):
        _, ours = read_positions(out / "tiny.usdc", f)
        np.testing.assert_array_equal(ours, np.asarray(inst.GetPositionsAttr().Get(f)))


def test_cached_leaves_are_the_rendered_quads(shot, tmp_path, capsys, backend_name):
    """Each PointInstancer instance, through USD's own instance transforms and the prototype's
    points as authored, lies on the quad the render builds from the simulation (sim.quads): same
    corners, stem and tip, so a leaf in Solaris faces where it faces in leafpipe's frame."""
    from pxr import Usd, UsdGeom

    from leafpipe.config import load_shot
    from leafpipe.sim import LeafSim

    out = tmp_path / "c"
    assert main(["cache", str(shot), "--out", str(out), "--backend", backend_name]) == 0
    capsys.readouterr()
    loaded = load_shot(str(shot))
    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir, order="id")
    stage = Usd.Stage.Open(str(out / "tiny.usdc"))
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Leaves"))
    protos = [UsdGeom.Mesh(stage.GetPrimAtPath(p)) for p in inst.GetPrototypesRel().GetTargets()]
    proto_idx = np.asarray(inst.GetProtoIndicesAttr().Get())
    for f in (1, 5, 9):
        want = np.asarray(sim.quads(sim.state_at(f), normals=False).vertex_positions, np.float64).reshape(-1, 4, 3)
        mats = inst.ComputeInstanceTransformsAtTime(f, f)
        got = np.array([[np.array(m.Transform(p)) for p in protos[k].GetPointsAttr().Get()]
                        for m, k in zip(mats, proto_idx, strict=True)])
        # float16 quaternions (<= 1e-3 per component, not renormalised) times the leaf size
        np.testing.assert_allclose(got, want, rtol=0, atol=3e-3 * 0.15)
