"""Tests of leafpipe.sim.quads (Fig. 8 geometry reconstruction): edge lengths equal the leaf sizes,
vertices coplanar, winding normal = leaf normal = vertex normals, per-species atlas UVs, faces,
and the buffers a Mitsuba mesh accepts. Tolerances: float32 rounding, 1e-5 m / 1e-5.
"""

from __future__ import annotations

import numpy as np
import pytest

from test_sim import make_shot


@pytest.fixture(scope="module")
def dataset():
    from leafpipe.motion.dataset import load_dataset

    return load_dataset()


def _quads(dataset, frame=30, count=50):
    from leafpipe.sim import LeafSim

    shot = make_shot(leaves__count=count, leaves__species=[
        {"name": "maple", "size_m": [0.1, 0.12]}, {"name": "oak", "size_m": [0.07, 0.11]},
        {"name": "birch", "size_m": [0.05, 0.07]}])
    sim = LeafSim(shot, dataset)
    st = sim.state_at(frame)
    qb = sim.quads(st)
    return sim, st, qb


def test_quad_geometry(backend_name, dataset):
    sim, st, qb = _quads(dataset)
    n = sim.n
    assert qb.leaf_count == n
    v = np.asarray(qb.vertex_positions).reshape(n, 4, 3).astype(np.float64)
    size = np.stack([np.asarray(sim.geo.size[i]) for i in range(2)], 1)
    # Edge lengths: 0-1 and 3-2 along Tan (size x), 1-2 and 0-3 along Lup (size y).
    np.testing.assert_allclose(np.linalg.norm(v[:, 1] - v[:, 0], axis=1), size[:, 0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(v[:, 2] - v[:, 3], axis=1), size[:, 0], rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(v[:, 2] - v[:, 1], axis=1), size[:, 1], rtol=0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(v[:, 3] - v[:, 0], axis=1), size[:, 1], rtol=0, atol=1e-5)
    # Right angles, coplanar, centred on C.
    np.testing.assert_allclose(((v[:, 1] - v[:, 0]) * (v[:, 3] - v[:, 0])).sum(1), 0, atol=1e-6)
    pos = np.stack([np.asarray(st.position[i]) for i in range(3)], 1)
    np.testing.assert_allclose(v.mean(1), pos, rtol=0, atol=1e-5)
    nrm = np.asarray(qb.vertex_normals).reshape(n, 4, 3)
    assert np.all(nrm == nrm[:, :1])
    np.testing.assert_allclose(((v[:, 2] - v[:, 0]) * nrm[:, 0]).sum(1), 0, atol=1e-6)   # coplanar
    # Winding normal of both triangles == leaf normal (from the orientation quaternion).
    f = np.asarray(qb.faces).reshape(2 * n, 3)
    flat = v.reshape(-1, 3)
    tri = flat[f]
    wn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    wn /= np.linalg.norm(wn, axis=1, keepdims=True)
    np.testing.assert_allclose(wn, np.repeat(nrm[:, 0], 2, axis=0), rtol=0, atol=1e-4)
    assert f.min() == 0 and f.max() == 4 * n - 1
    q = np.stack([np.asarray(st.orientation[i]) for i in range(4)], 1)
    x, y, z, w = q.T
    n_q = np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], 1)
    np.testing.assert_allclose(nrm[:, 0], n_q, rtol=0, atol=1e-6)


def test_quad_uvs_per_species(backend_name, dataset):
    sim, st, qb = _quads(dataset, count=60)
    n = sim.n
    uv = np.asarray(qb.vertex_texcoords).reshape(n, 4, 2)
    sp = np.asarray(sim.geo.species)
    assert set(np.unique(sp)) == {0, 1, 2}
    for s in range(3):
        u = uv[sp == s, :, 0]
        np.testing.assert_allclose(u.min(1), s / 3, atol=1e-7)
        np.testing.assert_allclose(u.max(1), (s + 1) / 3, atol=1e-7)
    # v: 0 at the stem (vertices 0, 1), 1 at the tip (2, 3); u: s/3 at -Tan (0, 3).
    assert np.all(uv[:, [0, 1], 1] == 0) and np.all(uv[:, [2, 3], 1] == 1)
    np.testing.assert_allclose(uv[:, [0, 3], 0], np.repeat((sp / 3)[:, None], 2, 1), atol=1e-7)


def test_quads_one_kernel_each_and_mitsuba_mesh(backend_name, dataset):
    import drjit as dr
    import mitsuba as mi

    sim, st, qb = _quads(dataset)
    st2 = sim.state_at(31)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history()
    qb2 = sim.quads(st2)
    hist = dr.kernel_history()
    dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert len(hist) == 1                          # positions + normals in one kernel; faces/uvs cached
    mesh = mi.Mesh("leaves", vertex_count=4 * sim.n, face_count=2 * sim.n, has_vertex_normals=True,
                   has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = qb2.vertex_positions
    params["faces"] = qb2.faces
    params["vertex_texcoords"] = qb2.vertex_texcoords
    params["vertex_normals"] = qb2.vertex_normals
    params.update()
    bb = mesh.bbox()
    assert bb.valid()
    # The mesh's bounding box is the min and max of the vertices we gave it (float32, exact).
    v = np.asarray(qb2.vertex_positions).reshape(-1, 3)
    np.testing.assert_array_equal(np.array([bb.min[i] for i in range(3)], np.float32), v.min(0))
    np.testing.assert_array_equal(np.array([bb.max[i] for i in range(3)], np.float32), v.max(0))
    assert np.all(v.max(0) - v.min(0) > 0.05)      # 50 leaves spread over metres, not one point
