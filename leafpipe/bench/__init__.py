"""Benchmarks (never part of the tests): the simulation (:mod:`.sim`), its motion (:mod:`.motion`),
one frame (:mod:`.frame`), time to quality (:mod:`.quality`) and the paper's Table 2
(:mod:`.table2`)."""


def every_leaf_falls(shot) -> list[str]:
    """``-D`` overrides that make every leaf of ``shot`` fall within the shot and start it at the
    simulation start: the experiment the simulation benchmarks measure (every leaf hangs at the
    first frame, falls and lands). Leaves kept on the tree (``release.fraction``) fall too, and a
    pre-roll becomes part of the shot: the release windows and wind keys move later by
    ``preroll_s``. The Eq. (6) gust field is not shifted with them (it reads shot time), so the
    result is the same population in the same wind statistics, not the shot's exact motion."""
    p = float(shot.simulation.preroll_s)
    out = ["simulation.preroll_s=0"]
    for i, e in enumerate(shot.emitters):
        out += [f"emitters.{i}.release.fraction=1", f"emitters.{i}.release.start_s={e.release.start_s + p!r}",
                f"emitters.{i}.release.end_s={e.release.end_s + p!r}"]
    out += [f"wind.keys.{j}.time_s={k.time_s + p!r}" for j, k in enumerate(shot.wind.keys)]
    return out
