"""Draw docs/images/conventions.png: the sun's azimuth and elevation and the wind's direction.

Run: ``PYTHONPATH=$PWD .venv/bin/python tools/conventions_diagram.py``. The sun's arrow comes from
:func:`leafpipe.scene.lighting.sun_direction`, the code the render and the USD cache use, so the
drawing shows what the code does.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Arc, FancyArrowPatch  # noqa: E402

from leafpipe.scene.lighting import sun_direction  # noqa: E402

OUT = Path(__file__).resolve().parents[1] / "docs" / "images" / "conventions.png"
AZIMUTH, ELEVATION = 60.0, 30.0


def arrow(ax, start, end, colour, **kw):
    ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=14, color=colour, lw=2, **kw))


def top_view(ax) -> None:
    """Seen from above (+Y towards the viewer): +X to the right, +Z down the page."""
    d = sun_direction(ELEVATION, AZIMUTH)
    sx, sz = d[0] / math.hypot(d[0], d[2]), d[2] / math.hypot(d[0], d[2])
    p = lambda x, z: (x, -z)                                       # world (x, z) -> page
    arrow(ax, p(0, 0), p(1.15, 0), "k")
    arrow(ax, p(0, 0), p(0, 1.15), "k")
    ax.text(*p(1.2, 0.05), "+X", va="center")
    ax.text(*p(0.05, 1.25), "+Z", ha="left")
    arrow(ax, p(0, 0), p(sx, sz), "orange")
    ax.text(*p(1.05 * sx, 1.05 * sz), f"towards the sun\nazimuth {AZIMUTH:.0f} deg", color="darkorange",
            ha="left", va="top", fontsize=8)
    ax.add_patch(Arc(p(0, 0), 0.8, 0.8, theta1=-90, theta2=-90 + AZIMUTH, color="darkorange"))
    arrow(ax, p(0, 0), p(-0.7 * sx, -0.7 * sz), "0.4", linestyle="--")
    ax.text(*p(-0.75 * sx, -0.75 * sz), "shadow", color="0.3", ha="right", fontsize=8)
    arrow(ax, p(-1.55, 1.2), p(-0.85, 1.2), "tab:blue")
    ax.text(*p(-1.55, 1.1), "wind.direction\n[1, 0, 0] blows\ntowards +X", color="tab:blue", fontsize=8,
            va="bottom")
    ax.set_title("top view (Y up, out of the page)", fontsize=9)
    ax.set_xlim(-1.6, 1.6)
    ax.set_ylim(-1.5, 1.2)


def side_view(ax) -> None:
    """In the vertical plane through the sun: elevation above the horizon."""
    e = math.radians(ELEVATION)
    arrow(ax, (0, 0), (1.2, 0), "k")
    arrow(ax, (0, 0), (0, 0.9), "k")
    ax.text(1.0, -0.08, "horizon", fontsize=8)
    ax.text(0.03, 0.92, "+Y", fontsize=8)
    arrow(ax, (0, 0), (math.cos(e), math.sin(e)), "orange")
    ax.add_patch(Arc((0, 0), 0.7, 0.7, theta1=0, theta2=ELEVATION, color="darkorange"))
    ax.text(0.4, 0.08, f"elevation {ELEVATION:.0f} deg", color="darkorange", fontsize=8)
    ax.set_title("side view", fontsize=9)
    ax.set_xlim(-0.2, 1.4)
    ax.set_ylim(-0.2, 1.0)


def main() -> None:
    fig, (a, b) = plt.subplots(1, 2, figsize=(7.5, 3.4), gridspec_kw={"width_ratios": [1.4, 1]})
    top_view(a)
    side_view(b)
    for ax in (a, b):
        ax.set_aspect("equal")
        ax.axis("off")
    fig.suptitle("leafpipe conventions: sun_azimuth_deg from +Z towards +X; wind.direction = where it blows to",
                 fontsize=9)
    fig.tight_layout()
    OUT.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(OUT, dpi=110)
    print(OUT)


if __name__ == "__main__":
    main()
