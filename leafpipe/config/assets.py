"""Pre-flight of the tree assets of ``emitters[].from_mesh``: each file is read (so a missing or
unreadable file, a mesh without cards or an unknown prim fails before any work), and the leaf
count is checked against the cards.

Leaf ids ``0 .. C-1`` sit on the ``C`` cards of the from_mesh emitters (in shot order), the rest
are shared by weight among the ellipsoid emitters. With fewer leaves than cards, a uniform subset
of the cards holds them and the ellipsoids hold none (:func:`leafpipe.sim.inputs.card_subset`);
with no ellipsoid emitter, ``leaves.count`` can be at most ``C``.
"""

from __future__ import annotations

from leafpipe.config.resources import count_location
from leafpipe.errors import ConfigError


def check_emitter_assets(loaded) -> dict:
    """Read the from_mesh assets (:func:`emitter_assets`) and check ``leaves.count`` against their
    cards (module docstring). Returns the assets by emitter index."""
    from leafpipe.scene.setpieces import emitter_assets

    assets = emitter_assets(loaded)
    if not assets:
        return assets
    shot = loaded.shot
    cards = sum(a.card_count for a in assets.values())
    n = shot.leaves.count
    all_cards = len(assets) == len(shot.emitters)
    if all_cards and n > cards:
        file, line = count_location(loaded)
        raise ConfigError("more leaves than cards, and no ellipsoid emitter to hold the rest", file=file,
                          line=line, key="leaves.count", got=n, expected=f"at most {cards}")
    return assets
