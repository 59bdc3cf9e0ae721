"""Why the denoiser gains little on the default shot: offline OIDN experiments on captured inputs.

    PYTHONPATH=$PWD python benchmarks/denoise_probe.py render DIR [WxH REF_SPP SPP,SPP,...]
                                                                     # ~10 min at 320x180 on 2 cores
    PYTHONPATH=$PWD python benchmarks/denoise_probe.py analyse DIR   # the tables in benchmarks/README.md
    PYTHONPATH=$PWD python benchmarks/denoise_probe.py figure DIR PNG

``render`` runs the real frame loop (default shot, frame 1060, 100k leaves; 320x180 at 1 ... 256 spp
unless given) and twice at the reference spp (1024) with independent seeds, and saves the
denoiser's float inputs (linear Rec.709 beauty, albedo, normal; coverage) per render as
``DIR/NAME.npz``. ``analyse`` denoises them with
OIDN variants (guides, prefiltered guides + ``cleanAux``, the reference's guides, quality, input
scale) and prints relMSE against the first reference (trimmed, as ``bench quality``), against the
mean of both, and that less the references' own variance ((a - b)^2 / 4 per pixel);
then where the error is (by the references' coverage). ``figure`` writes raw | denoised |
reference | raw error | denoised error at 4, 16 and 64 spp.
"""

from __future__ import annotations

import os
import sys
import tempfile

import numpy as np

SHOT = ("scenes/default.yaml", ["leaves.count=100000"])
FRAME = 1060
SPPS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
EPS = 0.01
CROP = np.s_[0:120, 0:176]     # the left tree, its canopy against the sky, and the ground


def render(out: str, res: str = "320x180", ref_spp: str = "1024", spps: str = ",".join(map(str, SPPS))) -> None:
    """Capture the denoiser's inputs of the sweep and of two independent references in ``out``."""
    import leafpipe.render.frame as frame
    from leafpipe.backend import init_backend
    from leafpipe.bench.quality import with_render
    from leafpipe.config import load_shot

    w, h = (int(v) for v in res.split("x"))
    loaded = load_shot(SHOT[0], [*SHOT[1], f"render.resolution=[{w}, {h}]"])
    init_backend(loaded.shot.backend)
    cap, denoised, seed = {}, frame._denoised, frame.frame_seed

    def grab(job, beauty, aov):
        cap.update(beauty=beauty.astype(np.float32), albedo=aov.albedo, normal=aov.normal, alpha=aov.alpha)
        return denoised(job, beauty, aov)

    frame._denoised = grab
    runs = [(int(s), "", f"spp{s}") for s in spps.split(",")]
    for spp, salt, name in runs + [(int(ref_spp), "", "ref_a"), (int(ref_spp), ":b", "ref_b")]:
        frame.frame_seed = (lambda s, f, k, p=0, salt=salt: seed(s, f, f"{k}{salt}", p)) if salt else seed
        with tempfile.TemporaryDirectory() as tmp:
            frame.render_frames(with_render(loaded, spp=spp, denoise=True), [FRAME], f"{tmp}/x.####.exr",
                                log_json=False, progress=False)
        np.savez(f"{out}/{name}.npz", **cap)
        print(name, flush=True)


def _oidn(b, alb=None, nrm=None, clean=False, scale=None, quality="High"):
    import mitsuba_oidn as oidn

    from leafpipe.render.outputs.denoise import _device

    f32 = lambda a: None if a is None else np.ascontiguousarray(a, np.float32)  # noqa: E731
    out = np.empty(b.shape, np.float32)
    oidn.denoise(f32(np.clip(b, 0, 65504)), f32(None if alb is None else np.clip(alb, 0, 1)),
                 f32(None if nrm is None else np.clip(nrm, -1, 1)), hdr=True, clean_aux=clean,
                 quality=getattr(oidn.Quality, quality), input_scale=scale, device=_device(), output=out)
    return out.astype(np.float64)


def _prefilter(name, img):
    """OIDN's own prefilter of a guide: the RT filter with only that guide set."""
    from leafpipe.render.outputs.denoise import _device

    flt = _device().new_filter("RT")
    img = np.ascontiguousarray(img, np.float32)
    out = np.empty_like(img)
    flt.set_image(name, img)
    flt.set_image("output", out)
    flt.execute()
    return out


def _per_pixel(x, ref):
    return ((x - ref) ** 2 / (ref * ref + EPS)).mean(-1)


def _variants(s, ref):
    return {"raw": s["beauty"], "albedo+normal (shipped)": _oidn(s["beauty"], s["albedo"], s["normal"]),
            "no guides": _oidn(s["beauty"]), "albedo only": _oidn(s["beauty"], s["albedo"]),
            "prefiltered + cleanAux": _oidn(s["beauty"], _prefilter("albedo", s["albedo"]),
                                            _prefilter("normal", s["normal"]), True),
            "reference guides + cleanAux": _oidn(s["beauty"], ref["albedo"], ref["normal"], True),
            "quality balanced": _oidn(s["beauty"], s["albedo"], s["normal"], quality="Balanced"),
            "input_scale 1": _oidn(s["beauty"], s["albedo"], s["normal"], scale=1.0)}


def analyse(d: str) -> None:
    """Print the variant table and the error by region (see the module docstring)."""
    from leafpipe.bench.quality import rel_mse

    ra, rb = (dict(np.load(f"{d}/ref_{k}.npz")) for k in "ab")
    a, b = ra["beauty"].astype(np.float64), rb["beauty"].astype(np.float64)
    ref2, var2 = 0.5 * (a + b), (a - b) ** 2 / 4
    cov = 0.5 * (ra["alpha"] + rb["alpha"])
    regions = {"sky": cov <= 1e-3, "partial": (cov > 1e-3) & (cov < 0.999), "covered": cov >= 0.999}
    print(f"reference noise: relMSE(ref_a, ref_b) = {rel_mse(a, b, 0):.3g} (twice one reference's)")
    print("pixels:", {k: round(float(m.mean()), 3) for k, m in regions.items()})
    for spp in [s for s in SPPS if os.path.exists(f"{d}/spp{s}.npz")]:
        s = dict(np.load(f"{d}/spp{spp}.npz"))
        for name, x in _variants(s, ra).items():
            pp = _per_pixel(x, ref2)
            top = np.sort(pp.ravel())[::-1]
            where = " ".join(f"{k} {pp[m].sum() / pp.sum():.2f}" for k, m in regions.items())
            less = float((((x - ref2) ** 2 - var2) / (ref2 ** 2 + EPS)).mean())
            print(f"{spp:4d} spp {name:28s} trimmed {rel_mse(x, a):.5f}  vs both refs {pp.mean():.5f}  "
                  f"less ref var {less:.5f}  top 10 % of pixels {top[:top.size // 10].sum() / pp.sum():.2f}  "
                  f"share: {where}", flush=True)
    dn = _oidn(a, ra["albedo"], ra["normal"])
    print(f"denoising a reference: relMSE to the other {rel_mse(a, b, 0):.3g} -> {rel_mse(dn, b, 0):.3g}")


def figure(d: str, png: str) -> None:
    """raw | denoised | reference | raw error | denoised error (log10 relMSE per pixel, 1e-4 .. 1e-1,
    black to white), at 4, 16 and 64 spp (rows), on :data:`CROP` of the frame."""
    from leafpipe.render.outputs.preview import srgb_encode, write_png

    ra, rb = (dict(np.load(f"{d}/ref_{k}.npz")) for k in "ab")
    ref = 0.5 * (ra["beauty"].astype(np.float64) + rb["beauty"])
    disp = lambda x: np.round(srgb_encode(np.clip(x * 2 ** 1.5, 0, 1)) * 255).astype(np.uint8)  # noqa: E731

    def err(x):
        g = np.clip((np.log10(np.maximum(_per_pixel(x, ref), 1e-5)) + 4) / 3, 0, 1)
        return np.repeat((g * 255).astype(np.uint8)[..., None], 3, -1)

    rows = []
    for spp in (4, 16, 64):
        s = dict(np.load(f"{d}/spp{spp}.npz"))
        dn = _oidn(s["beauty"], s["albedo"], s["normal"])
        panels = [disp(s["beauty"]), disp(dn), disp(ref), err(s["beauty"]), err(dn)]
        rows.append(np.concatenate([p[CROP] for p in panels], 1))
    write_png(png, np.concatenate(rows, 0))


if __name__ == "__main__":
    {"render": render, "analyse": analyse, "figure": figure}[sys.argv[1]](*sys.argv[2:])
