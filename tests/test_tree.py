"""`leafpipe asset tree`: deterministic procedural trees, read back with meshio."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from leafpipe.scene.tree import TREES, grow_tree, write_tree


@pytest.mark.parametrize("species", sorted(TREES))
def test_tree_geometry(species):
    """Bark is closed rings of tapered cylinders standing on the ground; every card is a planar
    rectangle of the species' leaf size (+-15 %), its stem end on or near a twig, above the ground."""
    sp = TREES[species]
    t = grow_tree(species, 7)
    v = t.vertices.astype(np.float64)
    assert v[:, 1].min() >= 0.0 and np.isclose(v[t.bark].reshape(-1, 3)[:, 1].min(), 0.0)
    tips = sp.children ** sp.depth
    assert len(t.cards) == tips * sp.leaves_per_tip
    c = v[t.cards]                                              # (C, 4, 3)
    width = np.linalg.norm(c[:, 1] - c[:, 0], axis=1)
    length = np.linalg.norm(c[:, 3] - c[:, 0], axis=1)
    assert np.all(np.abs(width / sp.leaf_size[0] - 1) <= 0.15 + 1e-6)
    assert np.all(np.abs(length / sp.leaf_size[1] - 1) <= 0.15 + 1e-6)
    assert np.allclose(c[:, 2] - c[:, 1], c[:, 3] - c[:, 0], atol=1e-5)            # parallelogram ...
    assert np.allclose(np.einsum("ij,ij->i", c[:, 1] - c[:, 0], c[:, 3] - c[:, 0]), 0, atol=1e-5)  # ... right angles
    assert np.all(t.bark < len(v)) and np.all(t.cards < len(v))
    assert v[:, 1].max() > sp.trunk_height                      # the crown rises above the trunk


def test_same_seed_same_tree_other_seed_other_tree(tmp_path):
    a, b, c = grow_tree("oak", 3), grow_tree("oak", 3), grow_tree("oak", 4)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.cards, b.cards)
    assert not np.array_equal(a.vertices, c.vertices)
    for suffix in (".ply", ".obj"):     # the same bytes (meshio's time stamp is dropped)
        p1, p2 = write_tree(a, tmp_path / f"a{suffix}"), write_tree(b, tmp_path / f"b{suffix}")
        assert p1.read_bytes() == p2.read_bytes()


# The default shot's trees (scenes/assets/README.md): species -> (seed, depth, leaves per tip).
DEFAULT_ASSETS = {"maple": (3, 6, 20), "oak": (3, 6, 20), "birch": (3, 8, 24)}


@pytest.mark.parametrize("species", sorted(DEFAULT_ASSETS))
def test_default_shot_trees_are_asset_tree_output(tmp_path, species):
    """scenes/assets/*.ply are what `leafpipe asset tree` writes with the documented arguments,
    byte for byte; depth and leaves per tip set the card count (children^depth twigs)."""
    from pathlib import Path

    seed, depth, per_tip = DEFAULT_ASSETS[species]
    out = tmp_path / f"{species}.ply"
    r = subprocess.run([sys.executable, "-m", "leafpipe", "asset", "tree", "--species", species, "--seed", str(seed),
                        "--depth", str(depth), "--leaves-per-tip", str(per_tip), "-o", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    committed = Path(__file__).resolve().parents[1] / "scenes" / "assets" / f"{species}.ply"
    assert out.read_bytes() == committed.read_bytes()
    assert f"{TREES[species].children ** depth * per_tip} leaf cards" in r.stdout


def test_bad_depth_is_refused(tmp_path):
    r = subprocess.run([sys.executable, "-m", "leafpipe", "asset", "tree", "--species", "oak", "--depth", "0", "-o",
                        str(tmp_path / "t.ply")], capture_output=True, text=True)
    assert r.returncode == 2 and "--depth" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "t.ply").exists()


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_cli_writes_a_mesh_meshio_reads_back(tmp_path, suffix):
    import meshio

    out = tmp_path / f"maple{suffix}"
    r = subprocess.run([sys.executable, "-m", "leafpipe", "asset", "tree", "--species", "maple", "--seed", "2",
                        "-o", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    m = meshio.read(out)
    want = grow_tree("maple", 2)
    cells = {c.type: c.data for c in m.cells}
    assert np.allclose(m.points, want.vertices, atol=1e-5)
    assert np.array_equal(cells["triangle"], want.bark) and np.array_equal(cells["quad"], want.cards)


def test_unknown_format_is_refused(tmp_path):
    r = subprocess.run([sys.executable, "-m", "leafpipe", "asset", "tree", "--species", "oak", "-o",
                        str(tmp_path / "t.fbx")], capture_output=True, text=True)
    assert r.returncode == 2 and "expected one of: .ply, .obj" in r.stderr and not (tmp_path / "t.fbx").exists()


@pytest.mark.parametrize("species", sorted(TREES))
def test_bark_is_closed_and_faces_outwards(species):
    """Every limb is a closed tube (each edge shared by two triangles, in opposite directions), the
    enclosed volume is positive (tetrahedra from the origin: faces wound counter-clockwise seen from
    outside), and the trunk's faces point away from its axis (the bug: rings wound inwards, which a
    one-sided material renders black)."""
    t = grow_tree(species, 5, depth=3, leaves_per_tip=2)
    v, f = t.vertices.astype(np.float64), t.bark.astype(np.int64)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len(np.unique(directed, axis=0)) == len(directed)              # no edge twice the same way ...
    rev = {tuple(e) for e in directed[:, ::-1].tolist()}
    assert all(tuple(e) in rev for e in directed.tolist())                # ... each has its twin reversed
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    sp = TREES[species]
    assert volume > 0.5 * np.pi * sp.trunk_radius ** 2 * sp.radius_ratio ** 2 * sp.trunk_height  # > a thin trunk
    n = np.cross(b - a, c - a)
    centre = (a + b + c) / 3.0
    trunk = (np.hypot(centre[:, 0], centre[:, 2]) < 1.5 * sp.trunk_radius) & (centre[:, 1] > 0.02) \
        & (centre[:, 1] < 0.3 * sp.trunk_height)
    radial = centre[trunk] * [1.0, 0.0, 1.0]
    assert trunk.sum() > 10 and np.mean(np.einsum("ij,ij->i", n[trunk], radial) > 0) > 0.99


def test_limbs_curve_and_taper():
    """The trunk is no straight cylinder: its ring centres leave the base-to-top line, and its radius
    shrinks upwards."""
    t = grow_tree("maple", 3, depth=2, leaves_per_tip=1)
    v = t.vertices.astype(np.float64)
    seg = 12                                              # the trunk's ring size, 8 rings + 2 caps
    rings = v[:8 * seg].reshape(8, seg, 3)
    centres = rings.mean(axis=1)
    radii = np.linalg.norm(rings - centres[:, None], axis=2).mean(axis=1)
    chord = centres[-1] - centres[0]
    off = np.linalg.norm(np.cross(centres - centres[0], chord / np.linalg.norm(chord)), axis=1)
    assert off.max() > 0.01                               # a curve, not a ruler
    assert np.all(np.diff(radii) < 0)                     # tapered all the way up
