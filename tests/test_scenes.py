"""Every example shot in scenes/ runs headless end to end (tiny settings): render, cache, read back."""

import pytest

from conftest import SCENES
from leafpipe.cli import main


@pytest.mark.parametrize("scene", sorted(p.name for p in SCENES.glob("*.yaml")))
def test_example_scene_renders_and_caches(scene, tmp_path, capsys, llvm):
    from leafpipe.config import load_shot
    from leafpipe.render.exr import read_exr
    from leafpipe.usd.read import read_positions

    shot = load_shot(SCENES / scene).shot
    f = shot.frames.start + 12
    tiny = ["--leaves", "300", "-D", "render.aov_spp=1"]
    assert main(["render", str(SCENES / scene), "--frames", str(f), "--res", "32x18", "--spp", "2",
                 "--out", str(tmp_path / "r"), *tiny]) == 0, capsys.readouterr().err
    ch, header = read_exr(tmp_path / "r" / f"{shot.name}.{f:04d}.exr")
    assert ch["R"].shape == (18, 32) and header["leafpipe/shot"] == shot.name
    # the cache of a shortened shot, in two chunks, stitched
    short = [*tiny, "-D", f"frames.end={f}"]
    for spec in (f"{shot.frames.start}:{f - 5}", f"{f - 4}:{f}"):
        assert main(["cache", str(SCENES / scene), "--frames", spec, "--out", str(tmp_path / "c"), *short]) == 0
    assert main(["cache", "--stitch", str(tmp_path / "c")]) == 0, capsys.readouterr().err
    ids, pos = read_positions(tmp_path / "c" / f"{shot.name}.usdc", f)
    assert len(ids) == 300 and pos.shape == (300, 3)
