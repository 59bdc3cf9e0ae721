"""Collisions with the set (issue 22): leaves against set pieces, bark and trunks.

Independent references: the solids are written here as OBJ text and judged by closed forms (a box,
a 20 degree wedge ramp, an 85 degree slab wall: point in box / under the slope / between two planes,
per quad vertex, the vertices computed here from the state's position, orientation and size);
the contact rule is compared with its numpy reference (tests/collide_reference.py: brute-force
Moller-Trumbore on every triangle); the occupancy grid with sampled triangle points.

Tolerances: a vertex counts as inside a solid where it is more than 1e-4 m deep (float32 positions
of metres); rest heights within the 0.5-2.5 mm lift; normals in degrees as the issue states them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import SCENES

INSIDE_TOL = 1e-4
TAN20, COS20 = math.tan(math.radians(20.0)), math.cos(math.radians(20.0))
C5, S5 = math.cos(math.radians(5.0)), math.sin(math.radians(5.0))
WALL_X, WALL_T, WALL_H = -6.0, 0.15, 4.0       # 85 degree slab: face through (WALL_X, 0, z), thickness, height


# ----------------------------------------------------------------------------- solids (closed forms)
def obj_text(verts, faces) -> str:
    return "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in verts) + \
        "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)


def box_obj(lo, hi) -> str:
    v = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    f = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6), (0, 2, 6),
         (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    return obj_text(v, f)


def ramp_obj() -> str:
    """A wedge rising along +x at 20 degrees from x = 4.5 (height 0) to x = 7.5, |z| <= 1."""
    h = 3.0 * TAN20
    v = [(4.5, 0, -1), (4.5, 0, 1), (7.5, 0, -1), (7.5, 0, 1), (7.5, h, -1), (7.5, h, 1)]
    f = [(0, 2, 3), (0, 3, 1), (0, 1, 5), (0, 5, 4), (2, 4, 5), (2, 5, 3), (0, 4, 2), (1, 3, 5)]
    return obj_text(v, f)


def wall_obj() -> str:
    """A slab leaning away from -x at 85 degrees: its face x = WALL_X + y tan 5 deg (normal
    (-cos 5, sin 5, 0)), WALL_T thick, WALL_H high, |z| <= 1.5."""
    t5 = S5 / C5
    v = []
    for off in (0.0, WALL_T / C5):
        for y in (0.0, WALL_H):
            for z in (-1.5, 1.5):
                v.append((WALL_X + y * t5 + off, y, z))
    f = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1), (2, 3, 7), (2, 7, 6), (0, 2, 6),
         (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    return obj_text(v, f)


def depth_box(p, lo=(-1.0, 0.0, -1.0), hi=(1.0, 1.2, 1.0)):
    """How deep each point is inside the box (negative: outside)."""
    return np.min(np.stack([p[..., i] - lo[i] for i in range(3)] + [hi[i] - p[..., i] for i in range(3)]), 0)


def depth_ramp(p):
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    return np.min(np.stack([7.5 - x, y, ((x - 4.5) * TAN20 - y) * COS20, 1.0 - np.abs(z)]), 0)


def depth_wall(p):
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    d = -((x - WALL_X) * -C5 + y * S5)          # distance behind the face
    return np.min(np.stack([d, WALL_T - d, y, WALL_H - y, 1.5 - np.abs(z)]), 0)


def quad_vertices(st, size):
    """(N, 4, 3) quad corners from positions, orientations (xyzw) and sizes: P = C +- Tan w/2 +- Lup l/2."""
    x, y, z, w = st["orientations"].astype(np.float64).T
    tan = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], 1)
    nor = np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], 1)
    lup = np.cross(nor, tan)
    c = st["positions"].astype(np.float64)
    return np.stack([c + tan * (sx * size[:, :1] / 2) + lup * (sl * size[:, 1:] / 2)
                     for sx, sl in ((-1, -1), (1, -1), (1, 1), (-1, 1))], 1)


def leaf_normals(st):
    x, y, z, w = st["orientations"].astype(np.float64).T
    return np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], 1)


# ----------------------------------------------------------------------------- shots
YARD = """\
version: 1
name: yard
seed: {seed}
frames: {{start: 1, end: 300, fps: 24}}
leaves:
  count: {count}
emitters:
  - {{name: over_box, center: [0.0, 3.2, 0.0], radii: [0.9, 0.4, 0.9], trunk: false,
     release: {{start_s: 0.0, end_s: {window}}}}}
  - {{name: over_ramp, center: [6.2, 2.6, 0.0], radii: [1.1, 0.4, 0.8], trunk: false,
     release: {{start_s: 0.0, end_s: {window}}}}}
  - {{name: by_wall, center: [-6.45, 3.2, 0.0], radii: [0.4, 0.4, 1.1], trunk: false,
     release: {{start_s: 0.0, end_s: {window}}}}}
wind: {{strength: 0.0, base_speed_mps: 0.0}}
set:
  - {{name: box, file: box.obj}}
  - {{name: ramp, file: ramp.obj}}
  - {{name: wall, file: wall.obj}}
"""


def write_yard(tmp_path, count=600, seed=5, window=2.0, extra=""):
    (tmp_path / "box.obj").write_text(box_obj((-1, 0, -1), (1, 1.2, 1)))
    (tmp_path / "ramp.obj").write_text(ramp_obj())
    (tmp_path / "wall.obj").write_text(wall_obj())
    path = tmp_path / "yard.yaml"
    path.write_text(YARD.format(seed=seed, count=count, window=window) + extra)
    return path


def yard_sim(path, overrides=()):
    from leafpipe.config import load_shot
    from leafpipe.sim import LeafSim

    loaded = load_shot(path, list(overrides))
    return LeafSim(loaded.shot, base_dir=loaded.base_dir)


@pytest.fixture(scope="module")
def yard(tmp_path_factory, llvm_module):
    """600 leaves over the box, the ramp and the wall, still air; states at every frame of 6 s."""
    path = write_yard(tmp_path_factory.mktemp("yard"))
    sim = yard_sim(path)
    size = sim.static_numpy("id")["size"].astype(np.float64)
    states = {f: sim.to_numpy(sim.state_at(f)) for f in range(2, 146)}
    return path, sim, size, states


def deepest(v):
    return max(depth_box(v).max(), depth_ramp(v).max(), depth_wall(v).max())


# ----------------------------------------------------------------------------- interface
def test_shot_colliders_set_bark_and_trunks(tmp_path, llvm):
    """Every set piece rests leaves; from_mesh bark and procedural trunks only deflect them; the
    merged mesh puts the rest surfaces first."""
    from leafpipe.config import load_shot
    from leafpipe.scene.colliders import shot_colliders

    (tmp_path / "box.obj").write_text(box_obj((-1, 0, -1), (1, 1.2, 1)))
    asset = (SCENES / "assets" / "birch.ply").resolve()
    path = tmp_path / "s.yaml"
    path.write_text(f"""version: 1
name: s
emitters:
  - {{name: canopy, center: [4, 3, 0], radii: [1, 0.5, 1]}}
  - {{name: birch, from_mesh: {{file: {asset}, translate: [-4, 0, 0]}}}}
set:
  - {{name: box, file: box.obj}}
""")
    loaded = load_shot(path)
    cols = shot_colliders(loaded)
    by = {m.name: m for m in cols.meshes}
    assert set(by) == {"box", "birch_bark", "canopy_trunk"}
    assert by["box"].rest and not by["birch_bark"].rest and not by["canopy_trunk"].rest
    assert by["box"].triangle_count == 12 and by["canopy_trunk"].triangle_count == 32
    import meshio                                              # the asset's triangle cells, read by meshio itself

    tris = sum(len(c.data) for c in meshio.read(asset).cells if c.type == "triangle")
    assert tris > 1000 and by["birch_bark"].triangle_count == tris
    assert np.allclose(by["box"].vertices.min(0), [-1, 0, -1]) and np.allclose(by["box"].vertices.max(0), [1, 1.2, 1])
    assert by["birch_bark"].vertices[:, 0].max() < 0          # translated to x = -4
    v, f, rest = cols.merged()
    assert rest == 12 and len(f) == cols.triangle_count == 12 + tris + 32
    assert np.allclose(v[f[:12]].reshape(-1, 3).max(0), [1, 1.2, 1])
    assert shot_colliders(loaded.shot, tmp_path).triangle_count == cols.triangle_count   # a bare shot too


def test_collision_settings_validated(shot_file):
    from leafpipe.config import load_shot
    from leafpipe.errors import ConfigError

    from conftest import MINIMAL_SHOT

    ok = load_shot(shot_file(MINIMAL_SHOT + "collision: {rest_slope_deg: 20, friction: 0.5}\n")).shot
    assert ok.collision.enabled and ok.collision.rest_slope_deg == 20 and ok.collision.friction == 0.5
    assert load_shot(shot_file(MINIMAL_SHOT)).shot.collision.rest_slope_deg == 35
    for bad in ("{rest_slope_deg: 95}", "{friction: 1.0}", "{friction: -0.1}", "{sticky: true}"):
        with pytest.raises(ConfigError, match="collision"):
            load_shot(shot_file(MINIMAL_SHOT + f"collision: {bad}\n"))


def test_occupancy_grid_covers_every_point_near_a_triangle(llvm):
    """Every point within the margin of a triangle lies in a set cell (sampled triangle points,
    offsets in random directions up to 0.98 margin); points far from all are free."""
    from leafpipe.sim.collide import occupancy_grid

    rng = np.random.default_rng(1)
    tris = rng.uniform(-2, 2, (40, 3, 3))
    tris[:5] *= 0.05                                           # small ones
    tris[5:8] = tris[5:8] * 3.0                                # long ones (split along their edges)
    verts, faces = tris.reshape(-1, 3), np.arange(120).reshape(-1, 3)
    margin = 0.3
    lo, cell, dims, words = occupancy_grid(verts, faces, margin, cell=0.25)
    a, b = rng.uniform(size=(2, 40, 200))
    a, b = np.where(a + b > 1, 1 - a, a), np.where(a + b > 1, 1 - b, b)
    pts = tris[:, None, 0] + a[..., None] * (tris[:, None, 1] - tris[:, None, 0]) + b[..., None] * (tris[:, None, 2] - tris[:, None, 0])
    d = rng.normal(size=pts.shape)
    d *= (rng.uniform(0, 0.98 * margin, pts.shape[:2]) / np.linalg.norm(d, axis=-1))[..., None]
    q = (pts + d).reshape(-1, 3)

    def is_set(p):
        c = np.floor((p - lo) / cell).astype(np.int64)
        assert np.all((c >= 0) & (c < dims))
        idx = (c[:, 2] * dims[1] + c[:, 1]) * dims[0] + c[:, 0]
        return ((words[idx >> 5] >> (idx & 31).astype(np.uint32)) & 1) == 1

    assert is_set(q).all()
    far = lo + np.array([0.1, 0.1, 0.1])                       # the grid's corner: more than a margin away
    assert not is_set(far[None])[0]


# ----------------------------------------------------------------------------- penetration
def test_no_vertex_inside_at_frames_and_sub_frames(yard):
    """600 leaves, 6 s, every frame and the sub-frames -0.5, -0.25, +0.25: no quad vertex inside the
    box, the ramp or the wall, none below the ground."""
    path, sim, size, states = yard
    worst = 0.0
    for st in states.values():
        v = quad_vertices(st, size)
        worst = max(worst, deepest(v))
        assert v[..., 1].min() > sim.params.ground - INSIDE_TOL
    for f in range(3, 146, 3):
        for off in (-0.5, -0.25, 0.25):
            v = quad_vertices(sim.to_numpy(sim.state_at(f, off)), size)
            worst = max(worst, deepest(v))
    assert worst < INSIDE_TOL, worst


def test_box_top_rest_ramp_normals_and_wall(yard):
    """On the box top leaves rest at its height, flat and landed (velocities zero); on the 20 degree
    ramp settled leaves' normals are within 10 degrees of the ramp's; on the 85 degree wall no leaf
    is at rest after 2 s (any resting leaf by the wall lies on the ground)."""
    path, sim, size, states = yard
    st = states[145]
    t = sim.time_of(145)
    v = quad_vertices(st, size)
    low = v[..., 1].min(1)
    p = st["positions"]
    on_box = (np.abs(p[:, 0]) < 1) & (np.abs(p[:, 2]) < 1) & (low > 1.19) & (low < 1.2 + 0.003)
    assert on_box.sum() >= 30                                 # lying on the top: at rest there
    assert st["landed"][on_box].all() and np.all(st["velocities"][on_box] == 0)
    settled = on_box & (st["landing_time"] < t - 0.4)
    assert np.all((low[settled] > 1.2 - INSIDE_TOL) & (low[settled] < 1.2 + 0.0026))
    assert np.all(np.abs(leaf_normals(st)[settled][:, 1]) > math.cos(math.radians(1.0)))
    ramp_n = np.array([-math.sin(math.radians(20)), COS20, 0.0])
    on_ramp = (p[:, 0] > 4.6) & (p[:, 0] < 7.5) & (np.abs(p[:, 2]) < 1) & (low > 0.01) & st["landed"] \
        & (st["landing_time"] < t - 0.4)
    assert on_ramp.sum() >= 20
    cos = np.abs(leaf_normals(st)[on_ramp] @ ramp_n)
    assert cos.min() > math.cos(math.radians(10.0)), np.degrees(np.arccos(cos.min()))
    for f in range(2 * 24 + 1, 146, 6):
        s = states[f]
        by_wall = s["positions"][:, 0] < -4.5
        lowest = quad_vertices(s, size)[..., 1].min(1)
        assert not np.any(by_wall & s["landed"] & (lowest > 0.01)), f
    wall_leaves = p[:, 0] < -4.5
    assert (states[145]["landed"] & wall_leaves).sum() > 50           # they reached the ground


def test_resting_leaves_stay_bit_for_bit(yard):
    path, sim, size, states = yard
    a, b = states[130], states[145]
    still = a["landed"] & b["landed"] & (a["landing_time"] < sim.time_of(130) - 0.4)
    assert still.sum() > 100
    for k in ("positions", "orientations", "velocities", "landing_time"):
        assert np.array_equal(a[k][still], b[k][still]), k


# ----------------------------------------------------------------------------- determinism
def test_chunkings_bit_identical_with_colliders(yard):
    """A frame computed alone, after earlier frames, after a seek back, and a sub-frame alone or
    in sequence: the same bits."""
    path, sim, size, states = yard
    alone = yard_sim(path)
    for f in (100, 61, 145):                              # seeking backwards restarts from 0
        a = alone.to_numpy(alone.state_at(f))
        for k in a:
            assert np.array_equal(a[k], states[f][k]), (f, k)
    sub_a = alone.to_numpy(alone.state_at(80, 0.3))
    chunk = yard_sim(path)
    chunk.state_at(79)
    sub_b = chunk.to_numpy(chunk.state_at(80, 0.3))
    c = chunk.to_numpy(chunk.state_at(81))
    for k in c:
        assert np.array_equal(sub_a[k], sub_b[k]), k
        assert np.array_equal(c[k], states[81][k]), k


def test_far_colliders_change_no_leaf(tmp_path, llvm):
    """Colliders 100 m away: every leaf as without collisions (to the rounding of the 8-lane frame
    kernels the colliders need, 1e-5 m), landing at the same frames."""
    path = write_yard(tmp_path, count=300)
    text = path.read_text().replace("- {name: box, file: box.obj}", "- {name: box, file: box.obj, translate: [100, 0, 0]}")
    text = text.replace("- {name: ramp, file: ramp.obj}", "- {name: ramp, file: ramp.obj, translate: [100, 0, 0]}")
    text = text.replace("- {name: wall, file: wall.obj}", "- {name: wall, file: wall.obj, translate: [100, 0, 0]}")
    path.write_text(text)
    far, off = yard_sim(path), yard_sim(path, ["collision.enabled=false"])
    assert far.params.collide is not None and off.params.collide is None
    for f in (30, 70, 120):
        a, b = far.to_numpy(far.state_at(f)), off.to_numpy(off.state_at(f))
        assert np.array_equal(a["landed"], b["landed"]), f
        assert np.abs(a["positions"] - b["positions"]).max() < 1e-5, f


# ----------------------------------------------------------------------------- numpy reference
def test_contact_rule_matches_numpy_reference(tmp_path, llvm):
    """300 leaves over the box and the ramp, still air, at frames and sub-frames over 5 s: rest
    state and landing agree, and positions within 1e-3 m, for at least 99 % of the leaves over the
    first 4 s and 98 % at 5 s (float32 kernels vs float64 reference: a leaf sliding on a surface for
    seconds is corrected every step, and the two part slowly; measured: the worst agreeing leaf
    1e-6 m at 0.5 s, 6e-5 m at 4 s, 7e-4 m at 4.25 s; at 5 s four leaves 2-6 mm apart, each grown
    from below 1e-3 m, none a different decision)."""
    from collide_reference import ContactReference
    from leafpipe.sim.reference import ReferenceSim

    path = write_yard(tmp_path, count=300, window=1.5)
    sim = yard_sim(path)
    cols = sim.inputs.collision.colliders
    v, f, rest = cols.merged()
    cp = sim.params.collide
    grid = (np.array(cp.origin), 1.0 / cp.inv_cell, np.array(cp.dims), np.asarray(sim.colliders.grid))
    ref = ReferenceSim(sim.reference_inputs(), sim.params, sim.dataset.samples)
    con = ContactReference(ref, v.astype(np.float64)[f.astype(np.int64)], rest, 35.0, 0.3, grid,
                           sim.params.settle_time, sim.params.ground)
    checked = 0
    for frame, off in ((24, 0.0), (48, 0.25), (60, 0.0), (84, -0.25), (96, 0.0), (120, 0.0)):
        t = sim.time_of(frame, off)
        a = sim.to_numpy(sim.state_at(frame, off), order="sim")
        b = con.state_at_time(t)
        released = np.asarray(sim.cons.release_time) < t
        same = (a["landed"] == b["landed"]) & np.isclose(a["landing_time"], b["landing_time"], rtol=0, atol=1e-3)
        err = np.abs(a["positions"] - b["position"]).max(1)
        good = same & (err < 1e-3)
        assert good[released].mean() >= (0.99 if frame <= 96 else 0.98), (frame, good[released].mean())
        checked += released.sum()
    assert checked > 1000


# ----------------------------------------------------------------------------- the issue's figures
@pytest.mark.slow
def test_issue_box_3000_leaves(tmp_path, llvm):
    """The issue's headline: a 2 m x 1.2 m x 2 m box (OBJ set piece) under a 2 m wide canopy, still
    air, 8 s, 3000 leaves: no leaf inside the box at any frame (no vertex, every frame), at least 100
    at rest on its top."""
    (tmp_path / "box.obj").write_text(box_obj((-1, 0, -1), (1, 1.2, 1)))
    path = tmp_path / "box.yaml"
    path.write_text("""version: 1
name: box
seed: 5
frames: {start: 1, end: 192, fps: 24}
leaves: {count: 3000}
emitters:
  - {name: canopy, center: [0, 3.5, 0], radii: [1, 0.5, 1], trunk: false, release: {start_s: 0.0, end_s: 2.0}}
wind: {strength: 0.0, base_speed_mps: 0.0}
set:
  - {name: box, file: box.obj}
""")
    sim = yard_sim(path)
    size = sim.static_numpy("id")["size"].astype(np.float64)
    inside = np.zeros(sim.n, bool)
    for f in range(2, 193):
        inside |= (depth_box(quad_vertices(sim.to_numpy(sim.state_at(f)), size)) > INSIDE_TOL).any(1)
    st = sim.to_numpy(sim.state_at(192))
    low = quad_vertices(st, size)[..., 1].min(1)
    on_top = st["landed"] & (np.abs(st["positions"][:, 0]) < 1) & (np.abs(st["positions"][:, 2]) < 1) & (low > 1.19)
    print(f"box: {inside.sum()} of {sim.n} leaves inside at some frame, {on_top.sum()} at rest on the top")
    assert inside.sum() == 0
    assert on_top.sum() >= 100


@pytest.mark.slow
def test_issue_penetration_5000_leaves_10_s(tmp_path, llvm):
    """The issue's penetration test: 5000 leaves over 10 s above a box, a 20 degree ramp and an 85
    degree wall, every frame and the sub-frames +-0.25: no vertex inside any of them."""
    path = write_yard(tmp_path, count=5000, seed=9, window=4.0)
    sim = yard_sim(path)
    size = sim.static_numpy("id")["size"].astype(np.float64)
    worst = 0.0
    for f in range(2, 241):
        for off in ((0.0, -0.25, 0.25) if f % 2 else (0.0,)):
            worst = max(worst, deepest(quad_vertices(sim.to_numpy(sim.state_at(f, off)), size)))
    assert worst < INSIDE_TOL, worst


# ----------------------------------------------------------------------------- outputs agree
def test_simulate_and_cache_put_a_resting_leaf_on_the_box(tmp_path, capsys, llvm):
    """`simulate`'s npz and the USD cache: a leaf at rest on the box lies on its top (lowest vertex
    within the lift of 1.2 m), landed, with zero velocity, in both; the two agree."""
    from leafpipe.cli import main
    from leafpipe.usd.read import read_sample

    (tmp_path / "box.obj").write_text(box_obj((-1, 0, -1), (1, 1.2, 1)))
    path = tmp_path / "pile.yaml"
    path.write_text("""version: 1
name: pile
seed: 2
frames: {start: 1, end: 72, fps: 24}
leaves: {count: 40}
emitters:
  - {name: canopy, center: [0, 2.2, 0], radii: [0.6, 0.2, 0.6], trunk: false, release: {start_s: 0.0, end_s: 0.5}}
wind: {strength: 0.0, base_speed_mps: 0.0}
set:
  - {name: box, file: box.obj}
""")
    f = 72
    assert main(["simulate", str(path), "--frames", f"{f}", "-o", str(tmp_path / "s.npz")]) == 0
    assert main(["cache", str(path), "--out", str(tmp_path / "c")]) == 0
    capsys.readouterr()
    npz = np.load(tmp_path / "s.npz")
    ids, sample = read_sample(tmp_path / "c" / "pile.usdc", f)
    order = np.argsort(ids)
    pos_c, vel_c = sample.positions[order], sample.velocities[order]
    pos, vel, landed = npz["positions"][0], npz["velocities"][0], npz["landed"][0]
    from leafpipe.config import load_shot
    from leafpipe.sim import LeafSim

    sim = LeafSim(load_shot(path).shot, base_dir=tmp_path)
    sizes = sim.static_numpy("id")["size"].astype(np.float64)
    low = quad_vertices({"positions": pos, "orientations": npz["orientations"][0]}, sizes)[..., 1].min(1)
    on_top = (np.abs(pos[:, 0]) < 1) & (np.abs(pos[:, 2]) < 1) & (low > 1.2 - INSIDE_TOL) & (low < 1.2 + 0.0026)
    assert on_top.sum() >= 10
    assert landed[on_top].all() and np.all(vel[on_top] == 0) and np.all(vel_c[on_top] == 0)
    np.testing.assert_allclose(pos_c, pos, rtol=0, atol=1e-6)      # the cache stores the same positions


def test_leaves_rest_on_a_height_field(tmp_path, llvm):
    """A ground.heightmap (a 2 x 2 16-bit PNG: a plane rising 1.2 m over 6 m along +x, 11.3 degrees)
    is a rest surface: no vertex below it at frames and sub-frames, settled leaves on it lie within
    10 degrees of its normal and are landed; the analytic plane waits at its lowest point."""
    from PIL import Image

    Image.fromarray(np.array([[0, 65535], [0, 65535]], np.uint16)).save(tmp_path / "slope.png")
    path = tmp_path / "slope.yaml"
    path.write_text("""version: 1
name: slope
seed: 4
frames: {start: 1, end: 120, fps: 24}
leaves: {count: 300}
emitters:
  - {name: canopy, center: [0.5, 3.5, 0], radii: [1.5, 0.4, 1.5], trunk: false, release: {start_s: 0.0, end_s: 1.0}}
wind: {strength: 0.0, base_speed_mps: 0.0}
ground: {height: 0.0, heightmap: {file: slope.png, size_m: 6.0, height_m: 1.2}}
""")
    sim = yard_sim(path)
    assert sim.params.ground == 0.0 and sim.inputs.collision.colliders.meshes[0].name == "ground"
    size = sim.static_numpy("id")["size"].astype(np.float64)

    def below(v):                                  # how far under the plane y = (x / 6 + 1/2) 1.2, over the map
        over = (np.abs(v[..., 0]) <= 3.0) & (np.abs(v[..., 2]) <= 3.0)    # (gliding leaves may leave it)
        return np.where(over, ((v[..., 0] / 6.0 + 0.5) * 1.2 - v[..., 1]) / math.hypot(1.0, 0.2), -1.0)

    for f in range(2, 121, 2):
        for off in ((0.0, 0.25) if f % 4 == 0 else (0.0,)):
            st = sim.to_numpy(sim.state_at(f, off))
            assert below(quad_vertices(st, size)).max() < INSIDE_TOL, (f, off)
    st = sim.to_numpy(sim.state_at(120))
    settled = st["landed"] & (st["landing_time"] < sim.time_of(120) - 0.4)
    assert settled.sum() > 200
    n = np.array([-0.2, 1.0, 0.0]) / math.hypot(1.0, 0.2)
    assert np.abs(leaf_normals(st)[settled] @ n).min() > math.cos(math.radians(10.0))


def test_bench_motion_tells_a_correction_from_the_push_decaying():
    """bench motion's contact frames: a push that only follows its rate's exponential decay
    (closed form, tau = 0.3 s) is not a contact; one a collider moved by 1 mm more is."""
    from leafpipe.bench.motion import corrected

    tau, dt = 0.3, np.full(5, 1 / 24)
    rate = np.zeros((6, 2, 3))
    push = np.zeros((6, 2, 3))
    rate[0] = [[0.5, -0.2, 0.1], [0.0, 0.3, 0.0]]
    for f in range(1, 6):
        rate[f] = rate[f - 1] * math.exp(-dt[0] / tau)
        push[f] = push[f - 1] + (rate[f - 1] - rate[f]) * tau      # integral of the decaying rate
    push[3:, 1] += [0.0, 0.001, 0.0]                                # leaf 1 corrected at frame 3
    got = corrected(push, rate, dt, tau)
    assert not got[:, 0].any()
    assert got[:, 1].tolist() == [False, False, False, True, False, False]
