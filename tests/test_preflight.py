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
])
def test_validate_refuses(overrides, fragment):
    assert fragment in refused("validate", DEFAULT, *overrides)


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
    assert out.strip() == (f"{DEFAULT}: ok (shot 'garden', frames 1001:1072 at 24 fps, 1000 leaves, "
                           "~624 MiB to render, ~223 MiB to simulate or cache)")   # the tree assets: 11 MiB, and 11 more as colliders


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
