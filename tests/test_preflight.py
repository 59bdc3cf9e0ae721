"""`leafpipe validate` as the pre-flight: what would fail later fails here, exit 2, one located line,
no Python warning, nothing written. Each case runs the real CLI in a subprocess with warnings made
visible (-W default), so a stray numpy/pydantic warning would show up on stderr."""

from __future__ import annotations


import pytest

from conftest import SCENES, leafpipe, refused

DEFAULT = str(SCENES / "default.yaml")


@pytest.mark.slow
@pytest.mark.parametrize("overrides, fragment", [
    (["-D", "set=[{name: rock, file: no_such_rock.ply}]"], "set[0].file: mesh file"),
    (["-D", "lighting.type=envmap", "-D", "lighting.envmap=no_such_sky.exr"], "lighting.envmap: environment map"),
    (["-D", "simulation.dataset=no_such_dataset.npz"], "no_such_dataset.npz"),
    (["-D", "ground.height=10"], "emitters[3] (overhang): the canopy (top at y = 8 m) lies entirely below"),
    (["-D", "leaves.species.0.weight=0", "-D", "leaves.species.1.weight=0", "-D", "leaves.species.2.weight=0"],
     "leaves: species weights must have a positive sum"),
    (["-D", "wind.strength=.nan"], "wind.strength: Input should be a finite number"),
    (["-D", "leaves.fall_speed_scale={min: 0, max: 1}"], "leaves.fall_speed_scale.min: must be > 0"),
    (["-D", "set=[{name: oak_tree_bark, file: rock.ply}]"], "set[0].name: 'oak_tree_bark' is the name of an object leafpipe makes"),
    (["-D", "camera.position=[0, 1.9, -2.5]"], "equals its target"),
    (["-D", "camera.up=[0, 0.2, -12]"], "parallel to the view direction"),
    (["-D", "wind.direction=[0, 1, 0]"], "horizontal"),
    (["-D", "emitters.0.release.end_s=-21"], "emitters[0].release.end_s: release.end_s (-21.0) is before release.start_s"),
    (["-D", "emitters.0.release.start_s=-21"], "emitters[0].release.start_s: -21 s is before the simulation starts"),
    (["-D", "render.spp", "4"], "-D render.spp: expected KEY.PATH=VALUE"),
    # bad input a new user tried (issue 20): one line each, before any work
    (["-D", "outputs.exr.path=renders/garden.exr"],
     "outputs.exr.path: the path has no #### frame placeholder (got 'renders/garden.exr')"),
    (["-D", "ground.height=1.7"], "camera.position: the camera (y = 1.7 m) is at or below the ground "
                                  "(ground.height = 1.7 m) (got [0.0, 1.7, 9.5])"),
    (["-D", "camera.keyframes=[{frame: 1001, position: [0, 1.7, 9.5], target: [0, 1.9, 0]}, "
            "{frame: 1072, position: [3, -0.2, 9], target: [0, 1.9, 0]}]"],
     "camera.keyframes[1].position: the camera (y = -0.2 m) is at or below the ground"),
    (["-D", "camera.keyframes=[{frame: 1, position: [0, 1.7, 9.5], target: [0, 1.9, 0]}, "
            "{frame: 72, position: [3, 1.7, 9], target: [0, 1.9, 0]}]"],
     "camera.keyframes[0].frame: frame 1 lies outside the shot's frames 1001:1072, beyond the key at frame 72"),
    (["-D", "camera.keyframes=[{frame: 1001, position: [0, 1.7, 9.5], target: [0, 1.9, 0]}, "
            "{frame: 1080, position: [3, 1.7, 9], target: [0, 1.9, 0]}, "
            "{frame: 1090, position: [4, 1.7, 9], target: [0, 1.9, 0]}]"],
     "camera.keyframes[2].frame: frame 1090 lies outside the shot's frames 1001:1072, beyond the key at frame 1080"),
    (["-D", "camera.keyframes=[{frame: 1100, position: [0, 1.7, 9.5], target: [0, 1.9, 0]}]"],
     "camera.keyframes[0].frame: frame 1100 lies outside the shot's frames 1001:1072, with no key at or before "
     "frame 1072"),
    (["-D", "camera.keyframes=[{frame: 1010, position: [0, 1.7, 9.5], target: [0, 1.9, 0]}, "
            "{frame: 1010, position: [3, 1.7, 9], target: [0, 1.9, 0]}]"],
     "camera.keyframes[1].frame: two camera keys at frame 1010"),
])
def test_validate_refuses(overrides, fragment):
    assert fragment in refused("validate", DEFAULT, *overrides)


@pytest.mark.slow
@pytest.mark.parametrize("command", ["render", "cache", "simulate"])
def test_commands_run_the_same_preflight(command, tmp_path):
    """render, cache and simulate refuse what validate refuses, before writing anything."""
    out = ["-o", str(tmp_path / "s.npz")] if command == "simulate" else ["--out", str(tmp_path / "o")]
    for ov, fragment in ((["-D", "camera.position=[0, -1, 9.5]"], "camera.position: the camera (y = -1 m)"),
                         (["-D", "outputs.exr.path=garden.exr"], "outputs.exr.path: the path has no ####")):
        assert fragment in refused(command, DEFAULT, "--frames", "1001", *ov, *out)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("frames", [(1001, 1072), (990, 1072), (1001, 1100), (990, 1100), (1000, 1001),
                                    (1072, 1073), (1000, 1073), (1040,)])
def test_camera_keys_that_shape_the_shot_are_accepted(frames):
    """Keys in the shot's frames, and the nearest key beyond each end with a key on the shot's side
    of it (it sets the motion into the first or out of the last frame), are valid; the path between
    keys is a blend of their positions, so keys above the ground keep the camera above it."""
    from leafpipe.config import validate_dict

    keys = [{"frame": f, "position": [0.1 * k, 0.01 + k, 9.0], "target": [0, 1, 0]} for k, f in enumerate(frames)]
    shot = validate_dict({"version": 2, "name": "k", "frames": {"start": 1001, "end": 1072},
                          "emitters": [{"name": "t", "center": [0, 3, 0], "radii": [1, 1, 1]}],
                          "camera": {"keyframes": keys}}, file="<test>")
    assert [k.frame for k in shot.camera.keyframes] == list(frames)


def test_the_camera_ground_check_is_the_flat_grounds():
    """Under a terrain (mesh or height map) ground.height is no floor: a camera below it is not
    refused by the schema (the terrain's surface is only known from its file)."""
    from leafpipe.config import validate_dict
    from leafpipe.errors import ConfigError

    base = {"version": 2, "name": "g", "emitters": [{"name": "t", "center": [0, 8, 0], "radii": [1, 1, 1]}],
            "camera": {"position": [0, 1, 9], "target": [0, 1, 0]}}
    with pytest.raises(ConfigError, match="camera.position: the camera"):
        validate_dict({**base, "ground": {"height": 2.0}}, file="<test>")
    for terrain in ({"mesh": {"file": "t.obj", "translate": [0, -5, 0]}},
                    {"heightmap": {"file": "h.exr", "size_m": 10, "height_m": 1}}):
        validate_dict({**base, "ground": {"height": 2.0, **terrain}}, file="<test>")


@pytest.mark.slow
def test_corrupt_set_piece_and_dataset_are_refused(tmp_path):
    bad = tmp_path / "rock.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    assert "cannot read mesh" in refused("validate", DEFAULT, "-D", f"set=[{{name: rock, file: {bad}}}]")
    npz = tmp_path / "d.npz"
    npz.write_bytes(b"PK\x03\x04 not really a zip")
    assert str(npz) in refused("validate", DEFAULT, "-D", f"simulation.dataset={npz}")


def test_typo_gets_did_you_mean_at_its_line(tmp_path):
    text = (SCENES / "default.yaml").read_text()
    line = next(i for i, t in enumerate(text.splitlines(), 1) if t.startswith("emitters:"))
    shot = tmp_path / "typo.yaml"
    shot.write_text(text.replace("emitters:", "emiters:"))
    msg = refused("validate", str(shot))
    assert msg.startswith(f"leafpipe: {shot}:{line}: emiters: unknown key (did you mean 'emitters'?)"), msg


def test_alias_bomb_is_refused_at_once(tmp_path):
    """Nested aliases would expand to 9^7 items; the file is refused by the event scan, before
    anything is built (the test would hang on the old loader)."""
    rows = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for prev, name in zip("abcdef", "bcdefg", strict=True):
        rows.append(f"{name}: &{name} [" + ", ".join([f"*{prev}"] * 9) + "]")
    shot = tmp_path / "bomb.yaml"
    shot.write_text("version: 1\n" + "\n".join(rows) + "\n")
    rc, _, err = leafpipe("validate", str(shot))
    assert rc == 2 and f"{shot}:2: YAML anchors and aliases" in err


def test_validate_summary():
    rc, out, err = leafpipe("validate", DEFAULT, "--leaves", "1000")
    assert rc == 0 and err == ""
    # render: 1000 x 2400 B + 480 x 270 pixels x 2000 B + 320 MiB + the tree assets' 20.6 MiB, and 20.6
    # more as colliders = 611 MiB
    assert out.strip() == (f"{DEFAULT}: ok (shot 'garden', frames 1001:1072 at 24 fps, 1000 leaves, "
                           "~611 MiB to render, ~243 MiB to simulate or cache)")


@pytest.mark.slow
def test_farm_memory_is_the_workers(tmp_path):
    """9M leaves need ~20.7 GiB to render: refused for a 16 GiB node (the default), accepted for 64."""
    assert "80% of the worker's 16.0 GiB" in refused("farm", "openjd", DEFAULT, "--leaves", "9000000",
                                                     "-o", str(tmp_path / "b"))
    assert not (tmp_path / "b").exists()
    rc, out, err = leafpipe("farm", "openjd", DEFAULT, "--leaves", "9000000", "--worker-memory", "64",
                            "-o", str(tmp_path / "b"))
    assert rc == 0, err
    assert "~20.7 GiB to render" in out and "of the worker's 64 GiB" in out


def test_cuda_without_a_gpu_is_one_line():
    import drjit as dr

    if dr.has_backend(dr.JitBackend.CUDA):
        pytest.skip("this machine has CUDA")
    assert "cuda" in refused("validate", DEFAULT, "--backend", "cuda").lower()


@pytest.mark.slow
@pytest.mark.parametrize("args, fragment", [
    (["bench", "quality", DEFAULT, "--frame", "5"], "--frame: frame 5 is outside the shot's range 1001:1072"),
    (["bench", "frame", DEFAULT, "--frame", "99999"], "--frame: frame 99999 is outside"),
    (["bench", "table2", "--counts", "0,a"], "--counts: expected positive leaf counts"),
    (["asset", "tree", "--species", "oak", "--seed", "-1", "-o", "t.ply"], "--seed: must be >= 0"),
])
def test_bench_and_asset_options_refused(args, fragment):
    assert fragment in refused(*args)


@pytest.mark.parametrize("args, fragment", [
    (["render", DEFAULT, "--spp", "x"], "leafpipe render: argument --spp: invalid int value: 'x'"),
    (["asset", "tree", "--species", "elm", "-o", "t.ply"], "leafpipe asset tree: argument --species: invalid choice"),
    (["bench"], "leafpipe bench: the following arguments are required: ACTION"),
])
def test_option_errors_are_one_line(tmp_path, args, fragment):
    """argparse's own refusals keep the contract too: one line (no usage block), exit 2."""
    rc, out, err = leafpipe(*args, cwd=tmp_path)
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1 and fragment in err, err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("movie", [False, True])
def test_preview_of_exrs_without_a_beauty_is_refused(tmp_path, movie):
    """`preview` (PNGs or --movie) of EXRs that hold no R, G, B: one line naming the file, exit 2,
    nothing written."""
    import numpy as np
    import OpenEXR

    src = tmp_path / "src"
    src.mkdir()
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"Z": np.zeros((4, 4), np.float32)}).write(str(src / "s.1001.exr"))
    out = ["--movie", str(tmp_path / "m.mp4")] if movie else ["-o", str(tmp_path / "png")]
    assert "s.1001.exr: no R/G/B channel" in refused("preview", str(src), *out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]


# ----------------------------------------------------------------------------- assets that lie (issue 21, 5)
def _asset_shot(tmp_path, from_mesh: str, extra: str = "") -> str:
    shot = tmp_path / "shot.yaml"
    shot.write_text("version: 2\nname: lie\nframes: {start: 1, end: 4, fps: 24}\nleaves: {count: 3}\nemitters:\n"
                    f"  - {{name: tree, from_mesh: {from_mesh}}}\n"
                    "  - {name: bush, center: [3.0, 2.0, 0.0], radii: [0.5, 0.5, 0.5]}\n" + extra)
    return str(shot)


CARD = [[-0.05, 2.0, 0.0], [0.05, 2.0, 0.0], [0.05, 2.1, 0.0], [-0.05, 2.1, 0.0]]
BARK_TRI = [[-0.2, 0.0, 0.0], [0.2, 0.0, 0.0], [0.2, 1.6, 0.0]]


def _ply(path, cards, bark=BARK_TRI):
    """A PLY asset through meshio: one bark triangle, the cards as quads."""
    import meshio
    import numpy as np

    pts = np.concatenate([np.asarray(bark, float), np.asarray(cards, float).reshape(-1, 3)])
    quads = 3 + np.arange(4 * len(cards), dtype=np.int32).reshape(-1, 4)
    meshio.write(str(path), meshio.Mesh(pts, [("triangle", np.array([[0, 1, 2]], np.int32)), ("quad", quads)]),
                 binary=True)
    return path.name


def _usd(path, points=None, positions=None, quats=None):
    """A USD asset: /T/Cards, a Mesh of ``points`` (one quad), or /T/Leaves, a PointInstancer."""
    import numpy as np
    from pxr import Gf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(path))
    if points is not None:
        m = UsdGeom.Mesh.Define(stage, "/T/Cards")
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, np.float32)))
        m.CreateFaceVertexCountsAttr([4])
        m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    else:
        inst = UsdGeom.PointInstancer.Define(stage, "/T/Leaves")
        inst.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(positions, np.float32)))
        inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(np.array([[0.1, 1, 0.1]] * len(positions), np.float32)))
        if quats is not None:
            inst.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(*q) for q in quats]))
        inst.CreateProtoIndicesAttr([0] * len(positions))
    stage.Save()
    return path.name


NAN = float("nan")


@pytest.mark.slow
@pytest.mark.parametrize("case, fragment", [
    ("ply_card", "emitters[0].from_mesh.file: a.ply: card 1 corner 2 has a non-finite coordinate: (0.35, nan, 0)"),
    ("ply_bark", "emitters[0].from_mesh.file: a.ply: a bark vertex has a non-finite coordinate: (nan, 1.6, 0)"),
    ("usd_point", "emitters[0].from_mesh.file: a.usda: card 0 corner 1 has a non-finite coordinate"),
    ("instancer_position", "emitters[0].from_mesh.cards: a.usda: prim /T/Leaves: point 1 has a non-finite "
                           "position: (nan, 2, 0)"),
    ("instancer_orientation", "emitters[0].from_mesh.cards: a.usda: prim /T/Leaves: point 0 has a non-finite "
                              "orientation: (nan, 0, 0, 0)"),
    ("scale_1e30", "emitters[0].from_mesh.scale: Input should be less than or equal to 1000000"),
    ("scale_1e300", "emitters[0].from_mesh.scale: Input should be less than or equal to 1000000"),
    ("placed_far", "emitters[0].from_mesh.scale: a.ply: card 0 corner 0 has a coordinate beyond 1e+06 m once "
                   "placed (from_mesh.scale 1e+06, translate [0.0, 0.0, 0.0]): (-50000, 2e+06, 0)"),
    ("set_placed_far", "set[0].scale: rock.obj: a vertex lies beyond 1e+06 m once placed (scale 1000, "
                       "translate [0.0, 0.0, 0.0]): (0, 1e+07, 0)"),
    ("set_translate", "set[0].translate[1]: Input should be less than or equal to 1000000"),
])
def test_non_finite_and_overflowing_assets_are_refused(tmp_path, case, fragment):
    """NaN geometry in an asset (a PLY card corner or bark vertex, a USD Mesh point, a
    PointInstancer position or orientation) and placements that overflow leafpipe's float32
    positions are one located line naming the shot file, the key, the asset and the value: no
    numpy warning (scale 1e300 gave a RuntimeWarning), no NaN leaf or USD point later."""
    fm, extra = "{file: a.ply}", ""
    if case == "ply_card":
        second = [[x + 0.3, y, z] for x, y, z in CARD]
        second[2][1] = NAN
        _ply(tmp_path / "a.ply", [CARD, second])
    elif case == "ply_bark":
        _ply(tmp_path / "a.ply", [CARD], bark=[[-0.2, 0, 0], [0.2, 0, 0], [NAN, 1.6, 0]])
    elif case == "usd_point":
        _usd(tmp_path / "a.usda", points=[CARD[0], [NAN, 2.0, 0.0], CARD[2], CARD[3]])
        fm = "{file: a.usda, cards: /T/Cards}"
    elif case.startswith("instancer"):
        bad = case.endswith("position")
        _usd(tmp_path / "a.usda", positions=[[0, 2, 0], [NAN if bad else 0, 2, 0]],
             quats=None if bad else [(NAN, 0, 0, 0), (1, 0, 0, 0)])
        fm = "{file: a.usda, cards: /T/Leaves}"
    else:
        _ply(tmp_path / "a.ply", [CARD])
        (tmp_path / "rock.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1e4 0\nf 1 2 3\n")
        fm = {"scale_1e30": "{file: a.ply, scale: 1e30}", "scale_1e300": "{file: a.ply, scale: 1.0e+300}",
              "placed_far": "{file: a.ply, scale: 1000000}"}.get(case, fm)
        extra = {"set_placed_far": "set: [{name: rock, file: rock.obj, scale: 1000}]\n",
                 "set_translate": "set: [{name: rock, file: rock.obj, translate: [0, 1.0e+300, 0]}]\n"}.get(case, "")
    shot = _asset_shot(tmp_path, fm, extra)
    line = refused("validate", shot)
    assert line.startswith(f"leafpipe: {shot}:") and fragment in line, line


def test_a_nan_card_is_degenerate():
    """The degenerate-card check holds for NaN (``width < 1e-6`` is false for NaN)."""
    import numpy as np

    from leafpipe.scene.asset import AssetReadError, card_frames

    corners = np.array([CARD, CARD], float)
    corners[1, 1, 0] = NAN
    with pytest.raises(AssetReadError, match="card 1 is degenerate"):
        card_frames(corners)


# ----------------------------------------------------------------------------- memory of pixels (issue 21, 6)
@pytest.mark.slow
def test_render_memory_counts_pixels(tmp_path):
    """The render estimate grows by 2000 bytes a pixel (README: measured 1.3 kB at 1 spp, 1.9 kB
    at 64), so 16384 x 16384 is refused at render.resolution where 32 x 18 passes; the farm node's
    memory is checked the same way (--worker-memory)."""
    from leafpipe.config import load_shot, memory_estimate_bytes

    small = load_shot(DEFAULT, ["render.resolution=[32, 18]"]).shot
    big = load_shot(DEFAULT, ["render.resolution=[4096, 2048]"], memory_bytes=1 << 40).shot
    assert memory_estimate_bytes(big) - memory_estimate_bytes(small) == (4096 * 2048 - 32 * 18) * 2000
    for w in ("simulate", "features"):
        assert memory_estimate_bytes(big, workload=w) == memory_estimate_bytes(small, workload=w)
    line = refused("validate", DEFAULT, "-D", "render.resolution=[16384, 16384]")
    assert "(-D render.resolution=[16384, 16384]): render.resolution: resolution needs about 500.5 GiB to render" \
        in line and "(got [16384, 16384], expected at most " in line
    # 4096 x 4096 x 2000 B + 85000 x 2400 B + 320 MiB + 41 MiB of trees = 31.8 GiB
    assert "render.resolution: resolution needs about 31.8 GiB to render" in refused(
        "farm", "openjd", DEFAULT, "-D", "render.resolution=[4096, 4096]", "-o", str(tmp_path / "b"))
    rc, out, err = leafpipe("farm", "openjd", DEFAULT, "-D", "render.resolution=[4096, 4096]",
                            "--worker-memory", "64", "-o", str(tmp_path / "b"))
    assert rc == 0 and "~31.8 GiB to render" in out, err


@pytest.mark.slow
def test_render_memory_estimate_covers_the_measured_peak(tmp_path):
    """A 768 x 768 frame of 200 leaves, peak resident memory of the real process (wait4): the
    estimate covers it, by less than 2x (the per-pixel buffers dominate: the estimate without them
    is half the peak)."""
    import os
    import subprocess
    import sys

    from leafpipe.config import load_shot, memory_estimate_bytes

    shot = tmp_path / "s.yaml"
    shot.write_text("version: 2\nname: m\nframes: {start: 1, end: 1}\nleaves: {count: 200}\n"
                    "emitters: [{name: t, center: [0, 3, 0], radii: [1, 1, 1]}]\n"
                    "render: {resolution: [768, 768], spp: 1, motion_blur: {shutter_deg: 0}}\n")
    p = subprocess.Popen([sys.executable, "-m", "leafpipe", "render", str(shot), "--out", str(tmp_path / "r")],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0, p.stderr.read()
    peak = usage.ru_maxrss * 1024
    need = memory_estimate_bytes(load_shot(shot).shot)
    assert peak <= need < 2 * peak, (peak, need)


# ----------------------------------------------------------------------------- work that cannot finish (issue 21, 7)
@pytest.mark.slow
@pytest.mark.parametrize("override, fragment", [
    ("simulation.wind_dt_s=1e-8", "simulation.wind_dt_s: 2.3e+09 steps over the simulation's 23.0417 s "
                                  "(preroll_s and the shot's frames), more than 262144: use wind_dt_s >= 8.79e-05 s"),
    ("simulation.wind_dt_s=2e-7", "simulation.wind_dt_s: 1.15e+08 steps over"),
    ("simulation.dt_s=1e-5", "simulation.dt_s: 2.3e+06 steps over the simulation's 23.0417 s (preroll_s and the "
                             "shot's frames), more than 1048576: use dt_s >= 2.2e-05 s"),
])
def test_simulations_that_cannot_finish_are_refused(override, fragment):
    """Steps over the pre-roll and the shot: 20 s + 73 frames at 24 fps = 23.04 s (the last frame
    and one more). wind_dt_s 1e-8 ran a 32-bit step counter round (or out), 2e-7 ran for minutes a
    chunk; dt_s 1e-5 put the landing search's 2^20-step horizon (10.5 s) short of the shot, leaves
    metres off."""
    for command in ("validate", "simulate"):
        out = ["--frames", "1001", "-o", "never.npz"] if command == "simulate" else []
        assert fragment in refused(command, DEFAULT, "-D", override, *out)


def test_simulation_step_bounds_are_inclusive():
    from leafpipe.config import validate_dict
    from leafpipe.errors import ConfigError

    def shot(**sim):
        return validate_dict({"version": 2, "name": "b", "frames": {"start": 1, "end": 23, "fps": 24},
                              "emitters": [{"name": "t", "center": [0, 3, 0], "radii": [1, 1, 1]}],
                              "simulation": sim}, file="<test>")

    span = 10.0 + 24 / 24                    # preroll_s + 23 frames and one more at 24 fps
    shot(preroll_s=10.0, wind_dt_s=span / 2**18, dt_s=span / 2**20)
    with pytest.raises(ConfigError, match="simulation.wind_dt_s"):
        shot(preroll_s=10.0, wind_dt_s=span / 2**18 * (1 - 1e-9))
    with pytest.raises(ConfigError, match="simulation.dt_s"):
        shot(preroll_s=10.0, dt_s=span / 2**20 * (1 - 1e-9))


def test_contact_bound_is_the_landing_search_horizon():
    from leafpipe.config.schema import MAX_CONTACT_STEPS
    from leafpipe.sim.contact import SEARCH_BITS

    assert MAX_CONTACT_STEPS == 2**SEARCH_BITS


@pytest.mark.slow
@pytest.mark.parametrize("args, fragment", [
    (["--species", "maple", "--depth", "8", "--leaves-per-tip", "1000"],
     "--depth 8 and --leaves-per-tip 1000: the maple would have 6561000 leaf cards (3^8 twigs x 1000), more than 200000"),
    (["--species", "oak", "--leaves-per-tip", "1000"], "the oak would have 243000 leaf cards (3^5 twigs x 1000)"),
    (["--species", "birch", "--depth", "8", "--leaves-per-tip", "782"], "200192 leaf cards (2^8 twigs x 782)"),
])
def test_trees_too_big_to_grow_are_refused_at_once(tmp_path, args, fragment):
    """Each option is within its bounds, their product (twigs x leaves a tip) is not: refused before
    growing (depth 8 x 1000 leaves a tip ran for many minutes)."""
    assert fragment in refused("asset", "tree", *args, "-o", str(tmp_path / "t.ply"))
    assert not any(tmp_path.iterdir())


def test_card_count_is_what_grows():
    from leafpipe.scene.tree import card_count, grow_tree

    for species, depth, per_tip in (("maple", 2, 3), ("birch", 3, None), ("oak", None, 1)):
        assert len(grow_tree(species, 4, depth=depth, leaves_per_tip=per_tip).cards) == \
            card_count(species, depth, per_tip)
