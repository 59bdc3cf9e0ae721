"""Holdouts (``set[].holdout``, ``ground.holdout``), the ``shadow`` layer and
``lighting.background: hidden`` (issue: leaves over a plate).

References: the same shot rendered without the flag (a holdout changes only the samples whose
camera ray first meets it: the same random numbers elsewhere), an independent Cryptomatte decoder
(``imaging.crypto_matte``), and for the shadow layer the ratio of two direct-lighting renders of an
ordinary ground, with and without the occluding leaf card.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from imaging import Quads, crypto_matte, facing_quad, load, render_one, rgb, write_shot
from leafpipe.render.frame import NoLeaves

RES = (64, 36)
CAMERA_DOWN = "{position: [0.0, 2.0, 4.0], target: [0.0, 0.0, 0.0]}"
SUN = "{type: sunsky, sun_elevation_deg: 60.0, sun_azimuth_deg: 0.0}"


def ground_shot(tmp_path, holdout, name="s", spp=8, max_depth=3, background="visible", extra="", camera=CAMERA_DOWN):
    return write_shot(tmp_path / f"{name}.yaml", res=RES, spp=spp, max_depth=max_depth, camera=camera,
                      ground=f"{{height: 0.0, size_m: 30.0, holdout: {str(holdout).lower()}}}",
                      lighting=SUN[:-1] + f", background: {background}}}", extra=extra)


def test_holdout_ground_is_black_alpha_0_and_no_coverage(tmp_path):
    """Bug caught: the holdout still shaded in the beauty, counted in alpha or in the Cryptomatte."""
    cam = "{position: [0.0, 1.5, 5.0], target: [0.0, 0.5, 0.0]}"     # 11 deg down: ground, horizon, sky
    ref, _ = render_one(load(ground_shot(tmp_path, False, "ref", camera=cam)), tmp_path, NoLeaves(), name="ref")
    got, _ = render_one(load(ground_shot(tmp_path, True, camera=cam)), tmp_path, NoLeaves())
    ground = crypto_matte(ref, "ground", "CryptoObject") > 0.999
    assert ground.sum() > 500 and (ref["A"][ground] == 1).all()
    assert (got["A"][ground] == 0).all()
    assert (rgb(got)[ground] == 0).all()
    assert crypto_matte(got, "ground", "CryptoObject").max() == 0
    # the row of the horizon: above it the sky as before, sample for sample; below it, beyond the
    # ground's edge, the far ground is held out too
    from leafpipe.scene.camera import CameraState, fov_x_deg

    c = CameraState.look_at((0, 1.5, 5), (0, 0.5, 0), (0, 1, 0), fov_x_deg(35, 36), *RES)
    horizon = c.project(np.array([0.0, 1.5, -1e7]))[1]
    rows = np.broadcast_to(np.arange(RES[1])[:, None] + 0.5, (RES[1], RES[0]))
    sky, far = rows < horizon - 1, (rows > horizon + 1) & (ref["A"] == 0)
    assert sky.sum() > 100 and far.sum() > 10 and rgb(ref)[far].min() > 0
    np.testing.assert_array_equal(rgb(got)[sky], rgb(ref)[sky])
    assert (rgb(got)[far] == 0).all()
    # no leaf shadows anywhere: the shadow layer is exactly 1
    np.testing.assert_array_equal(rgb(got, "shadow."), 1.0)
    assert "shadow.R" not in ref


def box_obj(path, lo, hi):
    """An axis-aligned box (OBJ, 12 triangles)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = [(x, y, z) for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)]
    quads = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    faces = [f for a, b, c, d in quads for f in ((a, b, c), (a, c, d))]
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in v) + "".join(f"f {a} {b} {c}\n" for a, b, c in faces))


def test_leaf_behind_a_holdout_box_is_gone_leaf_in_front_unchanged(tmp_path):
    """A leaf behind the box: not in the beauty, alpha or Cryptomatte where the box hides it; the
    leaf in front: the same pixels as without the holdout."""
    box_obj(tmp_path / "box.obj", (-0.4, 0.6, -0.3), (0.4, 1.4, 0.3))
    leaves = Quads([facing_quad(0.0, 1.0, 0.25, z=-0.8),          # behind the box
                    facing_quad(0.4, 1.2, 0.35, z=1.0)],          # in front, over the box's edge
                   tint=(0.6, 0.3, 0.1))
    shots = {}
    for flag in (False, True):
        shots[flag] = write_shot(tmp_path / f"b{flag}.yaml", res=(96, 54), spp=8,
                                 set_=f"[{{name: box, file: box.obj, collide: false, holdout: {str(flag).lower()}}}]")
    ref, _ = render_one(load(shots[False]), tmp_path, leaves, name="ref")
    got, _ = render_one(load(shots[True]), tmp_path, leaves, name="got")
    box = crypto_matte(ref, "box", "CryptoObject") > 0.999
    front = crypto_matte(ref, "leaf.1", "CryptoLeaf") > 0.999
    assert box.sum() > 100 and front.sum() > 30 and (box & front).sum() == 0
    assert crypto_matte(ref, "leaf.0", "CryptoLeaf").max() == 0      # hidden by the box either way
    assert crypto_matte(got, "leaf.0", "CryptoLeaf").max() == 0
    assert (got["A"][box] == 0).all()
    # away from the front leaf's see-through edge (a sample passing it is lit by the leaf, alpha 0)
    clear = box & ~grown(crypto_matte(ref, "leaf.1", "CryptoLeaf") > 0, 2)
    assert clear.sum() > 50 and (rgb(got)[clear] == 0).all() and rgb(ref)[clear].min() > 0
    assert crypto_matte(got, "box", "CryptoObject").max() == 0
    np.testing.assert_array_equal(rgb(got)[front], rgb(ref)[front])
    np.testing.assert_array_equal(crypto_matte(got, "leaf.1", "CryptoLeaf")[front], 1.0)


def opaque_card_species(tmp_path):
    """A species whose opacity is 1 over the whole card (what a shadow ray sees of every leaf)."""
    Image.fromarray(np.full((16, 16), 255, np.uint8)).save(tmp_path / "o.png")
    return "maple, textures: {opacity: o.png}"


@pytest.mark.slow
def test_shadow_layer_is_the_ratio_of_two_direct_renders(tmp_path):
    """Under a leaf card between the sun and the ground, the shadow layer equals the ratio of the
    ground's direct light (max_depth 2) with the card to without it; 1 where it casts no shadow."""
    species = opaque_card_species(tmp_path)
    card = Quads([[[-0.5, 0.8, -0.3], [0.5, 0.8, -0.3], [0.5, 0.8, 0.5], [-0.5, 0.8, 0.5]]])   # flat, 0.8 m up
    kw = dict(res=RES, camera=CAMERA_DOWN, lighting=SUN, species=species, max_depth=2)
    hold = write_shot(tmp_path / "h.yaml", spp=64, ground="{height: 0.0, size_m: 30.0, holdout: true}", **kw)
    plain = write_shot(tmp_path / "p.yaml", spp=256, ground="{height: 0.0, size_m: 30.0}", **kw)
    layer, _ = render_one(load(hold), tmp_path, card, name="h")
    lit, _ = render_one(load(plain), tmp_path, card, name="w")
    free, _ = render_one(load(plain), tmp_path, NoLeaves(), name="o")
    shadow = rgb(layer, "shadow.")
    ground = (crypto_matte(lit, "ground", "CryptoObject") > 0.999)
    umbra = ground & (shadow[..., 0] < 0.5)
    open_ = ground & (shadow[..., 0] > 0.98)
    assert umbra.sum() > 30 and open_.sum() > 200
    assert shadow.min() >= 0 and shadow.max() <= 1
    for region in (umbra, open_):
        want = rgb(lit)[region].mean(0) / rgb(free)[region].mean(0)
        np.testing.assert_allclose(shadow[region].mean(0), want, atol=0.03)
    # where no holdout is seen (the card, the sky) the layer is 1: plate x shadow leaves the plate
    np.testing.assert_array_equal(shadow[layer["A"] == 1], 1.0)


def grown(mask, r):
    """``mask`` grown by ``r`` pixels (a square neighbourhood)."""
    out = mask.copy()
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out |= np.roll(np.roll(mask, dy, 0), dx, 1)
    return out


def test_hidden_background_is_black_and_still_lights(tmp_path):
    """`lighting.background: hidden`: the sky seen by the camera is black (alpha 0 as before), the
    leaf it lights is as with the sky visible."""
    leaf = Quads([facing_quad(0.0, 1.0, 0.3)])
    vis = write_shot(tmp_path / "v.yaml", res=RES, spp=4)
    hid = write_shot(tmp_path / "h.yaml", res=RES, spp=4,
                     lighting="{type: sunsky, sun_elevation_deg: 40.0, sun_azimuth_deg: 20.0, background: hidden}")
    a, _ = render_one(load(vis), tmp_path, leaf, name="v")
    b, _ = render_one(load(hid), tmp_path, leaf, name="h")
    sky = ~grown(a["A"] > 0, 2)     # away from the leaf's edge (a see-through sample there is lit by the leaf)
    assert sky.sum() > 500 and rgb(a)[sky].min() > 0
    assert (rgb(b)[sky] == 0).all() and (b["A"][sky] == 0).all()
    full = a["A"] == 1
    np.testing.assert_array_equal(rgb(b)[full], rgb(a)[full])


@pytest.mark.parametrize("fragment, key, want", [
    ("ground: {holdout: maybe}", "ground.holdout", "valid boolean"),
    ("set: [{name: b, file: b.obj, holdout: 3}]", "set[0].holdout", "valid boolean"),
    ("lighting: {background: transparent}", "lighting.background", "'visible' or 'hidden'"),
])
def test_bad_holdout_and_background_keys_are_refused(tmp_path, fragment, key, want):
    from conftest import MINIMAL_SHOT, refused

    (tmp_path / "b.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    shot = tmp_path / "s.yaml"
    shot.write_text(MINIMAL_SHOT + fragment + "\n")
    msg = refused("validate", str(shot))
    assert msg.startswith(f"leafpipe: {shot}:") and f": {key}: " in msg and want in msg, msg


def test_a_leaf_resting_on_a_holdout_renders_as_on_the_object(tmp_path):
    """A leaf lying on a holdout crate's top, seen from above: its pixels are those of the same
    leaf on the crate without the flag (lit by the crate's bounce alike); the top around it is black."""
    box_obj(tmp_path / "box.obj", (-0.5, 0.0, -0.5), (0.5, 0.8, 0.5))
    leaf = Quads([[[-0.3, 0.801, 0.3], [0.3, 0.801, 0.3], [0.3, 0.801, -0.3], [-0.3, 0.801, -0.3]]])
    out = {}
    for flag in (False, True):
        shot = write_shot(tmp_path / f"r{flag}.yaml", res=RES, spp=8, camera="{position: [0.0, 3.0, 0.8], "
                          "target: [0.0, 0.8, 0.0]}", lighting=SUN,
                          set_=f"[{{name: crate, file: box.obj, collide: false, holdout: {str(flag).lower()}}}]")
        out[flag], _ = render_one(load(shot), tmp_path, leaf, name=f"r{flag}")
    on_leaf = crypto_matte(out[False], "leaf.0", "CryptoLeaf") > 0.999
    top = crypto_matte(out[False], "crate", "CryptoObject") > 0.999
    assert on_leaf.sum() > 20 and top.sum() > 100
    np.testing.assert_array_equal(rgb(out[True])[on_leaf], rgb(out[False])[on_leaf])
    assert (out[True]["A"][top] == 0).all() and (out[True]["A"][on_leaf] == 1).all()
