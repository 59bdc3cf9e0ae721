"""Tests of leafpipe's integrator (:mod:`leafpipe.render.tracing.integrator`) against Mitsuba's ``path``
and against closed forms: equal means and per-tile relMSE within Monte Carlo error at equal spp,
AOVs of the sample's own first surface (mask-aware), the clamp, the horizon, determinism.

The reference for the light transport is Mitsuba's C++ ``path`` integrator on the same scene
(leaves with the ``mask`` atlas, ground, sun and sky), never our own code. Per 8x8 tile, the relMSE
of each estimator against a 512-spp ``path`` reference must be the same within a factor that
covers the spread of relMSE estimates of 16-spp renders (checked here on ``path`` itself with
another seed).
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.test_render import H, W, Quads, facing_quad, load, render_one, write_shot


def _canopy(n=300, seed=4):
    rng = np.random.default_rng(seed)
    centres = rng.uniform([-1.6, 0.2, -1.5], [1.6, 1.8, 0.8], (n, 3))
    return np.concatenate([np.array(facing_quad(c[0], c[1], 0.12, c[2]))[None] for c in centres])


def _scene(tmp_path, source, max_depth=4, lighting=None):
    from leafpipe.render.tracing.integrator import register
    from leafpipe.render.tracing.mitsuba_scene import build_scene, set_leaf_positions

    register()
    loaded = load(write_shot(tmp_path / "s.yaml", camera="{position: [0.0, 2.5, 5.0], target: [0.0, 0.6, 0.0]}",
                             ground="{height: 0.0, size_m: 200.0, colour: '#807050'}", lighting=lighting,
                             render=f"{{resolution: [{W}, {H}], spp: 4, max_depth: {max_depth}, "
                             "motion_blur: {shutter_deg: 0}}"))
    scene, params, info = build_scene(loaded, source.n_leaves, source.static)
    set_leaf_positions(params, info, source.vertex_positions(1.0))
    params.update()
    return scene


def _render(scene, integrator: dict, spp: int, seed: int) -> np.ndarray:
    import mitsuba as mi

    return np.asarray(mi.render(scene, integrator=mi.load_dict(integrator), spp=spp, seed=seed), np.float64)[..., :3]


def _tile_relmse(img, ref, t=8):
    e = ((img - ref) ** 2 / (ref ** 2 + 1e-2)).mean(-1)
    h, w = (e.shape[0] // t) * t, (e.shape[1] // t) * t
    return e[:h, :w].reshape(h // t, t, w // t, t).mean(axis=(1, 3)).ravel()


@pytest.mark.slow
def test_matches_mitsuba_path_means_and_tile_relmse(backend_name, tmp_path):
    # Sky light only: the sun seen through the holes of the leaves' masks (BSDF sampling alone finds
    # it) makes rare, huge samples that dominate a mean at these spp (test_same_samples_as_path).
    from leafpipe.render.tracing.integrator import register

    register()
    sky = "{type: sunsky, sun_elevation_deg: 40.0, sun_azimuth_deg: 20.0, sun_scale: 0.0}"
    scene = _scene(tmp_path, Quads(_canopy(), tint=(0.6, 0.35, 0.1)), lighting=sky)
    path = {"type": "path", "max_depth": 4}
    ours = {"type": "leafpipe", "max_depth": 4, "clamp": 0.0}
    ref = _render(scene, path, 512, 101)
    p16, q16 = _render(scene, path, 16, 102), _render(scene, ours, 16, 103)
    p16b = _render(scene, path, 16, 104)
    assert abs(q16.mean() / ref.mean() - 1.0) < 0.02
    assert abs(_render(scene, ours, 128, 105).mean() / ref.mean() - 1.0) < 0.01
    rp, rq, rp2 = _tile_relmse(p16, ref), _tile_relmse(q16, ref), _tile_relmse(p16b, ref)
    spread = np.max(np.maximum(rp / rp2, rp2 / rp))        # MC spread of path against itself
    ratio = rq / rp
    assert np.all(ratio < 1.5 * spread) and np.all(ratio > 1.0 / (1.5 * spread)), (ratio, spread)
    assert 0.8 < np.median(ratio) < 1.25


def test_same_samples_as_path(backend_name, tmp_path):
    # The loop draws its random numbers in path's order (emitter 2D, BSDF 1D + 2D, roulette 1D), so
    # with the same seed it traces the same paths as Mitsuba's C++ path: the images agree pixel for
    # pixel (float rounding aside), sun, mask and fireflies included.
    from leafpipe.render.tracing.integrator import register

    register()
    scene = _scene(tmp_path, Quads(_canopy(), tint=(0.6, 0.35, 0.1)))
    for seed in (5, 6):
        p = _render(scene, {"type": "path", "max_depth": 4}, 16, seed)
        q = _render(scene, {"type": "leafpipe", "max_depth": 4, "clamp": 0.0}, 16, seed)
        close = np.abs(q - p) <= 1e-4 * np.abs(p) + 1e-6
        assert close.mean() > 0.99
        assert abs(q.mean() / p.mean() - 1.0) < 1e-3


def test_russian_roulette_depth_is_paths_and_reaches_the_scene(backend_name, tmp_path):
    # render.rr_depth goes into the scene's integrator, and with roulette from the first bounce on
    # (rr_depth 1: most paths ended early, their survivors weighted up) the loop still traces
    # Mitsuba's path's samples with the same rr_depth, pixel for pixel, and a different image from
    # rr_depth 5. Bugs caught: the shot's value dropped, roulette's probability or weight not path's.
    from leafpipe.render.tracing.mitsuba_scene import build_scene

    loaded = load(write_shot(tmp_path / "r.yaml", render=f"{{resolution: [{W}, {H}], rr_depth: 2}}"))
    assert "rr_depth=2" in str(build_scene(loaded, 0, None)[0].integrator())
    scene = _scene(tmp_path, Quads(_canopy(), tint=(0.6, 0.35, 0.1)))
    p = _render(scene, {"type": "path", "max_depth": 4, "rr_depth": 1}, 16, 5)
    q = _render(scene, {"type": "leafpipe", "max_depth": 4, "rr_depth": 1, "clamp": 0.0}, 16, 5)
    q5 = _render(scene, {"type": "leafpipe", "max_depth": 4, "rr_depth": 5, "clamp": 0.0}, 16, 5)
    assert (np.abs(q - p) <= 1e-4 * np.abs(p) + 1e-6).mean() > 0.99
    assert (np.abs(q5 - q) > 1e-3 * np.abs(q5) + 1e-6).mean() > 0.05


def test_aovs_come_from_the_beauty_samples_and_follow_the_mask(backend_name, tmp_path):
    # One leaf facing the camera: the coverage of the one-pass AOVs is the atlas silhouette (the old
    # separate AOV pass, an independent implementation, gives the same coverage within MC error),
    # Z is the leaf's depth where covered and the ground's below, never a blend (closest sample).
    from aov_reference import aov_pass
    from leafpipe.render.tracing.integrator import register
    from leafpipe.render.tracing.mitsuba_scene import build_scene, set_leaf_positions

    loaded = load(write_shot(tmp_path / "s.yaml", render=f"{{resolution: [{W}, {H}], spp: 64, max_depth: 3, "
                             "motion_blur: {shutter_deg: 0}}"))
    src = Quads([facing_quad(-0.2, 1.1, 0.5)])
    ch, _ = render_one(loaded, tmp_path, src)
    alpha = ch["A"].astype(np.float64)
    register()
    scene, params, info = build_scene(loaded, 1, src.static, leaf_instance=False)  # aov_pass tests pi.shape
    set_leaf_positions(params, info, src.vertex_positions(1.0))
    params.update()
    ref = aov_pass(scene, info, info.camera(1), info.camera(2), spp=256, seed=9)
    err = np.abs(alpha - ref.alpha)
    assert err.mean() < 0.02 and abs(alpha.sum() / ref.alpha.sum() - 1.0) < 0.03
    assert 0.25 < alpha[alpha > 0].size / alpha.size < 0.9 or alpha.max() == 1.0
    edge = (alpha > 0.05) & (alpha < 0.95)
    assert edge.sum() > 10
    np.testing.assert_allclose(ch["Z"][alpha > 0], 5.0, rtol=1e-4)     # closest: the leaf, also at edges
    # the beauty is dark exactly where nothing was hit? no: sky; albedo premultiplied by coverage
    alb = np.stack([ch[f"albedo.{c}"].astype(np.float64) for c in "RGB"], -1)
    full = alpha > 0.999
    assert np.all(alb[alpha == 0] == 0.0) and np.all(alb[full].max(-1) > 0.05)


def test_clamp_limits_indirect_only(backend_name, tmp_path):
    import mitsuba as mi

    from leafpipe.render.tracing.integrator import register

    register()
    scene = _scene(tmp_path, Quads(_canopy(), tint=(0.6, 0.35, 0.1)))
    none = _render(scene, {"type": "leafpipe", "max_depth": 4, "clamp": 0.0}, 8, 7)
    huge = _render(scene, {"type": "leafpipe", "max_depth": 4, "clamp": 1e30}, 8, 7)
    low = _render(scene, {"type": "leafpipe", "max_depth": 4, "clamp": 0.05}, 8, 7)
    tiny = _render(scene, {"type": "leafpipe", "max_depth": 4, "clamp": 1e-12}, 8, 7)
    np.testing.assert_array_equal(none, huge)                 # a clamp above every value changes nothing
    assert np.all(low <= none + 1e-6) and low.mean() < none.mean()
    assert np.all(tiny <= low + 1e-6)
    # what is never clamped -- emitter samples of the first surface -- is most of the image
    assert tiny.mean() > 0.5 * none.mean()
    assert mi.load_dict({"type": "leafpipe", "clamp": 3.0}).clamp == 3.0


def test_ground_reaches_the_horizon(backend_name, tmp_path):
    # A 10 m ground seen level from 1.7 m: past its edge the camera sees below the horizon. Every
    # row below the horizon is ground-coloured: no black band; the far ground's radiance is close to
    # the lit ground just before the edge.
    loaded = load(write_shot(tmp_path / "s.yaml", camera="{position: [0.0, 1.7, 0.0], target: [0.0, 1.7, -10.0]}",
                             ground="{height: 0.0, size_m: 10.0}",
                             lighting="{type: sunsky, sun_elevation_deg: 30.0, sun_azimuth_deg: 0.0}",
                             render=f"{{resolution: [{W}, {H}], spp: 16, max_depth: 3, motion_blur: {{shutter_deg: 0}}}}"))
    from leafpipe.render.frame import NoLeaves

    ch, _ = render_one(loaded, tmp_path, NoLeaves())
    lum = sum(ch[c].astype(np.float64) for c in "RGB")
    rows = lum.mean(axis=1)
    below = rows[H // 2 + 1:]
    assert below.min() > 0.3 * below.max(), rows
    beyond = lum[H // 2 + 1:H // 2 + 3].mean()       # just below the horizon: past the ground's edge
    near = lum[-3:].mean()                            # the ground at the bottom of the frame
    assert 0.5 < beyond / near < 2.0


def test_frame_bit_identical_alone_and_in_a_range(backend_name, tmp_path):
    from leafpipe.render.outputs.exr import read_exr
    from leafpipe.render.frame import render_frames

    loaded = load(write_shot(tmp_path / "s.yaml", render=f"{{resolution: [{W}, {H}], spp: 5, max_depth: 3, "
                             "motion_blur: {shutter_deg: 180, samples: 2}}"))
    src = Quads(_canopy(60), displacement=(0.05, -0.02, 0.0))
    render_frames(loaded, [2], str(tmp_path / "a" / "t.####.exr"), leaf_source=src, log_json=False, progress=False)
    render_frames(loaded, [1, 2], str(tmp_path / "b" / "t.####.exr"), leaf_source=src, log_json=False,
                  progress=False)
    a, _ = read_exr(tmp_path / "a" / "t.0002.exr")
    b, _ = read_exr(tmp_path / "b" / "t.0002.exr")
    for c in a:
        assert np.array_equal(a[c], b[c]), c


def test_leaf_instance_matches_the_plain_mesh(backend_name, tmp_path):
    # The leaves in a shape group + instance (the faster BVH rebuild) are the same scene as the plain
    # top-level mesh: beauty and AOVs equal up to the instance's float rounding, Cryptomatte exactly.
    from leafpipe.render.tracing import mitsuba_scene as sc
    from leafpipe.render.outputs.exr import read_exr
    from leafpipe.render.frame import render_frames

    loaded = load(write_shot(tmp_path / "s.yaml", render=f"{{resolution: [{W}, {H}], spp: 4, max_depth: 3, "
                             "motion_blur: {shutter_deg: 180, samples: 2}}"))
    src = Quads(_canopy(80), displacement=(0.05, -0.02, 0.0))
    build, out = sc.build_scene, {}
    try:
        for inst in (True, False):
            sc.build_scene = lambda *a, leaf_instance=True, _i=inst, **k: build(*a, leaf_instance=_i, **k)
            render_frames(loaded, [2], str(tmp_path / f"{inst}" / "t.####.exr"), leaf_source=src, log_json=False,
                          progress=False)
            out[inst], _ = read_exr(tmp_path / f"{inst}" / "t.0002.exr")
        sc.build_scene = lambda *a, leaf_instance=True, **k: build(*a, leaf_instance=True, **k)
        render_frames(loaded, [1, 2], str(tmp_path / "range" / "t.####.exr"), leaf_source=src, log_json=False,
                      progress=False)                    # instanced: bit-identical in a range too
        ranged, _ = read_exr(tmp_path / "range" / "t.0002.exr")
    finally:
        sc.build_scene = build
    a, b = out[True], out[False]
    assert all(np.array_equal(a[c], ranged[c]) for c in a)
    assert set(a) == set(b)
    for c in a:
        x, y = a[c].astype(np.float64), b[c].astype(np.float64)
        if c.startswith("Crypto") or c == "A":
            assert np.array_equal(x, y), c
        else:
            assert np.mean(np.abs(x - y) > 1e-3 * (np.abs(y) + 1e-2)) < 0.01, c


def test_rigid_displacement_in_drjit_is_the_numpy_one_bit_for_bit(backend_name):
    import mitsuba as mi

    from leafpipe.render.tracing.leafmesh import rigid_displacement, rigid_vertex_displacement

    rng = np.random.default_rng(3)
    n = 5000
    c, v, w = (rng.normal(0, s, (n, 3)).astype(np.float32) for s in (3.0, 1.0, 4.0))
    p = (c[:, None, :] + rng.normal(0, 0.05, (n, 4, 3))).astype(np.float32).reshape(-1)
    ref = rigid_vertex_displacement(p, c, v, w, 1 / 24)
    vec = lambda a: mi.Vector3f(*a.T)  # noqa: E731
    got = np.asarray(rigid_displacement(mi.Float(p), vec(c), vec(v), vec(w), 1 / 24))
    assert np.array_equal(got.view(np.uint32), ref.view(np.uint32))


@pytest.mark.parametrize("spp", [1, 3, 7])
def test_cryptomatte_groups_in_drjit_are_the_sorted_ones(backend_name, spp):
    import mitsuba as mi

    from leafpipe.render.tracing.accumulate import id_groups, id_groups_dr

    rng = np.random.default_rng(spp)
    n_pix = 300
    ids = rng.choice(np.array([0.0, 1.5, -2.25, 3e-5, 7.0], np.float32), n_pix * spp)
    ref = sorted(zip(*(x.tolist() for x in id_groups(ids, 17, n_pix, spp)), strict=True))
    got = sorted(zip(*(x.tolist() for x in id_groups_dr(mi.Float(ids), 17, spp)), strict=True))
    assert got == ref and sum(g[2] for g in got) == n_pix * spp
