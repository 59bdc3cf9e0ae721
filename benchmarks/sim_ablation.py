"""What limits the in-air frame kernel: the same kernel with one part of its work taken out.

Usage: python benchmarks/sim_ablation.py [SHOT] [--leaves N] [--rounds R] [--frames F]

Each variant runs in a process of its own (its kernels are traced and compiled there), in
alternating rounds, on the shot as ``bench sim`` runs it (every leaf falls,
:func:`leafpipe.bench.every_leaf_falls`), timed over F consecutive frames just after the last release
(every leaf in the air, as ``bench sim``'s ``in_air`` regime). A variant replaces one function
of the model with a stand-in of the same shape before the kernels are traced, so its output is
wrong on purpose: these runs say where the time goes, nothing else. Prints one JSON line per
variant and round (median and minimum ms per frame) and, at the end, each variant's median over
the rounds as a ratio to ``base`` measured in the same rounds.

Variants: ``base`` (nothing removed); compute: ``nobody`` (the TH/PS heading and bank rotation),
``nooffset`` (the switch blend's rotation), ``nowind`` (Eq. (6): a constant wind), ``nocompute``
(all three); memory: ``stage0`` (every leaf reads its stage row from plane 0: one dense stream
instead of five sparse planes), ``tabnear`` (every leaf reads the motion table of one record:
61 kB, cache resident, instead of 3 MB), ``tabconst`` (one table entry), ``nomemory`` (stage0 and
tabconst).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time

VARIANTS = ("base", "nobody", "nooffset", "nowind", "nocompute", "stage0", "tabnear", "tabconst", "nomemory")
PARTS = {"nocompute": ("nobody", "nooffset", "nowind"), "nomemory": ("stage0", "tabconst")}


def _patch(part: str) -> None:
    """Replace one part of the model (before any kernel is traced)."""
    from leafpipe import backend
    from leafpipe.sim import layout, pose, wind

    def zero_rotation(ch, sh, fs, v, acc, theta, u, omega_h, x_b, p):
        m = backend.current().module
        z = 0.0 * theta
        return m.Array4f(z, z, z, 1.0 + z), (z, z, z)

    def no_turn(wx, wy, wz, angle_per_rate):
        m = backend.current().module
        z = 0.0 * wx
        return m.Array4f(z, z, z, 1.0 + z)

    te, sr = layout.table_eval, layout.PackedLeaf.stage_row
    if part == "nobody":
        pose.body_rotation = zero_rotation
    elif part == "nooffset":
        pose.offset_rotation = no_turn
    elif part == "nowind":
        wind.wind_speed = lambda p, t, xs: 0.5 + 0.0 * xs
    elif part == "stage0":
        layout.PackedLeaf.stage_row = lambda self, s: sr(self, s * 0)
    elif part == "tabnear":
        pose.table_eval = lambda table, base, u, p, accel=False: te(table, base * 0, u, p, accel)
    elif part == "tabconst":
        pose.table_eval = lambda table, base, u, p, accel=False: te(table, base * 0, u * 0.0 + 0.5, p, accel)
    else:
        raise SystemExit(f"sim_ablation: unknown variant {part!r}")


def run_variant(variant: str, shot_path: str, leaves: int, frames: int) -> dict:
    """Time one variant in this process (the ``--child`` side)."""
    import drjit as dr
    import numpy as np

    from leafpipe.backend import init_backend
    from leafpipe.bench import every_leaf_falls
    from leafpipe.config import load_shot

    loaded = load_shot(shot_path, [], "simulate")
    loaded = load_shot(shot_path, every_leaf_falls(loaded.shot) + [f"leaves.count={leaves}"], "simulate")
    init_backend("llvm")
    for part in PARTS.get(variant, (variant,) if variant != "base" else ()):
        _patch(part)
    from leafpipe.sim import LeafSim

    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir)
    shot = loaded.shot
    last = float(np.asarray(sim.cons.release_time).max())
    f_air = shot.frames.start + int(math.ceil(last * float(shot.frames.rate))) + 1
    sim.state_at(f_air)
    dr.sync_thread()
    times = []
    for f in range(f_air + 1, f_air + 1 + frames):
        t0 = time.perf_counter()
        sim.state_at(f)
        dr.sync_thread()
        times.append(time.perf_counter() - t0)
    return {"variant": variant, "leaves": sim.n, "frames": [f_air + 1, f_air + frames],
            "ms_median": round(statistics.median(times) * 1e3, 2), "ms_min": round(min(times) * 1e3, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("shot", nargs="?", default="scenes/default.yaml")
    ap.add_argument("--leaves", type=int, default=1_000_000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(run_variant(a.child, a.shot, a.leaves, a.frames)))
        return 0
    variants = a.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not os.path.isfile(a.shot):
        why = (f"--variants: unknown {', '.join(unknown)} (known: {', '.join(VARIANTS)})" if unknown
               else f"{a.shot}: no such shot file")
        print(f"sim_ablation: {why}", file=sys.stderr)
        return 2
    variants = variants if "base" in variants else ["base"] + variants
    rows: dict[str, list[float]] = {v: [] for v in variants}
    for r in range(a.rounds):
        for v in variants:
            cmd = [sys.executable, os.path.abspath(__file__), a.shot, "--leaves", str(a.leaves), "--frames",
                   str(a.frames), "--child", v]
            res = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
            res["round"] = r + 1
            print(json.dumps(res), flush=True)
            rows[v].append(res["ms_median"])
    base = statistics.median(rows["base"])
    summary = {v: {"ms": round(statistics.median(x), 2), "ratio_to_base": round(statistics.median(x) / base, 3)}
               for v, x in rows.items()}
    print(json.dumps({"summary": summary}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
