"""``leafpipe comp``: beauty + (1 - A) x plate x shadow, against a plain numpy comp of the EXR's
layers read back with OpenEXR and the plate read with PIL (the sRGB curve written out here)."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from imaging import Quads, load, render_one, rgb, write_shot
from leafpipe.cli import main

RES = (64, 36)
EV = 1.0


def srgb_decode(a):
    return np.where(a <= 0.04045, a / 12.92, ((a + 0.055) / 1.055) ** 2.4)


def srgb_encode(x):
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


@pytest.fixture
def rendered(tmp_path):
    shot = write_shot(tmp_path / "s.yaml", res=RES, spp=8, camera="{position: [0.0, 1.2, 3.0], target: [0.0, 0.3, 0.0]}",
                      ground="{height: 0.0, size_m: 20.0, holdout: true}",
                      lighting="{type: sunsky, sun_elevation_deg: 50.0, sun_azimuth_deg: 0.0, background: hidden}",
                      )
    leaf = Quads([[[-0.3, 0.35, -0.3], [0.3, 0.35, -0.3], [0.3, 0.35, 0.3], [-0.3, 0.35, 0.3]]])   # flat, over the ground
    ch, _ = render_one(load(shot, ["render.denoise=false"]), tmp_path, leaf, frame=1, name="r")
    rng = np.random.default_rng(3)
    plate = (rng.uniform(0.2, 0.8, (RES[1], RES[0], 3)) * 255).astype(np.uint8)
    Image.fromarray(plate).save(tmp_path / "plate.0001.png")
    return tmp_path, ch, plate


def test_comp_is_beauty_over_plate_times_shadow(rendered, capsys):
    """Bug caught: the plate not multiplied by the shadow, the beauty not premultiplied (plate x
    (1 - A) dropped), the exposure applied to the plate too."""
    tmp, ch, plate = rendered
    assert main(["comp", str(tmp / "r"), "--plate", str(tmp / "plate.####.png"), "-o", str(tmp / "c"),
                 "--exposure", str(EV)]) == 0, capsys.readouterr().err
    got = np.asarray(Image.open(tmp / "c" / "t.0001.comp.png"), np.float64)
    a = ch["A"].astype(np.float64)[..., None]
    shadow = rgb(ch, "shadow.")
    want = srgb_encode(rgb(ch) * 2 ** EV + (1 - a) * srgb_decode(plate / 255.0) * shadow) * 255
    assert np.abs(got - want).max() <= 1.0
    # what it means: the plate as it was where nothing covers or shadows it, darker under the leaf's shadow
    clear = (a[..., 0] == 0) & (shadow == 1).all(-1)
    shade = (a[..., 0] == 0) & (shadow[..., 0] < 0.6)
    assert clear.sum() > 200 and shade.sum() > 10
    assert np.abs(got[clear] - plate[clear]).max() <= 1.0
    assert (got[shade] < plate[shade] - 5).all()


def test_comp_refuses_a_missing_or_wrongly_sized_plate(rendered):
    from conftest import refused

    tmp, _, _ = rendered
    msg = refused("comp", str(tmp / "r"), "--plate", str(tmp / "nope.####.png"), "-o", str(tmp / "c"))
    assert "--plate:" in msg and "nope.0001.png: no such file" in msg, msg
    Image.fromarray(np.zeros((10, 20, 3), np.uint8)).save(tmp / "small.png")
    msg = refused("comp", str(tmp / "r"), "--plate", str(tmp / "small.png"), "-o", str(tmp / "c"))
    assert "20x10 pixels, the render is 64x36" in msg, msg
    assert not (tmp / "c").exists()
