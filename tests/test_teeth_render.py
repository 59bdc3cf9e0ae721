"""Render tests with independent references: what `leafpipe render` writes (read back with OpenEXR
itself), the denoiser's guides and thread count (OIDN called here directly), the preview settings
stamped into the header, per-frame noise that changes with the frame, the per-frame JSON lines,
and the Cryptomatte header against MurmurHash3 values typed in here.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import mitsuba as mi
import numpy as np
import OpenEXR
import pytest

from conftest import ROOT, SCENES
from leafpipe.cli import main

TINY_SHOT = """\
version: 1
name: tiny
seed: 3
frames: {start: 1, end: 6, fps: 24}
leaves:
  count: 300
emitters:
  - {name: tree, center: [0, 3, 0], radii: [1, 0.5, 1]}
camera: {position: [0.0, 2.0, 5.0], target: [0.0, 2.6, 0.0]}
render:
  motion_blur: {shutter_deg: 0}
outputs:
  exr: {colour_space: rec709}
  preview: {exposure_ev: 1.5, view: standard}
"""
STAGES = ("simulate", "geometry", "bvh_update", "render", "aov", "denoise", "write")   # README, "Rendering"


def _read(path):
    """(channels, header) with OpenEXR itself, every part's channels."""
    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = {}
        for part in f.parts:
            ch.update({n: np.asarray(c.pixels) for n, c in part.channels.items()})
        return ch, dict(f.header())


def _rgb(ch, prefix="", names="RGB"):
    return np.stack([ch[prefix + c].astype(np.float64) for c in names], axis=-1)


def _relmse(x, ref):
    x, ref = np.asarray(x, np.float64), np.asarray(ref, np.float64)
    return float(np.mean((x - ref) ** 2 / (ref ** 2 + 0.01)))


def _srgb8(lin):
    """IEC 61966-2-1 sRGB 8-bit code values of linear values."""
    x = np.clip(lin, 0.0, 1.0)
    return np.round(np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055) * 255.0)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, llvm_module):
    """Frames 1-3 of the tiny shot at 32x18, 2 spp: (shot file, output dir)."""
    tmp = tmp_path_factory.mktemp("teeth_render")
    shot = tmp / "tiny.yaml"
    shot.write_text(TINY_SHOT)
    out = tmp / "out"
    assert main(["render", str(shot), "--frames", "1:3", "--out", str(out), "--res", "32x18", "--spp", "2"]) == 0
    return shot, out


# ------------------------------------------------------------------------------ render.jsonl
def test_render_jsonl_has_one_line_per_frame_with_the_stage_seconds(tiny):
    """README: "Per frame a JSON line with the seconds of each stage (simulate, geometry,
    bvh_update, render, aov, denoise, write) goes to DIR/<shot>.render.jsonl"."""
    _, out = tiny
    lines = (out / "tiny.render.jsonl").read_text().splitlines()
    rows = [json.loads(s) for s in lines]
    assert [r["frame"] for r in rows] == [1, 2, 3]
    for r, f in zip(rows, (1, 2, 3), strict=True):
        assert Path(r["path"]).name == f"tiny.{f:04d}.exr" and Path(r["path"]).is_file()
        for stage in STAGES:
            assert isinstance(r[stage], (int, float)) and r[stage] >= 0, (f, stage, r)
        assert r["render"] > 0 and r["write"] > 0


def test_log_json_sends_the_lines_to_stdout(tiny, tmp_path, capsys):
    shot, _ = tiny
    out = tmp_path / "o"
    assert main(["render", str(shot), "--frames", "4", "--out", str(out), "--res", "32x18", "--spp", "1",
                 "--log-json"]) == 0
    rows = [json.loads(s) for s in capsys.readouterr().out.splitlines() if s.startswith("{")]
    assert [r["frame"] for r in rows] == [4] and all(k in rows[0] for k in STAGES)
    assert not (out / "tiny.render.jsonl").exists()


# ------------------------------------------------------------------------------ preview settings
def test_preview_settings_are_stamped_and_used(tiny, tmp_path):
    """outputs.preview (exposure 1.5 EV, view standard) reaches the EXR header, and `leafpipe
    preview` without --exposure/--view shows the frame through it: sRGB of 2^1.5 x the denoised
    layer (rec709 output: the standard view is the plain sRGB encoding)."""
    _, out = tiny
    ch, header = _read(out / "tiny.0002.exr")
    assert header["leafpipe/previewExposure"] == pytest.approx(1.5)
    assert header["leafpipe/previewView"] == "standard"
    png = tmp_path / "p"
    assert main(["preview", str(out / "tiny.0002.exr"), "-o", str(png)]) == 0
    got = np.array(mi.Bitmap(str(png / "tiny.0002.png"))).astype(np.int64)
    want = _srgb8(2.0 ** 1.5 * _rgb(ch, "denoised."))
    assert np.abs(got - want).max() <= 1
    assert np.abs(got - _srgb8(_rgb(ch, "denoised."))).max() > 8           # not at 0 EV


# ------------------------------------------------------------------------------ denoiser
def _known_image(h=180, w=320, seed=1):
    """(clean, noisy, albedo, normal): two albedo halves meeting at x = w/2 under smooth light,
    multiplied by exponential noise of mean 1 (the spread of a 1-spp estimate)."""
    y, x = np.mgrid[0:h, 0:w] / float(w)
    albedo = np.where((x < 0.5)[..., None], [0.8, 0.3, 0.1], [0.1, 0.5, 0.7])
    clean = albedo * (0.5 + x + 0.5 * y)[..., None]
    noisy = clean * np.random.default_rng(seed).exponential(1.0, clean.shape)
    return clean, noisy, albedo, np.broadcast_to([0.0, 0.0, 1.0], clean.shape)


@pytest.mark.parametrize("seed", [1, 2])
def test_denoise_bounds_need_the_guides(seed):
    """The albedo guide carries the edge the noise hides. Measured (relMSE against the clean image;
    noisy 0.80): guided 0.0035-0.0037 over the image and 0.025-0.031 in the 8 columns around the
    edge; without guides 0.0057-0.0063 and 0.060-0.066; albedo alone 0.0050-0.0054 and 0.043-0.049.
    Bounds: the image under noisy / 160 (0.0050) and the edge band under 0.04."""
    from leafpipe.render.outputs.denoise import denoise

    clean, noisy, albedo, normal = _known_image(seed=seed)
    out = denoise(noisy, albedo, normal)
    band = slice(160 - 4, 160 + 4)
    assert _relmse(out, clean) < _relmse(noisy, clean) / 160, _relmse(out, clean)
    assert _relmse(out[:, band], clean[:, band]) < 0.04, _relmse(out[:, band], clean[:, band])


def _oidn(color, albedo=None, normal=None, threads=4):
    """OIDN's RT filter (HDR, high quality) on a CPU device of ``threads`` threads, called here."""
    import mitsuba_oidn as oidn

    dev = oidn.Device(oidn.DeviceType.CPU)
    dev.num_threads = threads
    c = np.ascontiguousarray(np.clip(color, 0.0, None), np.float32)
    guides = [None if g is None else np.ascontiguousarray(np.clip(g, lo, 1.0), np.float32)
              for g, lo in ((albedo, 0.0), (normal, -1.0))]
    out = np.empty_like(c)
    oidn.denoise(c, *guides, hdr=True, quality=oidn.Quality.High, device=dev, output=out)
    return out.astype(np.float64)


def test_denoised_layer_is_oidn_guided_by_the_frames_albedo_and_normal(tmp_path, llvm):
    """The frame's denoised layer is OIDN run on its own beauty guided by its own albedo and N
    layers (rec709 output, so the beauty is what OIDN saw, to half precision): measured relMSE
    1.5e-8 against the guided call made here, 2.5e-3 against an unguided one, 3.6e-3 against albedo
    alone. Bound 1e-6, and the unguided call 100x farther."""
    out = tmp_path / "r"
    assert main(["render", str(SCENES / "default.yaml"), "--frames", "1060", "--out", str(out), "--res", "64x36",
                 "--leaves", "300", "--spp", "2", "-D", "render.motion_blur.shutter_deg=0",
                 "-D", "outputs.exr.colour_space=rec709"]) == 0
    ch, _ = _read(out / "garden.1060.exr")
    raw, den = _rgb(ch), _rgb(ch, "denoised.")
    guided = _oidn(raw, _rgb(ch, "albedo."), _rgb(ch, "N.", "XYZ"))
    unguided = _oidn(raw)
    assert _relmse(den, guided) < 1e-6, _relmse(den, guided)
    assert _relmse(den, unguided) > 100 * max(_relmse(den, guided), 1e-8)


_THREADS_SCRIPT = """\
import hashlib, sys
import drjit as dr
import numpy as np
dr.set_thread_count(int(sys.argv[1]))
from leafpipe.render.outputs.denoise import denoise
out = []
for h, w in ((180, 320), (270, 480)):
    y, x = np.mgrid[0:h, 0:w] / float(w)
    albedo = np.where((x < 0.5)[..., None], [0.8, 0.3, 0.1], [0.1, 0.5, 0.7])
    noisy = albedo * (0.5 + x + 0.5 * y)[..., None] * np.random.default_rng(1).exponential(1.0, albedo.shape)
    d = denoise(noisy, albedo, np.broadcast_to([0.0, 0.0, 1.0], albedo.shape))
    out.append(hashlib.sha256(np.ascontiguousarray(d).tobytes()).hexdigest())
print(" ".join(out), dr.thread_count())
"""


def test_denoise_bits_do_not_follow_the_thread_pool():
    """The denoised bits are those of a 4-thread OIDN device (README, "Reproducibility": a fixed
    pool of 4 threads) whatever Dr.Jit's (the machine's) thread count: processes with 1 and 8
    Dr.Jit threads give the same sha256 as OIDN called here with 4 threads. OIDN's result does
    depend on its thread count (measured here: at 320x180 1 thread differs from 2-4 and 8 from
    both; at 480x270 2, 3 and 4 all differ), so a device sized by the machine fails this."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    got = {}
    for k in (1, 8):
        r = subprocess.run([sys.executable, "-c", _THREADS_SCRIPT, str(k)], capture_output=True, text=True,
                           env=env, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
        *digests, count = r.stdout.split()
        assert int(count) == k
        got[k] = digests
    want = []
    for h, w in ((180, 320), (270, 480)):
        y, x = np.mgrid[0:h, 0:w] / float(w)
        albedo = np.where((x < 0.5)[..., None], [0.8, 0.3, 0.1], [0.1, 0.5, 0.7])
        noisy = albedo * (0.5 + x + 0.5 * y)[..., None] * np.random.default_rng(1).exponential(1.0, albedo.shape)
        d = _oidn(noisy, albedo, np.broadcast_to([0.0, 0.0, 1.0], albedo.shape), threads=4)
        want.append(hashlib.sha256(np.ascontiguousarray(d).tobytes()).hexdigest())
    assert got[1] == got[8] == want, (got, want)


# ------------------------------------------------------------------------------ sampler seed
STATIC_SHOT = """\
version: 1
name: static
seed: 3
frames: {start: 1, end: 4, fps: 24}
leaves: {count: 20}
emitters:
  - {name: far, center: [0, 3, 80], radii: [1, 0.5, 1], trunk: false}
camera: {position: [0.0, 1.5, 5.0], target: [0.0, 0.5, 0.0]}
render:
  motion_blur: {shutter_deg: 0}
  denoise: false
"""


def test_successive_frames_of_a_static_scene_have_independent_noise(tmp_path, llvm):
    """A static view (ground and sky; the only leaves 80 m behind the camera): frames 1 and 2 at
    1 spp differ only by their noise. Against a 16-spp render R of frame 3, the residuals
    e_k = I_k - R of independent frames correlate only through R's own noise, var(R) / (var(I) +
    var(R)) = 1/17 = 0.06, give or take 0.02 (1 / sqrt(2304 pixels)); the same noise in both frames
    gives 1. Bound 0.25. (Measured: 0.047; with the frame left out of the seed, 1.0.)"""
    from leafpipe.render.outputs.exr import read_exr

    shot = tmp_path / "static.yaml"
    shot.write_text(STATIC_SHOT)
    assert main(["render", str(shot), "--frames", "1:2", "--out", str(tmp_path / "lo"), "--res", "64x36",
                 "--spp", "1"]) == 0
    assert main(["render", str(shot), "--frames", "3", "--out", str(tmp_path / "hi"), "--res", "64x36",
                 "--spp", "16"]) == 0

    def rgb(p):
        return _rgb(read_exr(p)[0])

    a, b = rgb(tmp_path / "lo" / "static.0001.exr"), rgb(tmp_path / "lo" / "static.0002.exr")
    ref = rgb(tmp_path / "hi" / "static.0003.exr")
    ea, eb = (a - ref).ravel(), (b - ref).ravel()
    assert ea.std() > 1e-3                                     # there is noise to compare
    rho = float(np.corrcoef(ea, eb)[0, 1])
    assert abs(rho) < 0.25, rho


# ------------------------------------------------------------------------------ Cryptomatte header
# MurmurHash3_x86_32 (seed 0) of the UTF-8 names, computed once with the mmh3 library; none of
# these has exponent bits 0 or 255, so the float ID's bits are the hash itself.
MMH3 = {"CryptoLeaf": 0xC7143C90, "CryptoObject": 0x3AE39A58, "leaves": 0x1872FA34, "ground": 0xC5B51EDE,
        "tree_trunk": 0x5065B071}


def test_cryptomatte_header_is_the_specs(tiny):
    """The rendered header names its layers by the first 7 hex digits of the type names' IDs
    (typed in), with the spec's hash and conversion names; each leaf's manifest ID is
    MurmurHash3 of "leaf.<id>" (mmh3 here, with the float32 fix-up written out), and every ID in the
    rank channels is one of the manifest's."""
    import mmh3

    _, out = tiny
    ch, header = _read(out / "tiny.0003.exr")
    for typ in ("CryptoLeaf", "CryptoObject"):
        key = f"{MMH3[typ]:08x}"[:7]
        assert header[f"cryptomatte/{key}/name"] == typ
        assert header[f"cryptomatte/{key}/hash"] == "MurmurHash3_32"
        assert header[f"cryptomatte/{key}/conversion"] == "uint32_to_float32"
    objects = json.loads(header[f"cryptomatte/{MMH3['CryptoObject'] >> 4:07x}/manifest"])
    for name in ("leaves", "ground", "tree_trunk"):
        assert objects[name] == f"{MMH3[name]:08x}", name
    leaves = json.loads(header[f"cryptomatte/{MMH3['CryptoLeaf'] >> 4:07x}/manifest"])
    assert leaves and all(n.startswith("leaf.") and n[5:].isdigit() for n in leaves)

    def float_id_bits(name):
        h = mmh3.hash(name.encode("utf-8"), 0, signed=False)
        exp = (h >> 23) & 0xFF
        return h ^ (1 << 23) if exp in (0, 255) else h

    for name, hex8 in leaves.items():
        assert hex8 == f"{float_id_bits(name):08x}", name
    ids = np.concatenate([ch[f"CryptoLeaf0{k}.{c}"].astype(np.float32).view(np.uint32).ravel()
                          for k in range(3) for c in "RB"])
    manifest_bits = {int(h, 16) for h in leaves.values()}
    seen = set(np.unique(ids).tolist()) - {0}
    assert seen and seen <= manifest_bits
