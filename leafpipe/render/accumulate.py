"""Per-pixel reduction of the integrator's per-sample records, in a fixed order.

Every sample of a tile (:func:`leafpipe.render.integrator.render_tile`) is one row of its pixel's
block (samples of a pixel consecutive), so each pixel's sums are numpy reductions along a
contiguous axis and the tiles and sub-frames are added in a fixed order: the frame does not
depend on thread scheduling (no film, no atomic scatter of several samples into one pixel).

:class:`FrameSums` gathers, over all the sub-frames of a frame:

* the beauty (sum of radiance), the sample count and the hit count (alpha = hits / samples);
* ``Z``: the closest hit's camera depth (the camera's far clip where no sample hit);
* ``N``, ``albedo``: sums over all samples, empty ones counting 0 (premultiplied, like the beauty);
* ``motion``: sum over the hit samples (divided by the hit count);
* Cryptomatte: per tile the (pixel, ID, sample count) groups, encoded once at the end by
  :func:`leafpipe.render.cryptomatte.encode_layers` with the counts as weights (weight 1 a sample);
* the leaves seen (for the manifest).
"""

from __future__ import annotations

import numpy as np

from leafpipe.render import cryptomatte as cm


def _block_sum(a: np.ndarray, n_pix: int, spp: int) -> np.ndarray:
    """(k, n_pix*spp) or (n_pix*spp,) -> per-pixel sums (n_pix, k) / (n_pix,) in float64."""
    a = np.asarray(a, np.float64)
    if a.ndim == 1:
        return a.reshape(n_pix, spp).sum(axis=1)
    return a.reshape(a.shape[0], n_pix, spp).sum(axis=2).T


def id_groups(ids: np.ndarray, pix0: int, n_pix: int, spp: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pixel, ID bits, sample count) of each (pixel, ID) group of a tile's float32 IDs (0 included)."""
    bits = np.sort(np.asarray(ids, np.float32).view(np.uint32).reshape(n_pix, spp), axis=1)
    new = np.ones_like(bits, bool)
    new[:, 1:] = bits[:, 1:] != bits[:, :-1]
    flat = np.flatnonzero(new.reshape(-1))
    counts = np.diff(np.append(flat, bits.size))
    return flat // spp + pix0, bits.reshape(-1)[flat], counts


class FrameSums:
    """Running per-pixel sums of one frame (see the module docstring)."""

    def __init__(self, n_pix: int, n_leaves: int = 0, aovs: bool = True):
        self.n_pix, self.aovs = int(n_pix), aovs
        self.rgb = np.zeros((self.n_pix, 3))
        self.samples = np.zeros(self.n_pix, np.int64)
        self.hits = np.zeros(self.n_pix, np.int64)
        self.zmin = np.full(self.n_pix, np.inf)
        self.normal = np.zeros((self.n_pix, 3))
        self.albedo = np.zeros((self.n_pix, 3))
        self.motion = np.zeros((self.n_pix, 2))
        self.groups: dict[str, list] = {"leaf": [], "object": []}
        self.seen = np.zeros(int(n_leaves), bool)

    def add(self, tile: dict, pix0: int, pix1: int, spp: int) -> None:
        """Add a tile's per-sample records (:func:`leafpipe.render.integrator.render_tile`)."""
        n, sl = pix1 - pix0, slice(pix0, pix1)
        self.rgb[sl] += _block_sum(tile["rgb"], n, spp)
        self.samples[sl] += spp
        if not self.aovs or "hit" not in tile:
            return
        hit = np.asarray(tile["hit"], bool)
        self.hits[sl] += hit.reshape(n, spp).sum(axis=1)
        z = np.where(hit, tile["depth"], np.inf).reshape(n, spp).min(axis=1)
        self.zmin[sl] = np.minimum(self.zmin[sl], z)
        self.normal[sl] += _block_sum(tile["normal"], n, spp)
        self.albedo[sl] += _block_sum(tile["albedo"], n, spp)
        self.motion[sl] += _block_sum(tile["motion"], n, spp)
        for key, ids in (("leaf", tile["leaf_id"]), ("object", tile["object_id"])):
            self.groups[key].append(id_groups(ids, pix0, n, spp))
        if self.seen.size:
            on_leaf = np.asarray(tile["leaf_id"]) != 0
            self.seen[np.asarray(tile["leaf_index"], np.int64)[on_leaf]] = True

    def beauty(self, height: int, width: int) -> np.ndarray:
        """Mean radiance, linear Rec.709 float64 (H, W, 3)."""
        return (self.rgb / np.maximum(self.samples, 1)[:, None]).reshape(height, width, 3)

    def ranked(self, key: str, ranks: int = cm.DEFAULT_RANKS) -> np.ndarray:
        """Ranked Cryptomatte pairs (H*W, ranks, 2) of ``"leaf"`` or ``"object"``."""
        g = self.groups[key]
        if not g:
            return np.zeros((self.n_pix, ranks, 2), np.float32)
        pix, bits, counts = (np.concatenate([x[i] for x in g]) for i in range(3))
        return cm.encode_layers(pix, bits.view(np.float32), counts.astype(np.float64), self.n_pix, ranks)


def aov_result(sums: FrameSums, info, leaf_ids, far: float):
    """The frame's :class:`leafpipe.render.aovpass.AovResult` from its sums.

    Args:
        sums: the frame's :class:`FrameSums`.
        info: the scene's :class:`leafpipe.render.scene.SceneInfo`.
        leaf_ids: its :class:`leafpipe.render.aovpass.LeafIds` (None without leaves).
        far: the camera's far clip (``Z`` of pixels no sample hit).
    """
    from leafpipe.render.aovpass import LEAF_OBJECT, AovResult, leaf_name

    h, w = info.height, info.width
    n = np.maximum(sums.samples, 1)
    seen = np.flatnonzero(sums.seen)
    if seen.size:
        ids_of_seen = leaf_ids.leaf_ids[seen]
        order = np.argsort(ids_of_seen, kind="stable")
        seen, ids_of_seen = seen[order], ids_of_seen[order]
        names, float_ids = [leaf_name(i) for i in ids_of_seen], leaf_ids.ids[seen]
    else:
        names, float_ids = [], np.zeros(0, np.float32)
    objects = [o.name for o in info.objects] + ([LEAF_OBJECT] if info.n_leaves else [])
    return AovResult(alpha=(sums.hits / n).reshape(h, w).astype(np.float32),
                     depth=np.where(sums.hits > 0, sums.zmin, far).reshape(h, w).astype(np.float32),
                     normal=(sums.normal / n[:, None]).reshape(h, w, 3).astype(np.float32),
                     albedo=(sums.albedo / n[:, None]).reshape(h, w, 3).astype(np.float32),
                     motion=(sums.motion / np.maximum(sums.hits, 1)[:, None]).reshape(h, w, 2).astype(np.float32),
                     crypto_leaf=sums.ranked("leaf"), crypto_object=sums.ranked("object"),
                     leaf_names=names, leaf_float_ids=float_ids, object_names=objects)
