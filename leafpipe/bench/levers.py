"""``bench quality``'s cost levers: each alone and all together, seconds to the target relMSE.

The levers (``render.*`` of the shot, everything else as the shot says):

* ``plain``: the raw beauty of the spp sweep (:mod:`.quality`'s rows).
* ``denoise``: the denoised layer of the same sweep (its seconds include the denoise stage).
* ``simplify``: ``render.simplify.enabled``, spp sweep, raw beauty.
* ``filter``: ``render.filter = gaussian``, spp sweep, raw beauty.
* ``adaptive``: ``render.adaptive`` with ``min_spp`` :data:`ADAPTIVE_MIN_SPP`, ``max_spp`` the
  sweep's largest, threshold swept over :data:`THRESHOLD_FACTORS` times the target relMSE.
* ``all``: the four together (simplify, gaussian, adaptive sweep, denoised layer).

Every image is compared with a FULL-GEOMETRY reference (``ref_spp``, no simplification, no
adaptivity), so simplification's approximation counts as error. A pixel filter changes what the
image is (a Gaussian-filtered frame is not a noisy box-filtered one), so ``filter`` and ``all`` are
compared with a reference rendered with the same filter; they also report the relMSE of their
least-noisy frame against the box reference (``relmse_vs_box_ref``), which is the blur itself.
Per lever: the rows (seconds, relMSE, mean-luminance bias against its reference), the seconds to the
target, ``speedup`` = plain's seconds to the target / the lever's, and ``bias``, the mean-luminance
bias of its least-noisy frame (``(mean Y - mean Y_ref) / mean Y_ref``, Rec.709 weights).
"""

from __future__ import annotations

import numpy as np

LEVERS = ("plain", "simplify", "adaptive", "filter", "denoise", "all")
THRESHOLD_FACTORS = (8.0, 4.0, 2.0, 1.0, 0.5, 0.25)
ADAPTIVE_MIN_SPP = 4
FILTER = "gaussian"
def bench_levers(loaded, frame: int, tmp: str, ref: np.ndarray, rows: list[dict], target: float,
                 levers, ref_spp: int, max_spp: int, repeats: int) -> dict:
    """Each lever of ``levers`` (module docstring) against the reference ``ref`` (the box, full
    geometry one of :func:`leafpipe.bench.quality.bench_quality`, whose spp sweep is ``rows``)."""
    from leafpipe.bench.measure import _render, bias, time_to_reach, with_render

    unknown = sorted(set(levers) - set(LEVERS))
    if unknown:
        raise ValueError(f"unknown levers {unknown} (known: {', '.join(LEVERS)})")
    r0 = loaded.shot.render
    simp = r0.simplify.model_copy(update={"enabled": True})
    spps = [row["spp"] for row in rows]
    refs = {"box": ref}

    def reference(filt: str) -> np.ndarray:
        if filt not in refs:
            refs[filt] = _render(with_render(loaded, spp=ref_spp, denoise=False, filter=filt), frame, tmp,
                                 f"ref_{filt}")[0]["beauty"]
        return refs[filt]

    def sweep(name, configs, layer, filt):
        reference(filt)
        _render(with_render(loaded, **configs[0][1]), frame, tmp, "warmup")   # its kernels compiled here
        out = []
        for label, fields in configs:
            n = repeats if fields.get("spp", 1) <= 16 else 1
            runs = [_render(with_render(loaded, **fields), frame, tmp, name) for _ in range(n)]
            img = runs[0][0][layer]
            secs = min(sum(t.values()) - (t["denoise"] if layer == "beauty" else 0.0) for _, t in runs)
            out.append({"at": label, "seconds": round(secs, 4), "relmse": _rel(img, reference(filt)),
                        "bias": round(bias(img, reference(filt)), 5), "img": img})
        return out

    def adaptive_configs(extra):
        return [(f, {"adaptive": r0.adaptive.model_copy(update={"threshold": f * target, "min_spp": ADAPTIVE_MIN_SPP,
                                                                 "max_spp": max(max_spp, ADAPTIVE_MIN_SPP)}),
                     **extra}) for f in THRESHOLD_FACTORS]

    spp_configs = [(s, {"spp": s, "denoise": False}) for s in spps]
    plan = {
        "simplify": lambda: sweep("simplify", [(s, dict(c, simplify=simp)) for s, c in spp_configs], "beauty", "box"),
        "filter": lambda: sweep("filter", [(s, dict(c, filter=FILTER)) for s, c in spp_configs], "beauty", FILTER),
        "adaptive": lambda: sweep("adaptive", adaptive_configs({"denoise": False}), "beauty", "box"),
        "all": lambda: sweep("all", adaptive_configs({"denoise": True, "simplify": simp, "filter": FILTER}),
                             "denoised", FILTER),
    }
    out: dict = {}
    for name in levers:
        if name in ("plain", "denoise"):
            key = "raw" if name == "plain" else "denoised"
            res = [{"at": r["spp"], "seconds": r[f"seconds_{key}"], "relmse": r[f"relmse_{key}"],
                    "bias": r[f"bias_{key}"]} for r in rows]
        else:
            res = plan[name]()
        t = time_to_reach([r["seconds"] for r in res], [r["relmse"] for r in res], target)
        entry = {"name": name, "seconds_to_target": t, "rows": [{k: v for k, v in r.items() if k != "img"}
                                                                 for r in res]}
        entry["bias"] = res[-1]["bias"]
        if "img" in res[-1]:
            if name in ("filter", "all"):
                entry["relmse_vs_box_ref"] = _rel(res[-1]["img"], ref)
        out[name] = entry
    plain_t = time_to_reach([r["seconds_raw"] for r in rows], [r["relmse_raw"] for r in rows], target)
    for entry in out.values():
        t = entry["seconds_to_target"]
        entry["speedup"] = round(plain_t / t, 3) if plain_t and t else None
    return out


def _rel(img, ref) -> float:
    from leafpipe.bench.measure import rel_mse

    return rel_mse(img, ref)
