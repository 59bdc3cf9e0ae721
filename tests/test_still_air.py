"""Still-air falls against measured falls (``leafpipe bench motion --still-air``).

The reference numbers are typed here from Howison, Hughes & Iida, Nature Machine Intelligence 2020
(440 stereo-tracked falls of leaf-sized 80 g/m^2 paper plates, about 1 m in still air), p10 / p25 /
p50 / p75 / p90 over the first 1 m of drop, not read from leafpipe's code.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import SCENES

MEASURED_DESCENT = (0.67, 0.69, 0.75, 0.82, 0.90)          # m/s
MEASURED_HORIZONTAL = (0.10, 0.24, 0.38, 0.69, 0.82)       # horizontal displacement / drop
MEASURED_PATH = (1.11, 1.19, 1.28, 1.38, 1.47)             # 3-D path length / drop


def _still_air(shot: str, leaves: int, extra=()):
    from leafpipe.bench.motion import simulate_arrays
    from leafpipe.bench.still_air import STILL_SECONDS, first_metre, still_air_raw
    from leafpipe.config.loader import load_shot, validate_dict

    loaded = load_shot(SCENES / shot, list(extra), workload="simulate")
    exp = validate_dict(still_air_raw(loaded.raw, leaves), file=str(loaded.path))
    a = simulate_arrays(exp, loaded.path.parent, STILL_SECONDS)
    return first_metre(a, a["size"].astype(np.float64)), a


@pytest.fixture(scope="module")
def default_still(backend_name):
    return _still_air("default.yaml", 800)


@pytest.mark.parametrize("key, ref", [("descent_mps", MEASURED_DESCENT),
                                      ("horizontal_per_drop", MEASURED_HORIZONTAL),
                                      ("path_per_drop", MEASURED_PATH)])
def test_first_metre_inside_the_measured_spread(default_still, key, ref):
    """Default shot's leaves of 5-10 cm, first 1 m of drop in still air: the median within the
    measured p25-p75 and at most 25 % of the leaves outside the measured p10-p90."""
    fig, _ = default_still
    x = fig[key]
    assert x.size >= 300
    assert ref[1] <= np.median(x) <= ref[3]
    assert ((x < ref[0]) | (x > ref[4])).mean() <= 0.25


def test_first_metre_definitions_on_a_closed_form():
    """A straight glide at 0.75 m/s down and 0.3 m/s sideways, released at 0.5 s: descent 0.75 m/s,
    horizontal 0.4 per metre, path sqrt(1 + 0.4^2); a leaf landing after 0.6 m and a 12 cm leaf are
    left out; a zig-zag's path is its polyline's length; a leaf speeding up from rest at 1.125 m/s^2
    falls 1 m in sqrt(2 / 1.125) s (0.75 m/s: the release is where it hung, not its first frame)."""
    from leafpipe.bench.still_air import first_metre

    t = np.arange(0, 4, 1 / 60)
    rel = np.array([0.5, 0.5, 0.5, 0.25, 0.5])
    tau = np.clip(t[:, None] - rel[None, :], 0, None)
    pos = np.zeros((t.size, 5, 3))
    pos[..., 1] = 3.0 - 0.75 * tau
    pos[..., 0] = 0.3 * tau
    pos[:, 1, 1] = np.maximum(pos[:, 1, 1], 2.4)               # leaf 1: on a roof after 0.6 m
    landed = np.zeros((t.size, 5), bool)
    landed[:, 1] = pos[:, 1, 1] <= 2.4 + 1e-12
    zig = (np.floor(tau[:, 3] * 4) % 2 == 0)                     # leaf 3: +-0.4 m/s every 0.25 s
    pos[:, 3, 0] = np.concatenate([[0], np.cumsum(np.where(zig, 0.4, -0.4)[1:] * np.diff(t))])
    pos[:, 3, 0] -= pos[0, 3, 0]
    pos[:, 4, 0], pos[:, 4, 1] = 0.0, 3.0 - 0.5 * 1.125 * tau[:, 4] ** 2
    size = np.array([[0.06, 0.08], [0.06, 0.08], [0.12, 0.12], [0.05, 0.05], [0.06, 0.06]])
    a = {"positions": pos, "t": t, "release_time": rel, "landed": landed}
    fig = first_metre(a, size)
    assert fig["counts"]["measured"] == 3 and fig["counts"]["landed_first"] == 1
    assert fig["counts"]["outside_size"] == 1
    assert fig["descent_mps"][:2] == pytest.approx([0.75, 0.75], rel=1e-6)
    assert fig["descent_mps"][2] == pytest.approx(0.75, rel=1e-3)          # linear interpolation of a parabola
    assert fig["path_per_drop"][2] == pytest.approx(1.0, rel=1e-6)
    assert fig["horizontal_per_drop"][0] == pytest.approx(0.4, rel=1e-6)
    assert fig["path_per_drop"][0] == pytest.approx(math.sqrt(1 + 0.4 ** 2), rel=1e-6)
    assert fig["path_per_drop"][1] == pytest.approx(math.hypot(0.4, 0.75) / 0.75, rel=2e-2)
    assert fig["horizontal_per_drop"][1] < 0.1


def test_mass_per_area_sets_the_fall_speed(backend_name):
    """The same leaves at 50 and 100 g/m^2: the heavier fall faster by about sqrt(2) (terminal speed
    ~ sqrt(mass per area)); the still-air median descent ratio within 5 % of it."""
    light, _ = _still_air("windy_birch.yaml", 150, ["leaves.species.0.mass_per_area_gsm=50"])
    heavy, _ = _still_air("windy_birch.yaml", 150, ["leaves.species.0.mass_per_area_gsm=100"])
    ratio = np.median(heavy["descent_mps"]) / np.median(light["descent_mps"])
    assert ratio == pytest.approx(math.sqrt(2.0), rel=0.05)


def test_mass_per_area_out_of_range_is_refused():
    """A mass per area of 5 g/m^2 (tissue paper is ~15) is refused, naming the key."""
    from leafpipe.config.loader import load_shot
    from leafpipe.errors import ConfigError

    with pytest.raises(ConfigError, match="mass_per_area_gsm"):
        load_shot(SCENES / "windy_birch.yaml", ["leaves.species.0.mass_per_area_gsm=5"], workload="simulate")
