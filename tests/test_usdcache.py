"""USD cache: chunk layers stitched through value clips, read back with the real USD library.

Tiny shot: 7 leaves, frames 1001-1006 at 24000/1001 fps. Tolerances: positions, velocities and
scales are stored as float32 and compared exactly; orientations are float16 (quath), compared to
1e-3 per component (half precision: <= 4.9e-4 for |q_i| <= 1); angular velocities are converted
rad/s -> deg/s in float32, compared with rtol 1e-6; matrices with atol 1e-6 (1e-3 where a half
quaternion is involved).
"""

from __future__ import annotations

import dataclasses
import math
import os
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux
from scipy.spatial.transform import Rotation

from leafpipe.errors import InputError
from leafpipe.usd.clips import clip_path
from leafpipe.usd.layers import CacheMeta, CameraSample, InstancerSample, InstancerStatic, write_clip_layer
from leafpipe.usd.read import read_positions, read_sample
from leafpipe.usd.stitch import stitch
from leafpipe.usd.validate import validate

FRAMES = list(range(1001, 1007))
N = 7
FPS = Fraction(24000, 1001)
Q_ATOL = 1e-3
ROT_Y_90 = np.array([0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)], np.float32)  # xyzw


def make_static() -> InstancerStatic:
    rng = np.random.default_rng(7)
    scales = np.ones((N, 3), np.float32)
    scales[:, [0, 2]] = rng.uniform(0.04, 0.12, (N, 2))        # (width, 1, length): the quad spans x and z
    return InstancerStatic(
        leaf_id=np.array([5, 17, 3, 42, 8, 1000, 77], np.uint32),  # not sorted, not contiguous
        proto_index=np.array([0, 1, 2, 0, 1, 2, 0], np.int32),
        scales=scales,
        tint=rng.uniform(0, 1, (N, 3)).astype(np.float32),
        species=("maple", "oak", "birch"))


def make_samples() -> list[InstancerSample]:
    rng = np.random.default_rng(11)
    out = []
    for f in FRAMES:
        q = rng.normal(size=(N, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        q = q.astype(np.float32)
        q[0] = ROT_Y_90  # known rotation on leaf 0 (ids[0] = 5)
        out.append(InstancerSample(
            frame=f,
            positions=rng.uniform(-3, 3, (N, 3)).astype(np.float32),
            orientations=q,
            velocities=rng.uniform(-2, 2, (N, 3)).astype(np.float32),
            angular_velocities=rng.uniform(-9, 9, (N, 3)).astype(np.float32)))
    return out


def camera_matrix(frame: int) -> np.ndarray:
    """Column-vector camera-to-world: yaw 30 degrees about +Y, moving along +X."""
    a = math.radians(30.0)
    m = np.eye(4)
    m[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    m[:3, 3] = [0.1 * (frame - 1000), 1.6, 8.0]
    return m


def make_cameras() -> list[CameraSample]:
    return [CameraSample(frame=f, camera_to_world=camera_matrix(f), focal_length_mm=35.0 + f - 1001,
                         horizontal_aperture_mm=36.0, vertical_aperture_mm=20.25,
                         clipping=(0.05, 1000.0), focus_distance=9.0, f_stop=2.8)
            for f in FRAMES]


def make_meta(**over) -> CacheMeta:
    kw = dict(shot_name="sh010", fps=FPS, frame_start=FRAMES[0], frame_end=FRAMES[-1],
              leafpipe_version="0.1.0", config_hash="cfg1234",
              command_line="leafpipe render sh010.yaml",
              shutter_open=-0.25, shutter_close=0.25, sun_direction=(0.3, 0.8, -0.2),
              sun_intensity=3.5, ground_size=40.0, ground_height=-0.5,
              set_meshes=[("rock 1", np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32),
                           [3], [0, 1, 2])],
              leaf_textures={"maple": "textures/maple.png", "oak": None})
    kw.update(over)
    return CacheMeta(**kw)


def write_chunks(out_dir: Path, sizes, meta=None, static=None, first=0, cameras=True):
    """Write chunks of the given sizes, starting at sample index ``first``."""
    meta, static = meta or make_meta(), static or make_static()
    samples, cams = make_samples(), make_cameras()
    i = first
    paths = []
    for size in sizes:
        chunk, cam_chunk = samples[i:i + size], cams[i:i + size]
        path = clip_path(out_dir, meta.shot_name, chunk[0].frame, chunk[-1].frame)
        paths.append(write_clip_layer(path, iter(chunk), static, meta,
                                      iter(cam_chunk) if cameras else None))
        i += size
    return paths


def build_shot(out_dir: Path, sizes=(2, 3, 1), root_format="usdc", texture=True, meta=None) -> Path:
    if texture:
        (out_dir / "textures").mkdir(parents=True, exist_ok=True)
        (out_dir / "textures" / "maple.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    write_chunks(out_dir, sizes, meta=meta)
    return stitch(out_dir, meta or make_meta(), make_static(), root_format=root_format)


@pytest.fixture(scope="module")
def shot(tmp_path_factory) -> Path:
    return build_shot(tmp_path_factory.mktemp("shot"))


@pytest.fixture(scope="module")
def single(tmp_path_factory) -> Path:
    return build_shot(tmp_path_factory.mktemp("single"), sizes=(6,))


def instancer(stage: Usd.Stage) -> UsdGeom.PointInstancer:
    return UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Leaves"))


# ---------------------------------------------------------------------------------------------

def test_stage_metadata(shot):
    stage = Usd.Stage.Open(str(shot))
    assert UsdGeom.GetStageUpAxis(stage) == "Y"
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (1001.0, 1006.0)
    assert stage.GetTimeCodesPerSecond() == float(FPS) == pytest.approx(23.976023976, abs=1e-9)
    assert stage.GetFramesPerSecond() == float(FPS)
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/World")
    data = stage.GetRootLayer().customLayerData["leafpipe"]
    assert data["version"] == "0.1.0" and data["configHash"] == "cfg1234"
    assert data["commandLine"] == "leafpipe render sh010.yaml" and data["shot"] == "sh010"
    assert data["fps"] == "24000/1001"
    assert "leafpipe render sh010.yaml" in stage.GetRootLayer().comment


def test_clip_layers_carry_their_frame_range(shot):
    ranges = []
    for p in sorted((shot.parent / "clips").glob("sh010.leaves.*.usdc")):
        layer = Sdf.Layer.FindOrOpen(str(p))
        assert layer.timeCodesPerSecond == layer.framesPerSecond == float(FPS)
        ranges.append((p.name, layer.startTimeCode, layer.endTimeCode))
    assert ranges == [("sh010.leaves.1001-1002.usdc", 1001, 1002),
                      ("sh010.leaves.1003-1005.usdc", 1003, 1005),
                      ("sh010.leaves.1006-1006.usdc", 1006, 1006)]


@pytest.mark.parametrize("sizes", [(6,), (2, 2, 2), (3, 3), (1, 2, 3)],
                         ids=lambda s: "x".join(map(str, s)))
def test_values_round_trip_every_frame(tmp_path, sizes):
    root = build_shot(tmp_path, sizes=sizes)
    static, samples = make_static(), make_samples()
    stage = Usd.Stage.Open(str(root))
    inst = instancer(stage)
    for s in samples:
        np.testing.assert_array_equal(np.array(inst.GetPositionsAttr().Get(s.frame)), s.positions)
        np.testing.assert_array_equal(np.array(inst.GetVelocitiesAttr().Get(s.frame)), s.velocities)
        np.testing.assert_allclose(np.array(inst.GetOrientationsAttr().Get(s.frame)),
                                   s.orientations, rtol=0, atol=Q_ATOL)
        np.testing.assert_allclose(np.array(inst.GetAngularVelocitiesAttr().Get(s.frame)),
                                   np.degrees(s.angular_velocities), rtol=1e-6)
        ids, back = read_sample(root, s.frame)
        np.testing.assert_array_equal(ids, static.leaf_id.astype(np.int64))
        np.testing.assert_array_equal(back.positions, s.positions)
        np.testing.assert_allclose(back.orientations, s.orientations, rtol=0, atol=Q_ATOL)
        np.testing.assert_allclose(back.angular_velocities, s.angular_velocities,
                                   rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.array(inst.GetScalesAttr().Get()), static.scales)
    assert list(inst.GetProtoIndicesAttr().Get()) == list(static.proto_index)


def test_quaternion_order_known_rotation(shot):
    """Leaf 0 is rotated 90 degrees about +Y: its local +X must land on world -Z."""
    stage = Usd.Stage.Open(str(shot))
    inst = instancer(stage)
    q = inst.GetOrientationsAttr().Get(1001)[0]
    assert isinstance(q, Gf.Quath)
    x_world = Gf.Rotation(Gf.Quatd(q)).TransformDir(Gf.Vec3d(1, 0, 0))
    np.testing.assert_allclose(np.array(x_world), [0, 0, -1], atol=2e-3)
    # Through USD's own instance transforms (row-vector: scale, rotate, translate).
    m = inst.ComputeInstanceTransformsAtTime(1001, 1001)[0]
    d = np.array(m.TransformDir(Gf.Vec3d(1, 0, 0)))
    np.testing.assert_allclose(d / np.linalg.norm(d), [0, 0, -1], atol=2e-3)


def test_instance_transforms_match_scipy_reference(shot):
    """Every leaf and frame: USD's instance matrix == T R(xyzw, scipy) S on the quad corners."""
    stage = Usd.Stage.Open(str(shot))
    inst = instancer(stage)
    static = make_static()
    corners = np.array([[-0.5, 0, 0.5], [0.5, 0, 0.5], [0.5, 0, -0.5], [-0.5, 0, -0.5]])
    for s in make_samples():
        mats = inst.ComputeInstanceTransformsAtTime(s.frame, s.frame)
        rot = Rotation.from_quat(s.orientations.astype(np.float64))  # scipy: scalar last
        for i, m in enumerate(mats):
            want = rot[i].apply(corners * static.scales[i]) + s.positions[i]
            got = np.array([m.Transform(Gf.Vec3d(*c)) for c in corners])
            # float16 quaternion: <= 1e-3 per component, x2 as USD does not renormalise, times
            # the largest leaf size 0.12 m.
            np.testing.assert_allclose(got, want, atol=1e-3 * 2 * 0.12 + 1e-6)


def test_ids_are_static_and_stable(shot):
    stage = Usd.Stage.Open(str(shot))
    ids_attr = instancer(stage).GetIdsAttr()
    assert ids_attr.GetNumTimeSamples() == 0
    assert instancer(stage).GetPositionsAttr().GetTimeSamples() == [float(f) for f in FRAMES]
    for f in FRAMES:
        ids, pos = read_positions(shot, f)
        assert ids.dtype == np.int64
        np.testing.assert_array_equal(ids, [5, 17, 3, 42, 8, 1000, 77])
        assert pos.shape == (N, 3)


def test_chunked_equals_single_chunk(shot, single):
    a, b = Usd.Stage.Open(str(shot)), Usd.Stage.Open(str(single))
    ia, ib = instancer(a), instancer(b)
    cam_a, cam_b = (UsdGeom.Camera(s.GetPrimAtPath("/World/Camera")) for s in (a, b))
    # Frames and quarter frames (shutter -0.25..0.25), also across the chunk boundaries
    # 1002|1003 and 1005|1006, where USD brackets samples from two clips.
    for t in np.arange(1001.0, 1006.01, 0.25):
        for name in ("positions", "orientations", "velocities", "angularVelocities", "extent",
                     "ids", "scales", "protoIndices", "primvars:displayColor"):
            va = ia.GetPrim().GetAttribute(name).Get(t)
            vb = ib.GetPrim().GetAttribute(name).Get(t)
            assert va is not None and va == vb, (name, t)
        ma = np.array(ia.ComputeInstanceTransformsAtTime(t, t))
        mb = np.array(ib.ComputeInstanceTransformsAtTime(t, t))
        np.testing.assert_allclose(ma, mb, rtol=0, atol=1e-6, err_msg=f"t={t}")
        np.testing.assert_allclose(np.array(cam_a.ComputeLocalToWorldTransform(t)),
                                   np.array(cam_b.ComputeLocalToWorldTransform(t)), atol=1e-9)


def test_authored_extent_bounds_instances(shot):
    stage = Usd.Stage.Open(str(shot))
    inst = instancer(stage)
    for f in FRAMES:
        authored = np.array(inst.GetExtentAttr().Get(f))
        computed = np.array(inst.ComputeExtentAtTime(f, f))  # from the prototypes' extents
        np.testing.assert_allclose(authored, computed, rtol=0, atol=1e-5)


def test_camera_column_vector_matrix_and_lens(shot):
    stage = Usd.Stage.Open(str(shot))
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    assert cam.GetShutterOpenAttr().Get() == -0.25 and cam.GetShutterCloseAttr().Get() == 0.25
    for c in make_cameras():
        m = cam.ComputeLocalToWorldTransform(c.frame)
        np.testing.assert_allclose(np.array(m.ExtractTranslation()), c.camera_to_world[:3, 3],
                                   atol=1e-9)
        view = np.array(m.TransformDir(Gf.Vec3d(0, 0, -1)))  # the camera looks down local -Z
        np.testing.assert_allclose(view, -c.camera_to_world[:3, 2], atol=1e-9)
        g = cam.GetCamera(c.frame)
        assert g.focalLength == pytest.approx(c.focal_length_mm)
        assert (g.horizontalAperture, g.verticalAperture) == pytest.approx((36.0, 20.25))
        assert (g.clippingRange.min, g.clippingRange.max) == pytest.approx((0.05, 1000.0))
        assert (g.focusDistance, g.fStop) == pytest.approx((9.0, 2.8))
    # Interpolates across the chunk boundary 1002|1003 (camera samples live in the root).
    mid = cam.ComputeLocalToWorldTransform(1002.5).ExtractTranslation()
    assert mid[0] == pytest.approx(0.25)


def test_tint_is_a_per_instance_primvar(shot):
    stage = Usd.Stage.Open(str(shot))
    pv = UsdGeom.PrimvarsAPI(instancer(stage)).GetPrimvar("displayColor")
    assert pv.GetInterpolation() == UsdGeom.Tokens.vertex
    np.testing.assert_array_equal(np.array(pv.Get()), make_static().tint)


def test_sun_ground_and_set(shot):
    stage = Usd.Stage.Open(str(shot))
    sun = UsdLux.DistantLight(stage.GetPrimAtPath("/World/Sun"))
    assert sun.GetIntensityAttr().Get() == pytest.approx(3.5)
    emit = np.array(sun.ComputeLocalToWorldTransform(0).TransformDir(Gf.Vec3d(0, 0, -1)))
    d = np.array([0.3, 0.8, -0.2]) / np.linalg.norm([0.3, 0.8, -0.2])
    np.testing.assert_allclose(emit, -d, atol=1e-6)  # light travels away from the sun
    pts = np.array(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Ground")).GetPointsAttr().Get())
    normal = np.cross(pts[1] - pts[0], pts[2] - pts[1])
    np.testing.assert_allclose(normal / np.linalg.norm(normal), [0, 1, 0], atol=1e-7)
    np.testing.assert_array_equal(pts[:, 1], -0.5)
    assert np.ptp(pts[:, 0]) == 40.0
    assert UsdGeom.Mesh(stage.GetPrimAtPath("/World/Set/rock_1"))


def test_colours_and_lights_from_the_meta(tmp_path):
    from pxr import UsdShade

    meta = make_meta(ground_colour=(0.1, 0.2, 0.3), set_colours={"rock 1": (0.5, 0.4, 0.3)},
                     sun_intensity=0.0, dome_intensity=5000.0, dome_colour=(0.8, 0.9, 1.2))
    stage = Usd.Stage.Open(str(build_shot(tmp_path, meta=meta)))
    for path, rgb in (("/World/Ground", (0.1, 0.2, 0.3)), ("/World/Set/rock_1", (0.5, 0.4, 0.3))):
        prim = stage.GetPrimAtPath(path)
        np.testing.assert_allclose(UsdGeom.Gprim(prim).GetDisplayColorAttr().Get()[0], rgb, rtol=1e-7)
        mat = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
        np.testing.assert_allclose(mat.ComputeSurfaceSource()[0].GetInput("diffuseColor").Get(), rgb, rtol=1e-7)
    assert not stage.GetPrimAtPath("/World/Sun")                     # no sun of intensity 0
    dome = UsdLux.DomeLight(stage.GetPrimAtPath("/World/Sky"))
    assert dome.GetIntensityAttr().Get() == 5000.0
    np.testing.assert_allclose(dome.GetColorAttr().Get(), (0.8, 0.9, 1.2), rtol=1e-7)
    assert validate(tmp_path / "sh010.usdc") == []


@pytest.mark.parametrize("root_format", ["usdc", "usda"])
def test_validation_is_clean(tmp_path, root_format):
    root = build_shot(tmp_path, root_format=root_format)
    assert validate(root) == []


def test_validation_reports_missing_texture(tmp_path):
    root = build_shot(tmp_path, texture=False)
    errors = validate(root)
    assert any("maple.png" in e for e in errors), errors


def test_root_format_text_or_binary(tmp_path):
    text = build_shot(tmp_path / "a", root_format="usda")
    binary = build_shot(tmp_path / "c", root_format="usdc")
    assert text.suffix == ".usda" and text.read_bytes().startswith(b"#usda 1.0")
    assert binary.suffix == ".usdc" and binary.read_bytes().startswith(b"PXR-USDC")
    with pytest.raises(InputError, match="usdc, usda"):
        stitch(tmp_path / "a", make_meta(), make_static(), root_format="abc")


def test_missing_clip_names_the_frames(tmp_path):
    paths = write_chunks(tmp_path, (2, 2, 2))
    paths[1].unlink()  # frames 1003:1004
    with pytest.raises(InputError, match=r"missing clips for frames 1003:1004"):
        stitch(tmp_path, make_meta(), make_static())
    assert not (tmp_path / "sh010.usdc").exists()


def test_missing_last_frames(tmp_path):
    write_chunks(tmp_path, (2, 3))  # 1001:1005 only
    with pytest.raises(InputError, match=r"frames 1006 "):
        stitch(tmp_path, make_meta(), make_static())


def _shifted(samples, dx: float):
    """The same frames with every leaf moved ``dx`` along x (to tell layers apart)."""
    return [dataclasses.replace(x, positions=x.positions + np.float32(dx)) for x in samples]


def _age(path: Path, seconds: float) -> None:
    """Make a layer ``seconds`` older (its modification time: what "newer" means)."""
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns - int(seconds * 1e9)))


def test_overlapping_clips_give_each_frame_from_the_newest(tmp_path):
    """Layers of two chunkings overlap: each frame comes from the newest complete layer holding it
    (the camera too), sub-frames interpolate across the switch, and making the other layer the
    newer one switches the frames to it."""
    s = make_samples()
    paths = write_chunks(tmp_path, (3, 3))                       # 1001-1003, 1004-1006
    other = clip_path(tmp_path, "sh010", 1003, 1004)
    write_clip_layer(other, iter(_shifted(s[2:4], 10.0)), make_static(), make_meta(), iter(make_cameras()[2:4]))
    for p in paths:
        _age(p, 60)
    root = stitch(tmp_path, make_meta(), make_static())
    want = {f: x.positions for f, x in zip(FRAMES, s, strict=True)}
    want.update({1003: s[2].positions + 10, 1004: s[3].positions + 10})
    for f in FRAMES:
        np.testing.assert_array_equal(read_positions(root, f)[1], want[f])
    np.testing.assert_allclose(read_positions(root, 1002.5)[1], 0.5 * (want[1002] + want[1003]), rtol=0, atol=1e-6)
    np.testing.assert_allclose(read_positions(root, 1004.5)[1], 0.5 * (want[1004] + want[1005]), rtol=0, atol=1e-6)
    stage = Usd.Stage.Open(str(root))
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    assert [cam.GetFocalLengthAttr().Get(f) for f in FRAMES] == [35.0 + f - 1001 for f in FRAMES]
    assert cam.GetFocalLengthAttr().GetTimeSamples() == FRAMES
    stage = None
    _age(other, 120)                                              # now the oldest: the first chunking wins
    root = stitch(tmp_path, make_meta(), make_static())
    for f, x in zip(FRAMES, s, strict=True):
        np.testing.assert_array_equal(read_positions(root, f)[1], x.positions)


def test_clean_up_removes_a_layer_only_when_newer_layers_hold_all_its_frames(tmp_path):
    """A chunk layer is removed only once every frame of it is in a newer complete layer; an older
    layer never removes a newer one; a damaged layer is reported and removed like any other."""
    from leafpipe.usd.clips import retire_covered

    def retire(path, **kw):
        return sorted(p.name for p in retire_covered(path, "sh010", "cfg1234", N, **kw))

    def single(i):
        return write_clip_layer(clip_path(tmp_path, "sh010", FRAMES[i], FRAMES[i]), iter(s[i:i + 1]), make_static(),
                                make_meta())

    s = make_samples()
    (long,) = write_chunks(tmp_path, (3,))                        # 1001-1003
    _age(long, 60)
    assert retire(single(0)) == [] and retire(single(1)) == []    # 1003 is still the long layer's alone
    assert retire(single(2)) == [long.name]                       # now every frame of it is newer elsewhere
    # a newer layer removes the older ones it covers; an older one never removes a newer one
    singles = [clip_path(tmp_path, "sh010", f, f) for f in FRAMES[:3]]
    (long,) = write_chunks(tmp_path, (3,))
    assert retire(long) == sorted(p.name for p in singles)
    for i in range(3):
        _age(single(i), 60)
        assert retire(singles[i]) == [] and long.exists()
    # a damaged layer is reported, and removed once newer complete layers hold its frames
    bad = clip_path(tmp_path, "sh010", 1002, 1003)
    bad.write_bytes(b"PXR-USDC" + bytes(200))
    _age(bad, 90)
    seen = []
    assert retire(long, on_damaged=seen.append) == sorted([bad.name, *(p.name for p in singles)])
    assert [c.path.name for c in seen] == [bad.name] and seen[0].problem
    assert sorted(p.name for p in (tmp_path / "clips").iterdir()) == [long.name]


def test_a_damaged_layer_gives_no_frames(tmp_path):
    paths = write_chunks(tmp_path, (2, 2, 2))
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[: len(data) // 2])                  # truncated: pxr raises on it
    with pytest.raises(InputError, match=r"missing clips for frames 1003:1004 .*sh010\.leaves\.1003-1004\.usdc: "
                                         r"damaged \(Sdf crate file corrupt"):
        stitch(tmp_path, make_meta(), make_static())
    write_clip_layer(clip_path(tmp_path, "sh010", 1003, 1003), iter(make_samples()[2:3]), make_static(), make_meta(),
                     iter(make_cameras()[2:3]))
    write_clip_layer(clip_path(tmp_path, "sh010", 1004, 1004), iter(make_samples()[3:4]), make_static(), make_meta(),
                     iter(make_cameras()[3:4]))
    seen = []
    root = stitch(tmp_path, make_meta(), make_static(), on_damaged=seen.append)
    assert [c.path for c in seen] == [paths[1]]
    for f, x in zip(FRAMES, make_samples(), strict=True):
        np.testing.assert_array_equal(read_positions(root, f)[1], x.positions)


def test_stale_chunk_from_another_config(tmp_path):
    write_chunks(tmp_path, (3,))
    write_chunks(tmp_path, (3,), first=3, meta=make_meta(config_hash="other"))
    with pytest.raises(InputError, match=r"clip layers of another config of shot sh010 hold frames asked for: "
                                         r"sh010\.leaves\.1004-1006\.usdc \(1004:1006\) \(written for config other"):
        stitch(tmp_path, make_meta(), make_static())


def test_interrupted_write_leaves_no_file(tmp_path):
    final = clip_path(tmp_path, "sh010", 1001, 1002)
    final.parent.mkdir(parents=True)
    final.write_bytes(b"previous complete version")
    seen_tmp = []

    def failing():
        for s in make_samples()[:2]:
            yield s
            seen_tmp.extend(final.parent.glob(".sh010.leaves.1001-1002.tmp-*.usdc"))  # streamed to temp
        raise RuntimeError("simulation crashed")

    with pytest.raises(RuntimeError, match="simulation crashed"):
        write_clip_layer(final, failing(), make_static(), make_meta())
    assert seen_tmp, "frames were not streamed to a temp layer next to the final path"
    assert final.read_bytes() == b"previous complete version"
    assert sorted(p.name for p in final.parent.iterdir()) == [final.name]

    final.unlink()
    with pytest.raises(RuntimeError):
        write_clip_layer(final, failing(), make_static(), make_meta())
    assert list(final.parent.iterdir()) == []


def test_rewrite_after_a_failure_whose_traceback_is_kept(tmp_path):
    """A failed write's layer outlives it while its exception is held; the path stays writable."""
    final = clip_path(tmp_path, "sh010", 1001, 1002)

    def failing():
        yield make_samples()[0]
        raise RuntimeError("simulation crashed")

    with pytest.raises(RuntimeError) as kept:
        write_clip_layer(final, failing(), make_static(), make_meta())
    write_clip_layer(final, iter(make_samples()[:2]), make_static(), make_meta())
    assert kept.value.__traceback__ is not None
    assert sorted(p.name for p in final.parent.iterdir()) == [final.name]
    layer = Sdf.Layer.OpenAsAnonymous(str(final))
    assert layer.ListTimeSamplesForPath("/World/Leaves.positions") == [1001.0, 1002.0]


def test_sub_frames_interpolate_across_chunk_boundaries(shot):
    s = make_samples()
    _, mid = read_positions(shot, 1002.5)  # last frame of chunk 1001:1002, first of 1003:1005
    np.testing.assert_allclose(mid, 0.5 * (s[1].positions + s[2].positions), rtol=0, atol=1e-6)
