"""Shot config: strict schema, located one-line errors, overrides, docs drift, example scenes."""

from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import MINIMAL_SHOT, ROOT, SCENES
from leafpipe.cli import main
from leafpipe.config import load_shot
from leafpipe.errors import ConfigError


def run_cli(args, capsys):
    rc = main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_minimal_shot_defaults(shot_file):
    loaded = load_shot(shot_file(MINIMAL_SHOT))
    shot = loaded.shot
    assert shot.leaves.count == 50
    assert shot.frames.count == 4
    assert shot.render.motion_blur.shutter_deg == 180.0
    assert shot.wind.base_speed_mps == 0.5  # the paper's constant of Eq. (6)


def test_rational_fps(shot_file):
    text = MINIMAL_SHOT.replace("fps: 24", "fps: '24000/1001'")
    from fractions import Fraction

    assert load_shot(shot_file(text)).shot.frames.rate == Fraction(24000, 1001)


@pytest.mark.parametrize("edit, line, key, fragment", [
    (("count: 50", "count: -5"), 6, "leaves.count", "(got -5, expected a value > 0)"),
    (("count: 50", "count: lots"), 6, "leaves.count", "(got 'lots', expected an integer)"),
    (("count: 50", "count: 50\n  colour: red"), 7, "leaves.colour", "unknown key (got 'red', expected one of: "),
    (("seed: 3", "seed: 3\nseed: 4"), 4, "seed", "duplicate key 'seed'"),
    (("fps: 24", "fps: fast"), 4, "frames.fps", "expected a frame rate"),
    (("end: 4", "end: 0"), 4, "frames", "frames.end (0) is before frames.start (1)"),
    (("radii: [1, 0.5, 1]", "radii: [1, 0.5]"), 8, "emitters[0].radii",
     "too few items (got [1, 0.5], expected at least 3 items)"),
    (("version: 1", "version: 3"), 1, "version",
     "schema version 3 is newer than this leafpipe (0.1.0) reads: upgrade leafpipe (got 3, expected at most 2)"),
    (("version: 1", "version: 0"), 1, "version", "unsupported schema version (got 0, expected an integer 1..2)"),
    (("version: 1", "version: '2'"), 1, "version", "unsupported schema version (got '2', expected an integer 1..2)"),
])
def test_located_errors(shot_file, capsys, edit, line, key, fragment):
    path = shot_file(MINIMAL_SHOT.replace(*edit))
    rc, out, err = run_cli(["validate", str(path)], capsys)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err                      # one line, no traceback
    assert lines[0].startswith(f"leafpipe: {path}:{line}: {key}: "), lines[0]
    assert fragment in lines[0]
    assert out == ""


def test_yaml_tags_rejected(shot_file, capsys):
    path = shot_file(MINIMAL_SHOT.replace("name: tiny", "name: !!python/object:os.system 'echo x'"))
    rc, _, err = run_cli(["validate", str(path)], capsys)
    assert rc == 2 and ":2: name:" in err and "Traceback" not in err


def test_syntax_error_located(shot_file, capsys):
    path = shot_file(MINIMAL_SHOT.replace("leaves:\n", "leaves: [\n"))
    rc, _, err = run_cli(["validate", str(path)], capsys)
    assert rc == 2 and f"{path}:" in err and "YAML syntax error" in err


def test_missing_file(capsys, tmp_path):
    rc, _, err = run_cli(["validate", str(tmp_path / "nope.yaml")], capsys)
    assert rc == 2 and "nope.yaml: shot file not found" in err


def test_override_and_override_errors(shot_file, capsys):
    path = shot_file(MINIMAL_SHOT)
    loaded = load_shot(path, ["leaves.count=7", "emitters.0.weight=2.5", "wind.direction=[0, 0, 1]"])
    assert loaded.shot.leaves.count == 7
    assert loaded.shot.emitters[0].weight == 2.5
    assert loaded.shot.wind.direction == (0.0, 0.0, 1.0)
    rc, _, err = run_cli(["validate", str(path), "-D", "leaves.count=zero"], capsys)
    assert rc == 2
    assert err.strip() == (f"leafpipe: {path} (-D leaves.count=zero): leaves.count: Input should be a valid "
                           "integer, unable to parse string as an integer (got 'zero', expected an integer)")
    rc, _, err = run_cli(["validate", str(path), "--leaves", "0"], capsys)
    assert rc == 2 and "--leaves: must be > 0" in err


def test_memory_estimate_refuses_impossible_count(shot_file, capsys):
    path = shot_file(MINIMAL_SHOT.replace("count: 50", "count: 2000000000"))
    rc, _, err = run_cli(["validate", str(path)], capsys)
    assert rc == 2
    assert f"{path}:6: leaves.count: leaf count needs about" in err and "GiB" in err


def test_memory_check_is_per_workload(shot_file, capsys, monkeypatch):
    """The memory check is for what the command does: a leaf count too large to render here is
    still accepted by the commands that only simulate (simulate, cache, bench sim) or only draw
    features; each refusal names the workload and the largest count that fits. The bytes per leaf
    are the README's figures (render 2400 + 2000 a pixel + 320 MiB, simulate/cache 1400 + 200 MiB,
    features 200 + 200 MiB), pinned here rather than read from the code."""
    from leafpipe.config import resources

    gib, mib = 2**30, 2**20
    monkeypatch.setattr(resources, "machine_memory_bytes", lambda: 4 * gib)
    count = 2_000_000     # render: 2M x 2400 B + 960 x 540 x 2000 B + 320 MiB > 3.2 GiB >= simulate's need
    path = shot_file(MINIMAL_SHOT.replace("count: 50", f"count: {count}"))
    rc, _, err = run_cli(["validate", str(path)], capsys)
    assert rc == 2 and "to render (2400 bytes/leaf + 2000 bytes/pixel + 320 MiB)" in err
    assert f"(got {count}, expected at most {int((0.8 * 4 * gib - 960 * 540 * 2000 - 320 * mib) / 2400)})" in err
    for w in ("simulate", "features"):
        load_shot(path, workload=w)                              # accepted
    # The CLI's simulate passes its own workload: it gets past the memory check to the frame check.
    rc, _, err = run_cli(["simulate", str(path), "--frames", "99999", "-o", str(path.parent / "o.npz")], capsys)
    assert rc == 2 and "needs about" not in err and "99999" in err
    for workload, per, base in (("simulate", 1400, 200 * mib), ("features", 200, 200 * mib)):
        fits = int((0.8 * 4 * gib - base) / per)
        load_shot(path, [f"leaves.count={fits}"], workload=workload)      # the largest count that fits
        with pytest.raises(ConfigError, match=f"to {workload} \\({per} bytes/leaf"):
            load_shot(path, [f"leaves.count={fits + 1}"], workload=workload)


def test_config_hash_tracks_content(shot_file):
    a = load_shot(shot_file(MINIMAL_SHOT, "a.yaml")).config_hash()
    b = load_shot(shot_file(MINIMAL_SHOT.replace("seed: 3", "seed: 4"), "b.yaml")).config_hash()
    c = load_shot(shot_file("# comment only changes\n" + MINIMAL_SHOT, "c.yaml")).config_hash()
    assert a != b and a == c
    # the preview's view settings change no pixel: frames stay complete when only they change
    d = load_shot(shot_file(MINIMAL_SHOT, "d.yaml"), ["outputs.preview.exposure_ev=1.5"]).config_hash()
    e = load_shot(shot_file(MINIMAL_SHOT, "e.yaml"), ["outputs.exr.compression=dwaa"]).config_hash()
    assert d == a and e != a


@pytest.mark.parametrize("scene", sorted(p.name for p in SCENES.glob("*.yaml")))
def test_example_scenes_validate(scene, capsys):
    rc, out, err = run_cli(["validate", str(SCENES / scene)], capsys)
    assert rc == 0, err
    assert ": ok (shot " in out


def test_docs_reference_is_current():
    from leafpipe.config.reference import generate

    committed = (ROOT / "docs" / "config-reference.md").read_text()
    assert committed == generate(), "docs/config-reference.md drifted: run `make docs`"
    for key in ("leaves.count", "wind.strength", "emitters[].release.profile", "features.initial_label_probs"):
        assert f"| `{key}` |" in committed


def test_console_script_help():
    out = subprocess.run([sys.executable, "-m", "leafpipe", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "validate" in out.stdout
    out = subprocess.run([sys.executable, "-m", "leafpipe", "validate", "--bogus", "x"], capture_output=True, text=True)
    assert out.returncode == 2 and "unrecognized arguments: --bogus" in out.stderr


# ----------------------------------------------------------------------------- schema versions
V2_SHOT = MINIMAL_SHOT.replace("version: 1", "version: 2")


def _same_shot(a, b):
    assert a.shot == b.shot and a.shot.version == 2
    assert a.config_hash() == b.config_hash()


def test_version_1_loads_as_its_version_2_twin(shot_file):
    """A version-1 file loads through the upgrade as the same Shot as the version-2 file that says
    the same, with the same config hash (the version is the file's format, not the shot), and its
    ignored render.aov_spp is dropped."""
    v1 = load_shot(shot_file(MINIMAL_SHOT, "v1.yaml"))
    v2 = load_shot(shot_file(V2_SHOT, "v2.yaml"))
    _same_shot(v1, v2)
    old = load_shot(shot_file(MINIMAL_SHOT + "render: {spp: 5, aov_spp: 64}\n", "old.yaml"))
    new = load_shot(shot_file(V2_SHOT + "render: {spp: 5}\n", "new.yaml"))
    _same_shot(old, new)
    assert "aov_spp" not in old.shot.render.model_dump()
    # -D overrides are in the file's version: an old farm script's -D render.aov_spp on a version-1 file
    _same_shot(load_shot(shot_file(MINIMAL_SHOT, "o.yaml"), ["render.aov_spp=2", "render.spp=5"]), new)


@pytest.mark.parametrize("scene", sorted(p.name for p in SCENES.glob("*.yaml")))
def test_example_scenes_are_version_2_and_load_alike_as_version_1(scene, shot_file):
    text = "\n" + (SCENES / scene).read_text()
    assert text.count("\nversion: 2\n") == 1
    v1 = shot_file(text.replace("\nversion: 2\n", "\nversion: 1\n"), scene)
    (v1.parent / "assets").symlink_to(SCENES / "assets")
    _same_shot(load_shot(v1), load_shot(SCENES / scene))


def test_aov_spp_in_a_version_2_file_is_refused_at_its_line(shot_file, capsys):
    path = shot_file(V2_SHOT + "render:\n  spp: 4\n  aov_spp: 4\n")
    rc, out, err = run_cli(["validate", str(path)], capsys)
    assert rc == 2 and out == ""
    assert err.strip() == (f"leafpipe: {path}:11: render.aov_spp: removed in schema version 2: the AOVs and "
                           "Cryptomatte come from the beauty's own samples (render.spp); delete the key")
    rc, _, err = run_cli(["validate", str(shot_file(V2_SHOT)), "-D", "render.aov_spp=1"], capsys)
    assert rc == 2 and err.startswith("leafpipe: ") and "(-D render.aov_spp=1): render.aov_spp: removed in " \
        "schema version 2" in err and len(err.strip().splitlines()) == 1


def test_upgrades_are_one_per_version():
    from leafpipe.config import versions

    assert [v for v, _ in versions.history()] == list(range(1, versions.SCHEMA_VERSION))
    with pytest.raises(RuntimeError, match="two upgrade functions from schema version 1"):
        versions.upgrade_from(1)(lambda raw: raw)
    raw = {"version": 1, "render": {"aov_spp": 3, "spp": 2}, "name": "x"}
    assert versions.upgrade(raw, 1) == {"version": 2, "render": {"spp": 2}, "name": "x"}
    assert raw == {"version": 1, "render": {"aov_spp": 3, "spp": 2}, "name": "x"}     # not changed
