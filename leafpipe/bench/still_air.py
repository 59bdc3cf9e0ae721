"""``leafpipe bench motion --still-air``: the first metre of still-air falls, against measured falls.

The reference: 440 stereo-tracked falls of leaf-sized paper plates (80 g/m², radius 1.8-4.6 cm)
dropped about 1 m in still air (Howison, Hughes & Iida, Nature Machine Intelligence 2020). Its
p10/p25/p50/p75/p90 of three figures are :data:`MEASURED`.

The experiment (:func:`still_air_raw`): the shot's leaf population (species, sizes, mass per area,
features) hangs without sway in one ellipsoid canopy 3-4 m above the ground, in calm air, with no
set pieces and no collisions, and is released over 2 s. Figures per leaf (:func:`first_metre`):

* *release*: the leaf starts moving from where it hung (the schedule's release time, the hanging
  position the frame before it);
* the first 1 m of drop: up to the (linearly interpolated) moment its centre is 1 m below where
  it hung; leaves that land before that are left out;
* only leaves whose larger side is 5-10 cm;
* ``descent_mps`` = 1 m over the time from release to that moment; ``horizontal_per_drop`` = the
  horizontal distance from the hanging point there, over 1 m; ``path_per_drop`` = the 3-D length of
  the frame-to-frame polyline from the hanging point to there, over 1 m.
"""

from __future__ import annotations

import copy

import numpy as np

# Howison, Hughes & Iida 2020 (as quoted in the issue): p10, p25, p50, p75, p90.
MEASURED = {"descent_mps": (0.67, 0.69, 0.75, 0.82, 0.90),
            "horizontal_per_drop": (0.10, 0.24, 0.38, 0.69, 0.82),
            "path_per_drop": (1.11, 1.19, 1.28, 1.38, 1.47)}
TITLES = {"descent_mps": "mean descent speed [m/s]", "horizontal_per_drop": "horizontal displacement / drop",
          "path_per_drop": "3-D path length / drop"}
DROP_M = 1.0
SIZE_RANGE_M = (0.05, 0.10)
STILL_FPS = 60            # tracking rate of the experiment's frames (the path polyline's sampling)
STILL_SECONDS = 6.0       # release over 2 s, then at least 4 s to fall the first metre


def still_air_raw(raw: dict, leaves: int) -> dict:
    """The shot's raw mapping turned into the still-air experiment (see the module docstring)."""
    r = copy.deepcopy(raw)
    r["leaves"] = {**r.get("leaves", {}), "count": int(leaves)}
    r["emitters"] = [{"name": "still_air", "center": [0.0, 3.5, 0.0], "radii": [2.0, 0.5, 2.0], "trunk": False,
                      "release": {"start_s": 0.0, "end_s": 2.0, "prerelease_sway_m": 0.0}}]
    r["wind"] = {"strength": 0.0, "base_speed_mps": 0.0, "gust": {"amplitude": 0.0}}
    r["ground"] = {"height": 0.0}
    r["set"] = []
    r["collision"] = {"enabled": False}
    r["simulation"] = {k: v for k, v in r.get("simulation", {}).items() if k != "preroll_s"}
    fr = r.get("frames", {})
    r["frames"] = {**fr, "fps": STILL_FPS, "end": int(fr.get("start", 1)) + int(STILL_SECONDS * STILL_FPS)}
    return r


def first_metre(a: dict, size: np.ndarray, drop: float = DROP_M) -> dict:
    """Per-leaf figures of the first ``drop`` metres (arrays over the kept leaves), and how many
    leaves were measured, too small/large, or landed first.

    Args:
        a: :func:`leafpipe.bench.motion.simulate_arrays` of the experiment (frames (F, N, 3) by leaf id).
        size: (N, 2) leaf sizes (width, length) [m], by leaf id.
    """
    pos = a["positions"].astype(np.float64)
    t = a["t"]
    rel = a["release_time"]
    landed = a["landed"]
    big = size.max(1)
    in_size = (big >= SIZE_RANGE_M[0]) & (big <= SIZE_RANGE_M[1])
    f0 = np.searchsorted(t, rel, side="right")               # first frame after the release
    out = {k: [] for k in MEASURED}
    n_landed = n_short = 0
    for j in np.nonzero(in_size & (f0 >= 1) & (f0 < t.size))[0]:
        p = pos[f0[j] - 1:, j]                                 # the hanging position, then the fall
        below = (p[0, 1] - p[:, 1]) >= drop
        if not below.any():                                    # landed higher, or still falling
            n_landed += int(landed[-1, j])
            n_short += int(not landed[-1, j])
            continue
        reached = int(np.argmax(below))
        if landed[f0[j] - 1 + reached - 1, j]:                 # on the ground before the metre
            n_landed += 1
            continue
        k = reached
        d0, d1 = p[0, 1] - p[k - 1, 1], p[0, 1] - p[k, 1]
        w = (drop - d0) / (d1 - d0)
        end = p[k - 1] + w * (p[k] - p[k - 1])
        t_end = t[f0[j] - 1 + k - 1] + w * (t[f0[j] - 1 + k] - t[f0[j] - 1 + k - 1])
        path = np.concatenate([p[:k], end[None]])
        out["descent_mps"].append(drop / (t_end - rel[j]))
        out["horizontal_per_drop"].append(np.hypot(*(end - p[0])[[0, 2]]) / drop)
        out["path_per_drop"].append(np.linalg.norm(np.diff(path, axis=0), axis=1).sum() / drop)
    res = {k: np.asarray(v) for k, v in out.items()}
    res["counts"] = {"measured": len(res["descent_mps"]), "outside_size": int((~in_size).sum()),
                     "landed_first": n_landed, "not_reached": n_short}
    return res


def summarise(fig: dict) -> dict:
    """Per figure: p10..p90 of the leaves, the measured ones, the share outside the measured
    p10-p90, and whether the issue's conditions hold (median within the measured p25-p75, at most
    25 % outside p10-p90)."""
    out = {}
    for k, ref in MEASURED.items():
        x = fig[k]
        if x.size == 0:
            out[k] = {"leaves": 0}
            continue
        q = np.percentile(x, [10, 25, 50, 75, 90])
        outside = float(((x < ref[0]) | (x > ref[4])).mean())
        out[k] = {"p10_p25_p50_p75_p90": [round(float(v), 3) for v in q], "measured": list(ref),
                  "outside_measured_p10_p90": round(outside, 3),
                  "holds": bool(ref[1] <= q[2] <= ref[3] and outside <= 0.25)}
    out["counts"] = fig["counts"]
    return out


def plot(fig: dict, path, name: str) -> str:
    """Histograms of the three figures with the measured p10-p90 (light) and p25-p75 (dark) bands
    and median (line). Needs matplotlib (the ``plot`` extra)."""
    from pathlib import Path

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f, axs = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, (k, ref) in zip(axs, MEASURED.items(), strict=True):
        x = fig[k]
        lo, hi = min(ref[0], *(x if x.size else [ref[0]])), max(ref[4], *(x if x.size else [ref[4]]))
        ax.axvspan(ref[0], ref[4], color="#9ecae1", alpha=0.5, label="measured p10-p90")
        ax.axvspan(ref[1], ref[3], color="#3182bd", alpha=0.4, label="measured p25-p75")
        ax.axvline(ref[2], color="#08306b", lw=2, label="measured median")
        ax.hist(x, bins=np.linspace(lo, hi, 40), color="#e6550d", alpha=0.75, label="leafpipe")
        if x.size:
            ax.axvline(float(np.median(x)), color="#a63603", ls="--", lw=2, label="leafpipe median")
        ax.set(xlabel=TITLES[k], ylabel="leaves")
        ax.legend(fontsize=7)
    f.suptitle(f"{name}: still air, leaves 5-10 cm, first 1 m of drop ({fig['counts']['measured']} leaves) "
               "vs Howison, Hughes & Iida 2020")
    f.tight_layout()
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    png = out / f"{name}_still_air.png"
    f.savefig(png, dpi=90)
    plt.close(f)
    return str(png)


def run_still_air(shot, base_dir, plot_dir=None) -> dict:
    """The report of ``leafpipe bench motion --still-air`` (``shot``: the experiment, from
    :func:`still_air_raw`)."""
    from leafpipe.bench.motion import simulate_arrays

    a = simulate_arrays(shot, base_dir, STILL_SECONDS)
    fig = first_metre(a, a["size"].astype(np.float64))
    rep = {"shot": shot.name, "mode": "still_air", "leaves": int(a["positions"].shape[1]), **summarise(fig)}
    if plot_dir is not None:
        rep["plots"] = [plot(fig, plot_dir, shot.name)]
    return rep
