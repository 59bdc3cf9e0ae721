"""Leaves that stand still all shot, in a Mitsuba scene of their own.

Leaves that stand still all shot (landed and settled before its first frame: a pre-roll's carpet)
can go in a second Mitsuba scene, :class:`HeldLeaves`, whose BVH is built once per job; the leaf
mesh then holds only the others (``SceneInfo.leaf_order``) and the integrator traces both scenes.
It is used where the rebuilds it saves outweigh tracing a second scene
(:func:`leafpipe.render.tracing.bvh_costs.held_pays`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from leafpipe.render.tracing.leafmesh import gather_quads, quad_coordinates
from leafpipe.render.tracing.leaves import LEAF_KEY, leaf_texcoords, quad_mesh


@dataclass
class HeldLeaves:
    """Leaves that stand still for the whole shot (landed and settled before its first frame), as a
    leaf mesh in a Mitsuba scene of their own whose BVH is built once (:func:`set_held_positions`):
    Mitsuba 3.9.1 rebuilds every geometry of a scene when one shape changes, so leaves that do not
    move are rebuilt with the others in one scene. The integrator traces both scenes and keeps the
    nearer hit (:mod:`.integrator`)."""

    scene: object
    params: object
    mesh: object                          # a plain mesh (key LEAF_KEY)
    order: np.ndarray                     # (H,) the leaves of its quads (simulation order)


def held_leaves(order: np.ndarray, species, tint, sim_static, bsdf) -> HeldLeaves:
    """The :class:`HeldLeaves` scene of the leaves ``order``: the main mesh's material, a plain mesh
    (its BVH is built once, so a shape group's faster rebuild buys nothing and it traces faster).
    The held leaves are a function of the shot, so a leaf is in the same scene in every chunk."""
    import mitsuba as mi

    mesh = quad_mesh(order, tint, leaf_texcoords(sim_static, species, order), bsdf)
    scene = mi.load_dict({"type": "scene", LEAF_KEY: mesh})
    return HeldLeaves(scene=scene, params=mi.traverse(scene), mesh=mesh, order=order)


def set_held_positions(h: HeldLeaves | None, vertex_positions) -> None:
    """Put the held leaves ``h`` (``SceneInfo.held``; None: nothing to do) at their quads of
    ``vertex_positions`` (12N, simulation order; any time of the shot: they do not move) and build
    their BVH, once."""
    if h is None:
        return
    h.params[f"{LEAF_KEY}.vertex_positions"] = gather_quads(vertex_positions, quad_coordinates(h.order))
    h.params.update()
