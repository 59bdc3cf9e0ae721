"""``bench quality``: error against compute, raw beauty and denoised layer, on one frame.

Every cost lever of the shot is turned off first (:func:`levers_off`: the independent sampler, the
box filter, no adaptive sampling, no simplification), so ``plain`` is the same baseline whatever
the shot's defaults. Renders the frame at a high-spp reference (``ref_spp``, 1024 by default), then at spp 1, 2, 4 ...
``max_spp`` (256), each through the real frame loop (:func:`leafpipe.render.frame.render_frames`,
denoise on) and read back from its EXR. Per spp it records the frame's seconds (all stages; the raw
beauty's without the ``denoise`` stage), the samples actually rendered (each motion-blur sub-frame
gets at least one, see :func:`leafpipe.render.frame.split_spp`) and the relMSE of ``R,G,B`` and of
``denoised.R,G,B`` against the reference's ``R,G,B``:

    relMSE = mean over pixels of the channel mean of (x - ref)^2 / (ref^2 + 0.01)

over all but the 0.1 % of pixels with the largest error (the output colour space's linear values;
0.01 keeps dark pixels from dominating). The trim is the usual one: before the firefly clamp
(``render.clamp``), a few isolated pixels hundreds of times too bright made the plain mean jump with
the spp (measured at 320x180: 0.0048 at 64 spp against 0.0017 at 32); with it the trim moves the
mean by ~5 %. The rows also carry the untrimmed means (``relmse_*_all``).

The target is the raw beauty's relMSE at ``target_spp`` (16 by default, the default
``render.spp``), or ``target`` given. The time to reach it is interpolated in log-log between the
two measured spp that straddle it (None where a curve never gets there), and ``speedup`` = raw
time / denoised time; ``speedup_by_target_spp`` gives it for every spp of the sweep as target.

``speedup_ceiling`` = the raw time to the target / the cheapest denoised frame's seconds: the
speedup of a denoiser that reached the target from the sweep's fewest samples. A frame's fixed costs
(simulate, BVH updates, write, denoise) bound it, whatever the denoiser does.

The reference and the sweep draw independent samples (a tile's sampler lanes are seeded from
``(seed, lane)``, a lane is ``(pixel - tile start) * spp + sample`` and the tiles depend on the spp,
see :func:`leafpipe.render.tracing.integrator.render_tile`, so a pixel's samples differ with the spp),
so every relMSE carries the reference's own variance on top, about ``ref_spp``/``s`` times smaller
than the raw one at ``s`` spp; measured with a second, independent 1024-spp reference at 320x180:
4.7e-5, 1.6 % of the 16-spp raw relMSE (``benchmarks/README.md``).
A warm-up render (1 spp, discarded) comes first, so JIT compilation is in no measured time. On a
shared machine the seconds of the short low-spp frames vary by 2x from run to run, so every spp up
to 16 is rendered ``repeats`` times (3) and its least seconds kept (the pixels are the same bits).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np

from leafpipe.bench.measure import EPS, TRIM, _render, bias, rel_mse, time_to_reach, with_render  # noqa: F401


def bench_quality(loaded, frame: int | None = None, ref_spp: int = 1024, max_spp: int = 256,
                  target_spp: int = 16, target: float | None = None, repeats: int = 3,
                  levers: tuple[str, ...] = ()) -> dict:
    """Render the reference and the spp sweep of ``frame`` and compare (see the module docstring);
    with ``levers`` (names of :data:`leafpipe.bench.levers.LEVERS`) also each cost lever alone and
    together (:func:`leafpipe.bench.levers.bench_levers`): then ``levers`` holds them, ``speedup``
    is the best lever's and ``speedup_denoise`` the denoiser's (otherwise ``speedup``).

    Returns:
        ``{"frame", "resolution", "leaves", "ref_spp", "ref_s", "rows": [{"spp", "spp_rendered", "seconds_raw",
        "seconds_denoised", "relmse_raw", "relmse_denoised", "relmse_raw_all", "relmse_denoised_all"}],
        "trim", "target_spp", "target_relmse", "seconds_to_target_raw", "seconds_to_target_denoised",
        "speedup", "speedup_ceiling", "speedup_by_target_spp": {spp: speedup or None}}``.
    """
    from leafpipe.render.frame import shutter_offsets, split_spp

    loaded = levers_off(loaded)
    shot = loaded.shot
    frame = shot.frames.start if frame is None else int(frame)
    n_sub = len(shutter_offsets(shot.render.motion_blur.shutter_deg, shot.render.motion_blur.samples))
    spps = [2 ** k for k in range(int(math.log2(max_spp)) + 1)]
    rows = []
    from leafpipe.atomic import scratch_dir

    with scratch_dir(Path(tempfile.gettempdir()) / "leafpipe-quality") as tmp:   # the one temp scheme
        _render(with_render(loaded, spp=1, denoise=True), frame, tmp, "warmup")
        ref, ref_t = _render(with_render(loaded, spp=ref_spp, denoise=False), frame, tmp, "ref")
        for spp in spps:
            row = _sweep_row(with_render(loaded, spp=spp, denoise=True), frame, tmp, ref["beauty"],
                             repeats if spp <= 16 else 1)
            rows.append({"spp": spp, "spp_rendered": sum(split_spp(spp, n_sub)), **row})
        report = {"frame": frame, "resolution": list(shot.render.resolution), "leaves": shot.leaves.count,
                  "ref_spp": ref_spp, "ref_s": round(sum(ref_t.values()), 3), "trim": TRIM, "rows": rows,
                  **_target(rows, target_spp, target),
                  "speedup_by_target_spp": {str(r["spp"]): _target(rows, r["spp"], None)["speedup"] for r in rows}}
        if levers:
            from leafpipe.bench.levers import bench_levers

            report["levers"] = bench_levers(loaded, frame, tmp, ref["beauty"], rows, report["target_relmse"],
                                            levers, ref_spp, max_spp, repeats)
            report["speedup_denoise"] = report["speedup"]
            best = max((v for v in report["levers"].values() if v.get("speedup")), key=lambda v: v["speedup"],
                       default=None)
            report["speedup"] = best["speedup"] if best else None
            report["best_lever"] = best["name"] if best else None
    return report


def levers_off(loaded):
    """The shot with every cost lever off (the reference and the ``plain`` rows): the independent
    sampler, the box filter, no adaptive sampling, no simplification; the levers are then turned
    on one by one (:mod:`.levers`), whatever the shot's own ``render`` says."""
    r = loaded.shot.render
    return with_render(loaded, sampler="independent", filter="box",
                       adaptive=r.adaptive.model_copy(update={"threshold": 0.0}),
                       simplify=r.simplify.model_copy(update={"enabled": False}))


def _sweep_row(loaded, frame: int, tmp: str, ref: np.ndarray, repeats: int) -> dict:
    """Seconds (least of ``repeats`` renders), relMSE (trimmed and not) and mean-luminance bias of
    one spp of the sweep."""
    runs = [_render(loaded, frame, tmp, f"spp{loaded.shot.render.spp}") for _ in range(repeats)]
    layers = runs[0][0]
    return {"seconds_raw": round(min(sum(t.values()) - t["denoise"] for _, t in runs), 4),
            "seconds_denoised": round(min(sum(t.values()) for _, t in runs), 4),
            "relmse_raw": rel_mse(layers["beauty"], ref), "relmse_denoised": rel_mse(layers["denoised"], ref),
            "bias_raw": round(bias(layers["beauty"], ref), 5), "bias_denoised": round(bias(layers["denoised"], ref), 5),
            "relmse_raw_all": rel_mse(layers["beauty"], ref, 0.0),
            "relmse_denoised_all": rel_mse(layers["denoised"], ref, 0.0)}


def _target(rows: list[dict], target_spp: int, target: float | None) -> dict:
    """The target relMSE, the times to reach it raw and denoised, and their ratio."""
    if target is None:
        at = [r for r in rows if r["spp"] == target_spp] or rows[-1:]
        target_spp, target = at[0]["spp"], at[0]["relmse_raw"]
    else:
        target_spp = None
    t_raw = time_to_reach([r["seconds_raw"] for r in rows], [r["relmse_raw"] for r in rows], target)
    t_den = time_to_reach([r["seconds_denoised"] for r in rows], [r["relmse_denoised"] for r in rows], target)
    cheapest = min(r["seconds_denoised"] for r in rows)
    return {"target_spp": target_spp, "target_relmse": target, "seconds_to_target_raw": t_raw,
            "seconds_to_target_denoised": t_den,
            "speedup": round(t_raw / t_den, 3) if t_raw and t_den else None,
            "speedup_ceiling": round(t_raw / cheapest, 3) if t_raw else None}


def plot(report: dict, path) -> None:
    """Log-log plot of relMSE against seconds, raw and denoised, with the target (PNG at ``path``).

    Needs matplotlib (the ``plot`` extra: ``pip install 'leafpipe[plot]'``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from leafpipe.atomic import atomic_output

    rows = report["rows"]
    fig, ax = plt.subplots(figsize=(7.2, 4.8) if report.get("levers") else (6.4, 4.2), dpi=120)
    for key, label, marker in (("raw", "raw beauty (plain)", "o"), ("denoised", "denoised (OIDN)", "s")):
        t, e = [r[f"seconds_{key}"] for r in rows], [r[f"relmse_{key}"] for r in rows]
        ax.loglog(t, e, marker=marker, label=label)
        for r, x, y in zip(rows, t, e, strict=True):
            ax.annotate(str(r["spp"]), (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7)
    for name, lever in (report.get("levers") or {}).items():      # each lever's curve, best first in the legend
        if name in ("plain", "denoise"):
            continue
        pts = [(r["seconds"], r["relmse"]) for r in lever["rows"]]     # in sweep order (spp or threshold)
        sp = lever.get("speedup")
        ax.loglog(*zip(*pts, strict=True), marker=".", linewidth=1,
                  label=f"{name}" + (f" ({sp:.2f}x)" if sp else " (never reaches the target)"))
    ax.axhline(report["target_relmse"], color="grey", linestyle="--", linewidth=1,
               label=f"target relMSE {report['target_relmse']:.3g}")
    w, h = report["resolution"]
    sp, ceil = report.get("speedup"), report.get("speedup_ceiling")
    ax.set_title(f"{w}x{h}, {report['leaves']:,} leaves, frame {report['frame']}, reference "
                 f"{report['ref_spp']} spp" + (f"; speedup {sp:.2f}x" if sp else "")
                 + (f" (ceiling {ceil:.2f}x)" if ceil else ""), fontsize=9)
    ax.set_xlabel("seconds per frame")
    ax.set_ylabel("relMSE vs reference")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7 if report.get("levers") else 8)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
