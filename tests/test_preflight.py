"""`leafpipe validate` as the pre-flight: what would fail later fails here, exit 2, one located line,
no Python warning, nothing written. Each case runs the real CLI in a subprocess with warnings made
visible (-W default), so a stray numpy/pydantic warning would show up on stderr."""

from __future__ import annotations


import pytest

from conftest import SCENES, leafpipe, refused

DEFAULT = str(SCENES / "default.yaml")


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
     "outputs.exr.path: the path has no #### frame placeholder: every frame would overwrite one file"),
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
    for prev, name in zip("abcdef", "bcdefg"):
        rows.append(f"{name}: &{name} [" + ", ".join([f"*{prev}"] * 9) + "]")
    shot = tmp_path / "bomb.yaml"
    shot.write_text("version: 1\n" + "\n".join(rows) + "\n")
    rc, _, err = leafpipe("validate", str(shot))
    assert rc == 2 and f"{shot}:2: YAML anchors and aliases" in err


def test_validate_summary():
    rc, out, err = leafpipe("validate", DEFAULT, "--leaves", "1000")
    assert rc == 0 and err == ""
    assert out.strip() == (f"{DEFAULT}: ok (shot 'garden', frames 1001:1072 at 24 fps, 1000 leaves, "
                           "~613 MiB to render, ~212 MiB to simulate or cache)")   # the tree assets' 11 MiB included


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
