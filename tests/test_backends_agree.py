"""LLVM and CUDA agree: one small shot simulated on both backends, one small frame rendered on both.

Both backends run the same Dr.Jit code in float32. They differ where the compilers do: CUDA
contracts ``a * b + c`` into fused multiply-adds where LLVM may not, and the two lower rsqrt,
sin/cos, exp/log and atan2 to different instruction sequences (last-bit differences). The
tolerances below follow from the float32-vs-float64 errors measured in ``test_sim.py`` (each
backend lies within 2e-5 m of the float64 reference in the air and 7e-5 m at rest, so the two lie
within the sum of those): positions 1e-4 m in the air and 2e-4 m at rest, orientations
1 - |q.q'| < 1e-5, velocities 2e-3 m/s. Landing is a threshold, so a leaf may land one step apart
on the two backends: at least 95 % of the leaves must agree on it, and only those are compared.

A frame: the same camera rays meet the same quads (the sampler's streams are the same on both),
so alpha, depth and the leaves' Cryptomatte coverage agree pixel by pixel up to the few pixels
where a ray grazes an edge (at least 97 % of pixels within 1e-3); the beauty's paths part after
a bounce or two, so it is compared as two Monte Carlo estimates of one image: K frames of a
static scene (each frame draws its own seeds) per backend give per-pixel means and variances,
and Welch's z = (m_llvm - m_cuda) / sqrt((v_llvm + v_cuda) / K) must lie within 3.29 (two-sided
1e-3) for at least 95 % of pixel channels (about 99 % do for equal images with K = 8: the t tail
at 14 degrees of freedom), and the image means within 1 %.

Where the GPU machine has no libLLVM (a machine lent for the CUDA check), the LLVM side is read
from a file this module writes on an LLVM machine (``python tests/test_backends_agree.py PATH``;
``make device-bundle`` writes ``.devcarry/llvm_agree.npz``), stamped with a hash of leafpipe's
sources and this file so that results of other code are refused, not compared.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, cuda_available, llvm_available, selected_backend
from imaging import Quads, crypto_matte, facing_quad, load, rgb, write_shot

pytestmark = pytest.mark.cuda

SIM_FRAMES = ((13, 0.0), (49, 0.25), (120, 0.0), (200, -0.4))
W, H, SPP, K = 48, 27, 8, 8
Z_CRIT, PASS_RATE = 3.29, 0.95
REFERENCE = Path(os.environ.get("LEAFPIPE_LLVM_AGREE", ROOT / ".devcarry" / "llvm_agree.npz"))


def source_hash() -> str:
    """sha256 of leafpipe's Python sources, the shared image helpers and this file."""
    h = hashlib.sha256()
    files = sorted((ROOT / "leafpipe").rglob("*.py")) + [Path(__file__).resolve(), ROOT / "tests" / "imaging.py"]
    for p in files:
        h.update(p.relative_to(ROOT).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


# ----------------------------------------------------------------------------- the two workloads
def simulate(name: str) -> dict:
    """States (leaf-id order) of a 96-leaf shot with wind at a few frames and sub-frames."""
    from leafpipe.backend import init_backend
    from leafpipe.config import validate_dict
    from leafpipe.motion.dataset import load_dataset
    from leafpipe.sim import LeafSim

    init_backend(name)
    raw = {"version": 1, "name": "agree", "seed": 5, "frames": {"start": 1, "end": 240, "fps": 24},
           "leaves": {"count": 96, "species": [{"name": "maple", "weight": 0.6}, {"name": "birch", "weight": 0.4}]},
           "emitters": [{"name": "a", "center": [0.0, 4.0, 0.0], "radii": [1.0, 0.6, 1.0],
                         "release": {"start_s": 0.0, "end_s": 2.0}}],
           "wind": {"strength": 0.6, "base_speed_mps": 0.8, "direction": [1.0, 0.0, 0.5]}}
    sim = LeafSim(validate_dict(raw, file="<agree>"), load_dataset())
    out = {}
    for frame, off in SIM_FRAMES:
        s = sim.to_numpy(sim.state_at(frame, off))
        for k in ("leaf_id", "positions", "orientations", "velocities", "landed"):
            out[f"sim.{frame}.{off}.{k}"] = s[k]
    return out


def render(name: str, tmp: Path) -> dict:
    """K frames of a static scene (sun, sky, ground, eight textured maple leaves) on ``name``:
    beauty RGB (K, H, W, 3) and frame 1's alpha, depth and one leaf's Cryptomatte coverage."""
    from leafpipe.backend import init_backend
    from leafpipe.render.outputs.exr import read_exr
    from leafpipe.render.frame import render_frames

    init_backend(name)
    rng = np.random.default_rng(4)
    centres = rng.uniform([-1.2, 0.3, -1.0], [1.2, 1.4, 0.6], (8, 3))
    corners = [facing_quad(c[0], c[1], 0.25, c[2]) for c in centres]
    shot = write_shot(tmp / "s.yaml", res=(W, H), spp=SPP, max_depth=3,
                      camera="{position: [0.0, 1.5, 6.0], target: [0.0, 0.6, 0.0], focal_length_mm: 35.0}",
                      ground="{height: 0.0, size_m: 30.0, colour: '#808060'}")
    # No denoised layer: it adds nothing backend-dependent and OIDN is not carried to the GPU machine.
    loaded = load(shot, ["render.denoise=false", f"frames.end={K}"])
    out = str(tmp / name / "t.####.exr")
    render_frames(loaded, list(range(1, K + 1)), out, leaf_source=Quads(corners, species=0),
                  log_json=False, progress=False, command_line="test")
    frames = [read_exr(out.replace("####", f"{f:04d}"))[0] for f in range(1, K + 1)]
    first = frames[0]
    return {"beauty": np.stack([rgb(ch) for ch in frames]),
            "A": first["A"].astype(np.float64), "Z": first["Z"].astype(np.float64),
            "leaf": crypto_matte(first, "leaf.3", "CryptoLeaf")}


def llvm_side(workload, tmp: Path) -> dict:
    """The LLVM results: computed here where libLLVM is present, else read from the reference file."""
    key = workload.__name__
    if llvm_available():
        return workload("llvm", tmp) if key == "render" else workload("llvm")
    if not REFERENCE.exists():
        pytest.skip(f"no LLVM here and no {REFERENCE.name} (make device-bundle writes it)")
    ref = np.load(REFERENCE)
    if str(ref["source_hash"]) != source_hash():
        pytest.fail(f"{REFERENCE} was written by other sources; rebuild it (make device-bundle)")
    return {k.split("/", 1)[1]: ref[k] for k in ref.files if k.startswith(key + "/")}


@pytest.fixture
def both(tmp_path):
    """Run a workload on LLVM and CUDA; the backend in use before is restored after."""
    if not cuda_available():
        pytest.skip("CUDA backend not available on this machine")

    def run(workload):
        with selected_backend("cuda"):               # restores the backend selected before
            a = llvm_side(workload, tmp_path)
            b = workload("cuda", tmp_path) if workload is render else workload("cuda")
        return a, b

    return run


# ----------------------------------------------------------------------------- tests
def test_simulation_states_agree(both):
    a, b = both(simulate)
    for frame, off in SIM_FRAMES:
        k = f"sim.{frame}.{off}."
        assert np.array_equal(a[k + "leaf_id"], b[k + "leaf_id"])
        same = a[k + "landed"] == b[k + "landed"]
        assert same.mean() >= 0.95, (frame, off, same.mean())
        err = np.abs(a[k + "positions"] - b[k + "positions"]).max(axis=1)
        air, rest = same & ~a[k + "landed"], same & a[k + "landed"]
        assert not air.any() or err[air].max() < 1e-4, (frame, off, err[air].max())
        assert not rest.any() or err[rest].max() < 2e-4, (frame, off, err[rest].max())
        dots = np.abs((a[k + "orientations"] * b[k + "orientations"]).sum(axis=1))[same]
        assert dots.min() > 1 - 1e-5, (frame, off, 1 - dots.min())
        v_err = np.abs(a[k + "velocities"] - b[k + "velocities"]).max(axis=1)[same]
        assert v_err.max() < 2e-3, (frame, off, v_err.max())
    assert a[f"sim.{SIM_FRAMES[0][0]}.{SIM_FRAMES[0][1]}.landed"].mean() < 0.5      # in the air early
    assert a[f"sim.{SIM_FRAMES[-1][0]}.{SIM_FRAMES[-1][1]}.landed"].mean() > 0.5    # at rest late


def test_small_frame_agrees(both):
    a, b = both(render)
    # First-hit layers: the same rays on the same quads, up to the rays that graze an edge.
    for key in ("A", "leaf"):
        close = np.abs(a[key] - b[key]) <= 1e-3 + 1e-3 * np.abs(a[key])
        assert close.mean() >= 0.97, (key, close.mean())
    assert 0.05 < a["A"].mean() < 0.95 and a["leaf"].max() > 0.5           # leaves and sky in view
    close = np.abs(a["Z"] - b["Z"]) <= 1e-3 * np.abs(a["Z"])
    assert close.mean() >= 0.97, close.mean()
    # Beauty: two Monte Carlo estimates of one image.
    ma, mb = a["beauty"].mean(0), b["beauty"].mean(0)
    half = (1e-3 * np.abs(ma)) ** 2                                        # the EXR's half rounding
    va, vb = a["beauty"].var(0, ddof=1) + half, b["beauty"].var(0, ddof=1) + half
    z = (ma - mb) / np.sqrt((va + vb) / K + 1e-12)
    rate = float(np.mean(np.abs(z) < Z_CRIT))
    assert rate >= PASS_RATE, f"only {rate:.3f} of pixel channels agree (|z| < {Z_CRIT})"
    assert abs(mb.mean() / ma.mean() - 1.0) < 0.01, (ma.mean(), mb.mean())


# ----------------------------------------------------------------------------- the reference file
def write_reference(path: Path) -> None:
    """Write the LLVM side of both tests to ``path`` (npz), for a GPU machine without libLLVM."""
    import tempfile

    arrays = {"source_hash": np.array(source_hash())}
    arrays.update({f"simulate/{k}": v for k, v in simulate("llvm").items()})
    with tempfile.TemporaryDirectory() as tmp:
        arrays.update({f"render/{k}": v for k, v in render("llvm", Path(tmp)).items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    part = path.with_name(path.name + ".part.npz")
    np.savez_compressed(part, **arrays)
    part.replace(path)


if __name__ == "__main__":
    write_reference(Path(sys.argv[1]) if len(sys.argv) > 1 else REFERENCE)
    print(f"wrote {sys.argv[1] if len(sys.argv) > 1 else REFERENCE}")
