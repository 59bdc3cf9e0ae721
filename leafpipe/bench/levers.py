"""``bench quality``'s cost levers: each alone and together, seconds to the target relMSE.

A lever is one of :data:`ATOMS` or several joined by ``+`` (``sobol+adaptive+denoise``); ``plain``
is none of them and ``all`` every one. What each turns on (``render.*`` of the shot, everything
else as the shot says):

* ``simplify``: ``render.simplify.enabled``.
* ``filter``: ``render.filter = gaussian``.
* ``sobol``: ``render.sampler = sobol`` (Owen-scrambled Sobol film, lens and first-surface samples).
* ``adaptive``: ``render.adaptive`` with ``min_spp`` :data:`ADAPTIVE_MIN_SPP`, ``max_spp`` the
  sweep's largest, threshold swept over :data:`THRESHOLD_FACTORS` times the target relMSE (without
  it: the spp sweep of the plain rows).
* ``denoise``: the ``denoised`` layer is compared (its seconds include the denoise stage).

``plain`` and ``denoise`` are the raw and denoised layers of :mod:`.quality`'s own sweep.

Every image is compared with a FULL-GEOMETRY reference (``ref_spp``, no simplification, no
adaptivity, the independent sampler), so simplification's approximation counts as error. A pixel
filter changes what the image is (a Gaussian-filtered frame is not a noisy box-filtered one), so a
lever with ``filter`` is compared with a reference rendered with the same filter; it also reports
the relMSE of its least-noisy frame against the box reference (``relmse_vs_box_ref``), which is
the blur itself. Per lever: the rows (seconds, relMSE, mean-luminance bias against its reference),
the seconds to the target, ``speedup`` = plain's seconds to the target / the lever's, and
``bias``, the mean-luminance bias of its least-noisy frame (``(mean Y - mean Y_ref) / mean Y_ref``,
Rec.709 weights).
"""

from __future__ import annotations

import numpy as np

ATOMS = ("simplify", "adaptive", "filter", "sobol", "denoise")
LEVERS = ("plain", "simplify", "adaptive", "filter", "sobol", "denoise", "all")   # the default report
THRESHOLD_FACTORS = (8.0, 4.0, 2.0, 1.0, 0.5, 0.25)
ADAPTIVE_MIN_SPP = 4
FILTER = "gaussian"


def atoms_of(name: str) -> tuple[str, ...]:
    """The atoms (:data:`ATOMS`) of a lever name; ValueError naming the unknown ones."""
    if name == "plain":
        return ()
    if name == "all":
        return ATOMS
    parts = tuple(x.strip() for x in name.split("+"))
    bad = [x for x in parts if x not in ATOMS]
    if bad or len(set(parts)) != len(parts):
        raise ValueError(f"unknown or repeated levers {bad or list(parts)} in {name!r} "
                         f"(known: plain, all, or {'+'.join(ATOMS)} joined by +)")
    return tuple(a for a in ATOMS if a in parts)


def bench_levers(loaded, frame: int, tmp: str, ref: np.ndarray, rows: list[dict], target: float,
                 levers, ref_spp: int, max_spp: int, repeats: int) -> dict:
    """Each lever of ``levers`` (module docstring) against the reference ``ref`` (the box, full
    geometry one of :func:`leafpipe.bench.quality.bench_quality`, whose spp sweep is ``rows``)."""
    from leafpipe.bench.measure import _render, bias, time_to_reach, with_render

    for name in levers:
        atoms_of(name)
    r0 = loaded.shot.render
    refs = {"box": ref}

    def reference(filt: str) -> np.ndarray:
        if filt not in refs:
            refs[filt] = _render(with_render(loaded, spp=ref_spp, denoise=False, filter=filt), frame, tmp,
                                 f"ref_{filt}")[0]["beauty"]
        return refs[filt]

    sweeps: dict = {}

    def sweep(atoms, layer, filt):
        """The rows of ``atoms``'s configs; renders shared by a lever and its ``+denoise`` twin (the
        raw layer's seconds leave the denoise stage out)."""
        key = tuple(a for a in atoms if a != "denoise")
        if key not in sweeps:
            reference(filt)
            configs = configs_of(key + ("denoise",))
            _render(with_render(loaded, **configs[0][1]), frame, tmp, "warmup")   # its kernels compiled here
            sweeps[key] = []
            for label, fields in configs:
                n = repeats if fields.get("spp", 1) <= 16 else 1
                runs = [_render(with_render(loaded, **fields), frame, tmp, "_".join(key)) for _ in range(n)]
                sweeps[key].append((label, runs[0][0], [t for _, t in runs]))    # the pixels: the same bits
        out = []
        for label, layers, stages in sweeps[key]:
            img = layers[layer]
            secs = min(sum(t.values()) - (t["denoise"] if layer == "beauty" else 0.0) for t in stages)
            out.append({"at": label, "seconds": round(secs, 4), "relmse": _rel(img, reference(filt)),
                        "bias": round(bias(img, reference(filt)), 5), "img": img})
        return out

    def configs_of(atoms):
        extra = {"denoise": "denoise" in atoms}
        if "simplify" in atoms:
            extra["simplify"] = r0.simplify.model_copy(update={"enabled": True})
        if "filter" in atoms:
            extra["filter"] = FILTER
        if "sobol" in atoms:
            extra["sampler"] = "sobol"
        if "adaptive" not in atoms:
            return [(row["spp"], {"spp": row["spp"], **extra}) for row in rows]
        return [(f, {"adaptive": r0.adaptive.model_copy(update={"threshold": f * target, "min_spp": ADAPTIVE_MIN_SPP,
                                                                 "max_spp": max(max_spp, ADAPTIVE_MIN_SPP)}),
                     **extra}) for f in THRESHOLD_FACTORS]

    out: dict = {}
    for name in levers:
        atoms = atoms_of(name)
        if set(atoms) <= {"denoise"}:        # plain and denoise: the quality sweep's own rows
            key = "denoised" if atoms else "raw"
            res = [{"at": r["spp"], "seconds": r[f"seconds_{key}"], "relmse": r[f"relmse_{key}"],
                    "bias": r[f"bias_{key}"]} for r in rows]
        else:
            res = sweep(atoms, "denoised" if "denoise" in atoms else "beauty", FILTER if "filter" in atoms else "box")
        t = time_to_reach([r["seconds"] for r in res], [r["relmse"] for r in res], target)
        entry = {"name": name, "atoms": list(atoms), "seconds_to_target": t,
                 "rows": [{k: v for k, v in r.items() if k != "img"} for r in res], "bias": res[-1]["bias"]}
        if "img" in res[-1] and "filter" in atoms:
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
