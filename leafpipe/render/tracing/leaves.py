"""The leaves as Mitsuba objects: their material and the quad meshes that carry it.

Leaf material: ``mask(principledthin)``. The mask's opacity is the atlas silhouette as its own
1-channel ``bitmap`` (bilinear, ``raw``), since ``bitmap`` drops alpha. The base colour is the
product of the leaf's tint, stored as the face attribute ``face_tint`` (read by a ``mesh_attribute``
texture), and the atlas detail map (greyscale vein/mottle multiplier); Mitsuba has no texture
product, so ``_ProductTexture`` (a small Python ``mi.Texture``, traced into the kernel like any
plugin) multiplies the two. ``diff_trans`` makes backlit leaves glow (roughness and diffuse
transmission: :mod:`leafpipe.scene.materials`, shared with the USD cache's looks). A
species with ``textures`` (:mod:`leafpipe.scene.leaftextures`) has its files resampled into its
atlas column: its albedo replaces the detail (the detail map is then RGB), its opacity the
silhouette, and a translucency map makes ``diff_trans`` a bitmap of the same atlas.

A leaf mesh holds quads in the layout of :mod:`.leafmesh`, its positions replaced every
(sub-)frame; :func:`leaf_mesh` makes the main one, :func:`quad_mesh` any mesh of some leaves'
quads (the held leaves' too, :mod:`.held`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from leafpipe.colour import linear_rec709
from leafpipe.render.tracing.leafmesh import default_faces, default_texcoords
from leafpipe.scene.atlas import SPECIES
from leafpipe.scene.leaftextures import textured_atlas_images
from leafpipe.scene.materials import LEAF_DIFF_TRANS, LEAF_ROUGHNESS

LEAF_KEY = "leaves"                  # the leaf mesh's id (its key prefix in the scene's parameters)
ATLAS_SIZE = 256
_registered: set[str] = set()


def register_product() -> None:
    """Register the ``leafpipe_product`` texture (``a * b``) for the current variant, once."""
    import mitsuba as mi

    if mi.variant() in _registered:
        return

    class _ProductTexture(mi.Texture):
        """``a * b`` of two nested textures (Mitsuba ships no texture product)."""

        def __init__(self, props):
            mi.Texture.__init__(self, props)
            self.a = props["a"]
            self.b = props["b"]

        def eval(self, si, active=True):
            return self.a.eval(si, active) * self.b.eval(si, active)

        def eval_1(self, si, active=True):
            return self.a.eval_1(si, active) * self.b.eval_1(si, active)

        def mean(self):
            return self.a.mean() * self.b.mean()

        def traverse(self, cb):
            pass

        def to_string(self):
            return "LeafpipeProduct[]"

    mi.register_texture("leafpipe_product", lambda props: _ProductTexture(props))
    _registered.add(mi.variant())


def leaf_statics(sim_static, n: int, shot) -> tuple[np.ndarray, np.ndarray]:
    """(species index (N,), tint (N, 3) linear Rec.709) from the simulation's per-leaf statics."""
    species = static_value(sim_static, "species")
    if species is None:
        species = np.full(n, SPECIES.index(shot.leaves.species[0].name), np.int32)
    else:
        species = np.asarray(species)
        if species.dtype.kind in "US":
            species = np.array([SPECIES.index(str(s)) for s in species], np.int32)
        species = species.reshape(-1).astype(np.int32)
    tint = static_value(sim_static, "tint")
    if tint is None:
        tint = np.tile(linear_rec709(shot.leaves.species[0].colours[0]), (n, 1))
    tint = np.asarray(tint, np.float32).reshape(-1, 3)
    if species.shape[0] != n or tint.shape[0] != n:
        raise ValueError(f"sim statics hold {species.shape[0]} species and {tint.shape[0]} tints "
                         f"for {n} leaves")
    return species, tint


@dataclass
class LeafMesh:
    """The leaf mesh and what the integrator's AOVs read of it (all None without leaves)."""

    mesh: object = None
    opacity: object = None                 # the atlas opacity texture (the mask's)
    detail: object = None                  # the atlas detail texture
    faces: np.ndarray | None = None        # (2N, 3) int64 host copy of the faces


def leaf_mesh(n: int, species: np.ndarray, tint: np.ndarray, sim_static, textures=None,
              order: np.ndarray | None = None) -> LeafMesh:
    """The merged leaf mesh of the ``n`` leaves, or of the subset ``order`` (default quad layout), with
    faces and texcoords from ``sim_static`` or the default layout, degenerate placeholder positions
    and ``face_tint``, and its material (module docstring); ``textures`` (species ->
    :class:`leafpipe.scene.leaftextures.SpeciesTextures`) fill their species' atlas columns."""
    import mitsuba as mi

    register_product()
    images = textured_atlas_images(textures or {}, ATLAS_SIZE, LEAF_DIFF_TRANS)
    diff_trans = LEAF_DIFF_TRANS if "diff_trans" not in images else mi.load_dict(
        {"type": "bitmap", "bitmap": mi.Bitmap(images["diff_trans"]), "filter_type": "bilinear", "raw": True})
    opacity_tex = mi.load_dict({"type": "bitmap", "bitmap": mi.Bitmap(images["opacity"]),
                                "filter_type": "bilinear", "raw": True})
    detail_tex = mi.load_dict({"type": "bitmap", "bitmap": mi.Bitmap(images["detail"]),
                               "filter_type": "bilinear", "raw": True})
    bsdf = mi.load_dict({
        "type": "mask", "opacity": opacity_tex,
        "bsdf": {"type": "principledthin", "roughness": LEAF_ROUGHNESS, "diff_trans": diff_trans,
                 "base_color": {"type": "leafpipe_product",
                                "a": {"type": "mesh_attribute", "name": "face_tint"},
                                "b": detail_tex}}})
    faces = static_value(sim_static, "faces")
    if order is None and faces is not None:
        faces = np.asarray(faces, np.uint32).reshape(-1)
    else:
        faces = default_faces(n if order is None else len(order))
    sel = np.arange(n) if order is None else order
    mesh = quad_mesh(sel, tint, leaf_texcoords(sim_static, species, sel), bsdf, faces)
    return LeafMesh(mesh, opacity_tex, detail_tex, faces.astype(np.int64).reshape(-1, 3))


def leaf_texcoords(sim_static, species: np.ndarray, order: np.ndarray) -> np.ndarray:
    """The (8 per quad) texcoords of the leaves ``order``: ``sim_static``'s or the default layout."""
    tex = static_value(sim_static, "vertex_texcoords")
    if tex is None:
        return default_texcoords(species[order])
    return np.asarray(tex, np.float32).reshape(-1, 8)[order].reshape(-1)


def quad_mesh(order: np.ndarray, tint: np.ndarray, texcoords: np.ndarray, bsdf, faces=None):
    """A leaf mesh of the quads of the leaves ``order`` (placeholder positions at the origin until
    the first frame), their tints as ``face_tint`` and the leaf material ``bsdf``."""
    import mitsuba as mi

    m = len(order)
    mesh = mi.Mesh(LEAF_KEY, vertex_count=4 * m, face_count=2 * m, has_vertex_normals=False,
                   has_vertex_texcoords=True)
    mp = mi.traverse(mesh)
    mp["faces"] = mi.UInt32(default_faces(m) if faces is None else faces)
    mp["vertex_texcoords"] = mi.Float(np.ascontiguousarray(texcoords, np.float32))
    mp["vertex_positions"] = mi.Float(np.zeros(12 * m, np.float32))
    mp.update()
    mesh.add_attribute("face_tint", 3, mi.Float(np.repeat(np.asarray(tint, np.float32)[order], 2, axis=0).reshape(-1)))
    mesh.set_bsdf(bsdf)
    return mesh


def static_value(obj, name):
    """``obj[name]`` of a dict, ``obj.name`` of an object, None when absent (or ``obj`` None)."""
    if obj is None:
        return None
    if isinstance(obj, dict):
        return obj.get(name)
    return getattr(obj, name, None)
