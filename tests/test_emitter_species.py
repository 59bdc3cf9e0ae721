"""emitters[].species: a canopy bears only the species it names, drawn by their weights among
themselves; a canopy that names none is unchanged (the same species per leaf as a shot in which no
canopy names any)."""

from __future__ import annotations

import numpy as np
import pytest

from leafpipe.cli import main

SHOT = """version: 1
name: sp
seed: 5
frames: {start: 1, end: 2, fps: 24}
leaves:
  count: 4000
  species:
    - {name: maple, weight: 0.5}
    - {name: oak, weight: 0.3}
    - {name: birch, weight: 0.2}
emitters:
  - {name: a, center: [0, 4, 0], radii: [1, 1, 1]SP_A}
  - {name: b, center: [3, 4, 0], radii: [1, 1, 1]SP_B}
  - {name: c, center: [6, 4, 0], radii: [1, 1, 1]}
"""
MAPLE, OAK, BIRCH = 0, 1, 2      # atlas columns


def species_by_emitter(tmp_path, a="", b=""):
    from leafpipe.config import load_shot
    from leafpipe.sim import LeafSim

    path = tmp_path / f"s{len(a)}{len(b)}.yaml"
    path.write_text(SHOT.replace("SP_A", a).replace("SP_B", b))
    loaded = load_shot(str(path))
    sim = LeafSim(loaded.shot, base_dir=loaded.base_dir, order="id")
    return np.asarray(sim.geo.species), np.asarray(sim.cons.emitter)


@pytest.mark.slow
def test_canopies_bear_their_species(tmp_path, backend_name):
    sp, e = species_by_emitter(tmp_path, ", species: [oak]", ", species: [maple, birch]")
    assert set(sp[e == 0]) == {OAK}
    b = sp[e == 1]
    assert set(b) == {MAPLE, BIRCH}
    n, p = len(b), 0.5 / 0.7                       # maple's share among maple and birch
    assert abs(np.mean(b == MAPLE) - p) < 4 * np.sqrt(p * (1 - p) / n)
    free, e0 = species_by_emitter(tmp_path)
    np.testing.assert_array_equal(e, e0)           # the canopy a leaf hangs in does not change
    np.testing.assert_array_equal(sp[e == 2], free[e0 == 2])


def test_unknown_species_is_refused(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(SHOT.replace("SP_A", ", species: [elm]").replace("SP_B", ""))
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "emitters[0].species[0]" in err and "'elm'" in err, err


def test_species_of_zero_weight_are_refused(tmp_path, capsys):
    path = tmp_path / "zero.yaml"
    path.write_text(SHOT.replace("SP_A", ", species: [oak]").replace("SP_B", "").replace("oak, weight: 0.3", "oak, weight: 0"))
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "emitters[0].species" in err and "weight 0" in err, err
