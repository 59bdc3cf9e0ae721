"""The benchmark commands print one JSON object whose figures are consistent with each other."""

import json

import pytest

from conftest import SCENES
from leafpipe.cli import main


def _json(capsys):
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_bench_sim_json(capsys, llvm):
    assert main(["bench", "sim", str(SCENES / "default.yaml"), "--leaves", "3000", "--frames", "3",
                 "--numpy-leaves", "500", "--json"]) == 0
    r = _json(capsys)
    for k in ("drjit_ms_per_frame", "numpy_ms_per_frame", "ratio", "bytes_per_leaf",
              "measured_bandwidth_gbps", "bandwidth_fraction", "compile_ms", "peak_rss_mb"):
        assert isinstance(r[k], (int, float)) and r[k] >= 0, k
    assert r["ratio"] == pytest.approx(r["numpy_ms_per_frame"] / r["drjit_ms_per_frame"], rel=0.02)
    expect = r["bytes_per_leaf"] * 3000 / (r["drjit_ms_per_frame"] * 1e-3) / (r["measured_bandwidth_gbps"] * 1e9)
    assert r["bandwidth_fraction"] == pytest.approx(expect, rel=0.02, abs=1e-3)
    assert r["kernels_compiled_after_first"] == 0          # time is opaque: no recompiling per frame
    assert r["packet_width"] == 16
    tree, air = r["regimes"]["on_tree"], r["regimes"]["in_air"]
    assert tree["released_fraction"] < 0.1 and air["released_fraction"] == 1.0
    assert air["bytes_per_leaf"] == r["bytes_per_leaf_released"] > tree["bytes_per_leaf"]
    for g in (tree, air):
        expect = g["bytes_per_leaf"] * 3000 / (g["ms_per_frame"] * 1e-3) / (r["measured_bandwidth_gbps"] * 1e9)
        assert g["bandwidth_fraction"] == pytest.approx(expect, rel=0.02, abs=1e-3)
        assert g["core_ns_per_leaf"] == pytest.approx(g["ms_per_frame"] * 1e6 * r["threads"] / 3000, rel=0.02)
    fl = r["floor_kernels"]
    assert set(fl) == {"stream", "+table", "+wind", "+rotation", "all", "bytes_per_leaf"}
    for k in ("stream", "+table", "+wind", "+rotation", "all"):
        expect = fl["bytes_per_leaf"] * 3000 / (fl[k]["ms_per_frame"] * 1e-3) / (r["measured_bandwidth_gbps"] * 1e9)
        assert fl[k]["bandwidth_fraction"] == pytest.approx(expect, rel=0.02, abs=1e-3), k


def test_bench_frame_json(capsys, llvm):
    assert main(["bench", "frame", str(SCENES / "default.yaml"), "--res", "32x18", "--spp", "1",
                 "--leaves", "200", "-D", "render.aov_spp=1", "--json"]) == 0
    r = _json(capsys)
    st = r["stages"]
    assert set(st) == {"simulate", "geometry", "bvh_update", "render", "aov", "write"}
    assert r["total_s"] == pytest.approx(sum(st.values()), abs=2e-3)
    assert r["non_render_share"] == pytest.approx((r["total_s"] - st["render"] - st["aov"]) / r["total_s"], abs=2e-3)
    assert r["aov_share"] == pytest.approx(st["aov"] / r["total_s"], abs=2e-3)
    assert r["peak_rss_mib"] > 0 and r["resolution"] == [32, 18] and r["leaves"] == 200
