"""``leafpipe bench motion``: how the leaves move on screen, from the simulation's output arrays.

The shot is simulated twice over the same leaves, frame by frame for ``seconds`` from its first
frame at its frame rate: as given and calm (``wind.strength=0``, ``wind.base_speed_mps=0``, gust
amplitude 0, wind keyframes dropped). Every figure is computed from what ``leafpipe simulate``
writes (positions, orientations, velocities, landed per frame), as a user would; the simulation is
asked only for each leaf's release time and stage schedule (:meth:`leafpipe.sim.LeafSim.schedule`),
to group frames by primitive. Definitions (dt = one frame; a frame is *in the air* once the leaf is
released and until it has landed):

* ``freq``: 2 s windows (hop 1 s) wholly in the air; horizontal velocity by central differences of
  the positions, mean removed, Hann window; the dominant frequency is the peak of the summed x/z
  power spectrum (DC left out). ``share_above_3hz`` is the share of windows peaking above 3 Hz.
* ``accel``: |a| from the second difference of positions over three in-air frames; percentiles and
  the share above 1.5 g. ``max_frame_speed_jump`` = max |Δv| between consecutive one-frame
  velocities (= |a| dt). ``switch``: that jump across each stage switch.
* ``release``: speed (|velocity| output) in the first frame after a leaf's release.
* ``orientation``: rate 2 acos|q_f · q_f+1| / dt between in-air frames (``frozen_share``: below
  0.1 rad/s); tilt = angle of the leaf normal (local +y) from vertical (``edge_share``: above 60°).
* ``wind``: ``upwind_share``, in-air frames whose along-wind offset from the calm run is below
  -1 mm; ``spread_ratio``, median over frames (with at least 5 % of the leaves in the air in both
  runs) of the along-wind standard deviation of the airborne leaves, windy / calm.
* ``descent``: per-leaf mean descent speed, from release height to landing height over the time.
* ``stages``: share of leaves that land before their fifth stage starts.
* ``contact`` (shots with colliders): ``frame_share``, the share of the released, not landed
  frames in which a collider corrected the leaf (its push moved other than by its rate's decay
  since the previous frame: :func:`corrected`), the ``accel`` figures of those frames
  (``at_contact``) and of every in-air frame, contacts and their neighbours included
  (``with_contacts``, with the count of frames whose speed changed by more than 1 m/s). With colliders, *in the air* means free flight: frames at a
  push and their neighbours are left out of every other figure (they follow the contact rule,
  docs/motion-model.md, not the motion model).
"""

from __future__ import annotations


import numpy as np

G = 9.81
FROZEN_RAD_S = 0.1
EDGE_DEG = 60.0
UPWIND_M = 1e-3
CALM = ("wind.strength=0", "wind.base_speed_mps=0", "wind.gust.amplitude=0")


def simulate_arrays(shot, base_dir, seconds: float) -> dict:
    """Positions/orientations/velocities (F, N, k) and landed (F, N) by leaf id, frame times, the
    leaves' sizes (N, 2) and schedule, for ``seconds`` of the shot from its first frame."""
    from leafpipe.sim import LeafSim

    sim = LeafSim(shot, base_dir=base_dir)
    n_f = max(3, int(round(seconds * float(sim.fps))))
    frames = [shot.frames.start + i for i in range(n_f)]
    keys = ("positions", "orientations", "velocities", "landed")
    out = {k: [] for k in keys}
    pushes, rates = [], []
    for fr in frames:
        host = sim.to_numpy(sim.state_at(fr))
        for k in keys:
            out[k].append(host[k])
        cs = sim.contact_numpy()
        if cs is not None:
            pushes.append(cs["push"])
            rates.append(cs["push_rate"])
    arr = {k: np.stack(v) for k, v in out.items()}
    arr["t"] = np.array([sim.time_of(fr) for fr in frames])
    arr["size"] = sim.static_numpy(order="id")["size"]
    if pushes:
        arr["pushed"] = corrected(np.stack(pushes), np.stack(rates), np.diff(arr["t"]), sim.params.response_time)
    arr.update(sim.schedule())
    arr["wind_dir"] = np.array(sim.params.wind_dir)
    return arr


def corrected(push, rate, dt, tau: float, tol_m: float = 1e-6):
    """(F, N) bool: frames in which a collider corrected the leaf, i.e. its push (F, N, 3) moved
    other than by its rate's decay since the previous frame (push += rate tau (1 - e^(-dt/tau)),
    :func:`leafpipe.sim.collide.decay`) by more than ``tol_m``."""
    g = (tau * -np.expm1(-dt / tau))[:, None, None]
    moved = np.linalg.norm(push[1:] - (push[:-1] + rate[:-1] * g), axis=2) > tol_m
    return np.concatenate([np.zeros((1, push.shape[1]), bool), moved])


def contact_frames(pushed):
    """Frames a collider pushed the leaf at, and their neighbours (F, N) bool."""
    near = pushed.copy()
    near[1:] |= pushed[:-1]
    near[:-1] |= pushed[1:]
    return near


def _masks(a: dict):
    t = a["t"][:, None]
    released = t > a["release_time"][None, :]
    air = released & ~a["landed"]
    if "pushed" in a:                  # free flight: a contact's frames follow the contact rule
        air = air & ~contact_frames(a["pushed"])
    stage = (t[:, :, None] >= a["stage_start"][None, :, :]).sum(2) - 1
    label = np.take_along_axis(np.broadcast_to(a["labels"][None], stage.shape + (5,)),
                               np.clip(stage, 0, 4)[..., None], 2)[..., 0]
    return released, air, stage, label


def _pct(x, qs=(50, 90, 99)) -> dict:
    if x.size == 0:
        return {f"p{q}": None for q in qs}
    return {f"p{q}": round(float(np.percentile(x, q)), 4) for q in qs}


def _r(x, nd=4):
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def window_frequencies(pos, air, label, fps: float, span_s: float = 2.0):
    """(dominant frequency Hz, primitive label) of every 2 s in-air window of every leaf."""
    w = int(round(span_s * fps))
    hop = max(1, w // 2)
    n_f = pos.shape[0]
    v = np.full_like(pos, np.nan)
    v[1:-1] = (pos[2:] - pos[:-2]) * (0.5 * fps)
    ok = air.copy()
    ok[0] = ok[-1] = False
    ok[1:-1] &= air[:-2] & air[2:]
    freqs, labels = [], []
    han = np.hanning(w)[:, None]
    f_axis = np.fft.rfftfreq(w, 1.0 / fps)
    for s in range(1, n_f - w, hop):
        sel = ok[s:s + w].all(0)
        if not sel.any():
            continue
        seg = v[s:s + w][:, sel][:, :, [0, 2]]
        seg = seg - seg.mean(0, keepdims=True)
        spec = np.abs(np.fft.rfft(seg * han[:, :, None], axis=0)) ** 2
        power = spec.sum(2)
        power[0] = 0.0
        freqs.append(f_axis[np.argmax(power, axis=0)])
        labels.append(label[s + w // 2][sel])
    if not freqs:
        return np.zeros(0), np.zeros(0, int)
    return np.concatenate(freqs), np.concatenate(labels)


def frame_kinematics(a: dict, air, fps: float) -> dict:
    """Per-frame |a|, one-frame speed jumps, orientation rate and tilt, with their in-air masks."""
    pos, q = a["positions"].astype(np.float64), a["orientations"].astype(np.float64)
    acc = np.full(air.shape, np.nan)
    acc[1:-1] = np.linalg.norm(pos[2:] - 2 * pos[1:-1] + pos[:-2], axis=2) * fps * fps
    a_ok = np.zeros_like(air)
    a_ok[1:-1] = air[:-2] & air[1:-1] & air[2:]
    dot = np.abs((q[1:] * q[:-1]).sum(2)).clip(0, 1)
    rate = np.full(air.shape, np.nan)
    rate[:-1] = 2 * np.arccos(dot) * fps
    r_ok = np.zeros_like(air)
    r_ok[:-1] = air[:-1] & air[1:]
    ny = 1 - 2 * (q[..., 0] ** 2 + q[..., 2] ** 2)
    tilt = np.degrees(np.arccos(np.abs(ny).clip(0, 1)))
    return {"acc": acc, "a_ok": a_ok, "rate": rate, "r_ok": r_ok, "tilt": tilt}


def _group(label, mask, per):
    """{'all': per(mask), 'SD': per(mask & label == 0), ...}."""
    from leafpipe.motion.dataset import PRIMITIVES

    out = {"all": per(mask)}
    for i, name in enumerate(PRIMITIVES):
        out[name] = per(mask & (label == i))
    return out


def switch_and_release(a: dict, released, air, fps: float) -> dict:
    """One-frame speed jumps across stage switches, and the speed in the first airborne frame."""
    pos = a["positions"].astype(np.float64)
    t = a["t"]
    vf = (pos[1:] - pos[:-1]) * fps                     # velocity between frames f and f + 1
    jump = np.linalg.norm(vf[1:] - vf[:-1], axis=2)     # at frame f = 1..F-2
    ok = air[:-2] & air[1:-1] & air[2:]
    jumps = []
    for s in range(1, 5):
        ts = a["stage_start"][:, s]
        f = np.searchsorted(t, ts)                      # first frame at or after the switch
        for lag in (0, 1):
            g = f - 1 + lag                             # jump centred on frames f-1, f
            sel = (g >= 0) & (g < jump.shape[0]) & np.isfinite(ts)
            idx = np.nonzero(sel)[0]
            sel_ok = ok[g[idx], idx]
            jumps.append(jump[g[idx][sel_ok], idx[sel_ok]])
    jumps = np.concatenate(jumps) if jumps else np.zeros(0)
    first = np.argmax(released, axis=0)
    has = released.any(0) & (first > 0)
    cols = np.nonzero(has)[0]
    sp = np.linalg.norm(a["velocities"][first[cols], cols].astype(np.float64), axis=1)
    return {"switch_speed_jump": {**_pct(jumps), "max": _r(jumps.max() if jumps.size else np.nan)},
            "release_speed": {**_pct(sp), "max": _r(sp.max() if sp.size else np.nan)}}


def wind_figures(a: dict, c: dict, air) -> dict:
    """Upwind share and along-wind spread ratio of the windy run ``a`` against the calm run ``c``."""
    d = a["wind_dir"]
    xa = a["positions"][..., 0] * d[0] + a["positions"][..., 2] * d[1]
    xc = c["positions"][..., 0] * d[0] + c["positions"][..., 2] * d[1]
    both = air & ~c["landed"]
    off = (xa - xc)[both]
    ratios = []
    n = air.shape[1]
    for f in range(air.shape[0]):
        sel = both[f]
        if sel.sum() >= max(10, 0.05 * n):
            sc = xc[f, sel].std()
            if sc > 0:
                ratios.append(xa[f, sel].std() / sc)
    return {"upwind_share": _r(float((off < -UPWIND_M).mean()) if off.size else np.nan),
            "downwind_offset_m": _pct(off),
            "spread_ratio": _r(float(np.median(ratios)) if ratios else np.nan)}


def descent(a: dict, released) -> dict:
    """Per-leaf mean descent speed (release height to landing height) and stage coverage."""
    pos = a["positions"]
    landed = a["landed"]
    done = landed[-1] & released.any(0)
    cols = np.nonzero(done)[0]
    f0 = np.argmax(released, 0)[cols]
    f1 = np.argmax(landed, 0)[cols]
    t = a["t"]
    dt_fall = t[f1] - t[np.maximum(f0 - 1, 0)]
    y0 = pos[np.maximum(f0 - 1, 0), cols, 1]
    y1 = pos[f1, cols, 1]
    speed = (y0 - y1) / np.where(dt_fall > 0, dt_fall, np.nan)
    t_land = t[f1]
    before5 = t_land < a["stage_start"][cols, 4]
    return {"speed": speed, "fall_s": dt_fall,
            "summary": {"mean_mps": _r(np.nanmean(speed)) if cols.size else None, **_pct(speed[np.isfinite(speed)]),
                        "fall_s": _pct(dt_fall), "landed_leaves": int(cols.size),
                        "landed_before_stage5": _r(float(before5.mean()) if cols.size else np.nan)}}


def figures(a: dict, c: dict, fps: float) -> dict:
    """All figures of the windy run ``a`` against the calm run ``c`` (same leaves)."""
    released, air, _, label = _masks(a)
    fr, fl = window_frequencies(a["positions"].astype(np.float64), air, label, fps)
    k = frame_kinematics(a, air, fps)

    def freq(m_lab):
        def per(_):
            x = fr if m_lab is None else fr[fl == m_lab]
            return {"windows": int(x.size), "median_hz": _r(np.median(x)) if x.size else None,
                    "share_above_3hz": _r(float((x > 3.0).mean())) if x.size else None}
        return per

    from leafpipe.motion.dataset import PRIMITIVES

    out = {"frequency": {"all": freq(None)(None), **{n: freq(i)(None) for i, n in enumerate(PRIMITIVES)}}}
    out["accel"] = _group(label, k["a_ok"], lambda m: {**_pct(k["acc"][m]), "share_above_1.5g": _r(
        float((k["acc"][m] > 1.5 * G).mean())) if m.any() else None,
        "max_frame_speed_jump": _r(float(k["acc"][m].max() / fps)) if m.any() else None})
    not_pt = k["r_ok"] & (label != 1)
    out["orientation_excl_PT"] = {"edge_share": _r(float((k["tilt"][not_pt] > EDGE_DEG).mean())) if not_pt.any() else None}
    out["orientation"] = _group(label, k["r_ok"], lambda m: {
        "rate_median_rad_s": _r(np.median(k["rate"][m])) if m.any() else None,
        "frozen_share": _r(float((k["rate"][m] < FROZEN_RAD_S).mean())) if m.any() else None,
        "tilt_median_deg": _r(np.median(k["tilt"][m]), 2) if m.any() else None,
        "edge_share": _r(float((k["tilt"][m] > EDGE_DEG).mean())) if m.any() else None})
    out.update(switch_and_release(a, released, air, fps))
    if "pushed" in a:
        out["contact"] = contact_figures(a, fps)
    out["wind"] = wind_figures(a, c, air)
    des = descent(a, released)
    out["descent"] = des["summary"]
    out["_plot"] = {"freqs": fr, "descent": des["speed"], "label": label, "air": air}
    return out


def contact_figures(a: dict, fps: float) -> dict:
    """Share of the released, not landed frames a collider pushed the leaf in, and the acceleration
    figures (as ``accel``) of those frames."""
    t = a["t"][:, None]
    flying = (t > a["release_time"][None, :]) & ~a["landed"]
    k = frame_kinematics(a, flying, fps)
    at = k["a_ok"] & a["pushed"]
    acc = k["acc"][at]
    every = k["acc"][k["a_ok"]]
    return {"frame_share": _r(float(a["pushed"][flying].mean())) if flying.any() else None,
            "at_contact": _accel_summary(acc, fps),
            "with_contacts": {**_accel_summary(every, fps),
                              "frames_above_1mps_jump": int((every > fps).sum())}}


def _accel_summary(acc, fps: float) -> dict:
    return {**_pct(acc), "share_above_1.5g": _r(float((acc > 1.5 * G).mean())) if acc.size else None,
            "max_frame_speed_jump": _r(float(acc.max() / fps)) if acc.size else None}


def headline(fig: dict) -> dict:
    """The issue's figures in one flat dict (targets in the comments of the issue)."""
    return {"share_windows_above_3hz": fig["frequency"]["all"]["share_above_3hz"],
            "accel_p99_mps2": fig["accel"]["all"]["p99"],
            "max_frame_speed_jump_mps": fig["accel"]["all"]["max_frame_speed_jump"],
            "release_speed_median_mps": fig["release_speed"]["p50"],
            "switch_speed_jump_max_mps": fig["switch_speed_jump"]["max"],
            "frozen_share": fig["orientation"]["all"]["frozen_share"],
            "edge_on_share": fig["orientation"]["all"]["edge_share"],
            "edge_on_share_excl_PT": fig["orientation_excl_PT"]["edge_share"],
            "upwind_share": fig["wind"]["upwind_share"],
            "spread_ratio": fig["wind"]["spread_ratio"],
            "descent_mean_mps": fig["descent"]["mean_mps"],
            "landed_before_stage5": fig["descent"]["landed_before_stage5"]}


def plot(a: dict, fig: dict, out_dir, name: str) -> list[str]:
    """PNGs: side view of trajectories coloured by primitive; histograms of descent speed and of
    the dominant frequency. Needs matplotlib (the ``plot`` extra)."""
    from pathlib import Path

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from leafpipe.motion.dataset import PRIMITIVES

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p = fig["_plot"]
    d = a["wind_dir"]
    pos = a["positions"]
    xa = pos[..., 0] * d[0] + pos[..., 2] * d[1]
    colours = ["#7f7f7f", "#d62728", "#9467bd", "#1f77b4", "#ff7f0e", "#2ca02c"]
    f, axs = plt.subplots(1, 3, figsize=(15, 4.6))
    ax = axs[0]
    n = pos.shape[1]
    for j in np.linspace(0, n - 1, min(n, 40)).astype(int):
        m = p["air"][:, j]
        for lab in range(6):
            sel = m & (p["label"][:, j] == lab)
            if sel.any():
                xs, ys = np.where(sel, xa[:, j], np.nan), np.where(sel, pos[:, j, 1], np.nan)
                ax.plot(xs, ys, ".", ms=1.5, color=colours[lab])
    for lab, nm in enumerate(PRIMITIVES):
        ax.plot([], [], "o", color=colours[lab], label=nm)
    ax.set(xlabel="along wind [m]", ylabel="height [m]", title=f"{name}: side view, 40 leaves")
    ax.legend(fontsize=7, ncol=3)
    axs[1].hist(p["descent"][np.isfinite(p["descent"])], bins=40, color="#1f77b4")
    axs[1].set(xlabel="mean descent speed [m/s]", ylabel="leaves", title="descent speed per leaf")
    axs[2].hist(p["freqs"], bins=np.arange(0, 12.5, 0.5), color="#ff7f0e")
    axs[2].axvline(3.0, color="k", ls="--", lw=1)
    axs[2].set(xlabel="dominant horizontal frequency [Hz]", ylabel="2 s windows", title="dominant frequency")
    f.tight_layout()
    path = out / f"{name}_motion.png"
    f.savefig(path, dpi=90)
    plt.close(f)
    return [str(path)]


def run_motion(windy, calm, base_dir, seconds: float, plot_dir=None) -> dict:
    """The report of ``leafpipe bench motion``: figures per primitive and overall, and the headline."""
    fps = float(windy.frames.rate)
    a = simulate_arrays(windy, base_dir, seconds)
    c = simulate_arrays(calm, base_dir, seconds)
    fig = figures(a, c, fps)
    rep = {"shot": windy.name, "leaves": int(a["positions"].shape[1]), "frames": int(a["t"].size),
           "fps": round(fps, 4), "headline": headline(fig)}
    rep.update({k: v for k, v in fig.items() if k != "_plot"})
    if plot_dir is not None:
        rep["plots"] = plot(a, fig, plot_dir, windy.name)
    return rep
