"""Per-pixel reduction of the integrator's per-sample records, in a fixed order.

Every sample of a tile (:func:`leafpipe.render.tracing.integrator.render_tile`) is one entry of its
pixel's block (samples of a pixel consecutive), so each pixel's sums are Dr.Jit block reductions
(``dr.block_reduce`` in its evaluated mode: a reduction kernel, no atomics; sums in float64, as the
host reduction they replace) and only the per-pixel results and the Cryptomatte IDs come to the
host; the tiles and sub-frames are added in a fixed order there. The frame thus does not depend on
thread scheduling (no film, no atomic scatter of several samples into one pixel).

:class:`FrameSums` gathers, over all the sub-frames of a frame:

* the beauty (sum of radiance), the sample count and the hit count (alpha = hits / samples);
* ``Z``: the closest hit's camera depth (the camera's far clip where no sample hit);
* ``N``, ``albedo``: sums over all samples, empty ones counting 0 (premultiplied, like the beauty);
* ``motion``: sum over the hit samples (divided by the hit count);
* Cryptomatte: per tile the (pixel, ID, sample count) groups, encoded once at the end by
  :func:`leafpipe.render.outputs.cryptomatte.encode_layers` with the counts as weights (weight 1 a sample);
* the leaves seen (for the manifest);
* with holdouts, the shadow layer's two sums: the direct light of the holdout samples with and
  without the leaves' shadows (their ratio, :meth:`FrameSums.shadow`).
"""

from __future__ import annotations

import numpy as np

from leafpipe.render.outputs import cryptomatte as cm
from leafpipe.render.tracing.aovs import LEAF_OBJECT, AovResult


def _block_sum(a, spp: int) -> np.ndarray:
    """A Dr.Jit k-vector of ``n_pix * spp`` samples -> per-pixel float64 sums (n_pix, k)."""
    import drjit as dr

    t = dr.float64_array_t(type(a))
    return np.asarray(dr.block_reduce(dr.ReduceOp.Add, t(a), spp, mode="evaluated")).T


def _block_count(mask, spp: int) -> np.ndarray:
    """Per-pixel counts (n_pix,) int64 of a Dr.Jit Bool of ``n_pix * spp`` samples."""
    import drjit as dr

    u = dr.uint32_array_t(type(mask))
    return np.asarray(dr.block_reduce(dr.ReduceOp.Add, dr.select(mask, u(1), u(0)), spp,
                                      mode="evaluated")).astype(np.int64)


def _block_min_hit(depth, hit, spp: int) -> np.ndarray:
    """Per-pixel minimum (n_pix,) float64 of ``depth`` over the hit samples (inf where none)."""
    import drjit as dr

    z = dr.select(hit, depth, float("inf"))
    return np.asarray(dr.block_reduce(dr.ReduceOp.Min, z, spp, mode="evaluated"), np.float64)


def _leaves_hit(leaf_index, leaf_id) -> np.ndarray:
    """The leaf indices of the samples that hit a leaf (``leaf_id != 0``), in sample order."""
    import drjit as dr

    return np.asarray(dr.gather(type(leaf_index), leaf_index, dr.compress(leaf_id != 0)), np.int64)


def id_groups(ids: np.ndarray, pix0: int, n_pix: int, spp: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pixel, ID bits, sample count) of each (pixel, ID) group of a tile's float32 IDs (0 included)."""
    bits = np.sort(np.asarray(ids, np.float32).view(np.uint32).reshape(n_pix, spp), axis=1)
    new = np.ones_like(bits, bool)
    new[:, 1:] = bits[:, 1:] != bits[:, :-1]
    flat = np.flatnonzero(new.reshape(-1))
    counts = np.diff(np.append(flat, bits.size))
    return flat // spp + pix0, bits.reshape(-1)[flat], counts


def id_groups_dr(ids, pix0: int, spp: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`id_groups` in Dr.Jit (only the groups come to the host), groups in another order.

    Each sample counts the samples of its pixel with the same ID bits (a symbolic loop over the
    ``spp`` samples of its block) and is its group's representative when none before it in the
    block has its ID; the representatives are compressed in sample order. Per pixel the groups
    come in first-appearance order, not sorted by ID: :func:`leafpipe.render.outputs.cryptomatte.
    encode_layers` sorts them itself, and their weights are integer counts, so it gives the same
    ranks either way.

    Args:
        ids: evaluated Dr.Jit Float of ``n_pix * spp`` float32 Cryptomatte IDs (0 included).
        pix0: the tile's first pixel.
        spp: samples per pixel (consecutive).

    Returns:
        ``(pixel, ID bits, sample count)`` numpy arrays, one entry per (pixel, ID) group.
    """
    return id_groups_dr_layers([ids], pix0, spp)[0]


def id_groups_dr_layers(layers: list, pix0: int, spp: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`id_groups_dr` of several ID layers of the same samples (leaf and object IDs) in one
    symbolic loop and one evaluation; returns one ``(pixel, ID bits, sample count)`` per layer."""
    import drjit as dr

    u32 = dr.uint32_array_t(type(layers[0]))
    bits = [dr.reinterpret_array(u32, ids) for ids in layers]
    n = dr.width(bits[0])
    i = dr.arange(u32, n)
    n_spp = dr.opaque(u32, int(spp))
    base = i - i % n_spp

    def body(j, counts, firsts):
        later = base + j < i
        same = [dr.gather(u32, b, base + j) == b for b in bits]
        return (j + 1, [c + dr.select(m, u32(1), u32(0)) for c, m in zip(counts, same, strict=True)],
                [f & ~(m & later) for f, m in zip(firsts, same, strict=True)])

    _, counts, firsts = dr.while_loop((u32(0), [dr.zeros(u32, n) for _ in bits],
                                       [dr.full(dr.mask_t(u32), True, n) for _ in bits]),
                                      lambda j, c, f: j < n_spp, body)
    outs = []
    for b, count, first in zip(bits, counts, firsts, strict=True):
        rep = dr.compress(first)
        outs.append((rep // n_spp + dr.opaque(u32, int(pix0)), dr.gather(u32, b, rep), dr.gather(u32, count, rep)))
    dr.eval(outs)
    return [(np.asarray(p).astype(np.int64), np.asarray(g), np.asarray(c).astype(np.int64)) for p, g, c in outs]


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
        self.shadow_lit: np.ndarray | None = None     # holdouts' direct light with / without leaf shadows
        self.shadow_free: np.ndarray | None = None
        self.seen = np.zeros(int(n_leaves), bool)

    def add(self, tile: dict, pix0: int, pix1: int, spp: int, pixels: np.ndarray | None = None) -> None:
        """Add a tile's per-sample records (the Dr.Jit arrays of
        :func:`leafpipe.render.tracing.integrator.render_tile`) of the pixels ``pix0 .. pix1-1``, or of
        the (distinct) row-major ``pixels`` given (adaptive sampling's active pixels)."""
        sl = slice(pix0, pix1) if pixels is None else np.asarray(pixels, np.int64)
        self.rgb[sl] += _block_sum(tile["rgb"], spp)
        self.samples[sl] += spp
        if not self.aovs or "hit" not in tile:
            return
        self.hits[sl] += _block_count(tile["hit"], spp)
        self.zmin[sl] = np.minimum(self.zmin[sl], _block_min_hit(tile["depth"], tile["hit"], spp))
        self.normal[sl] += _block_sum(tile["normal"], spp)
        self.albedo[sl] += _block_sum(tile["albedo"], spp)
        self.motion[sl] += _block_sum(tile["motion"], spp)
        keys = ("leaf", "object")
        layers = id_groups_dr_layers([tile[f"{k}_id"] for k in keys], pix0 if pixels is None else 0, spp)
        for key, (pix, bits, counts) in zip(keys, layers, strict=True):
            self.groups[key].append((pix if pixels is None else sl[pix], bits, counts))
        if self.seen.size:
            self.seen[_leaves_hit(tile["leaf_index"], tile["leaf_id"])] = True
        if "shadow_lit" in tile:
            if self.shadow_lit is None:
                self.shadow_lit, self.shadow_free = np.zeros((self.n_pix, 3)), np.zeros((self.n_pix, 3))
            self.shadow_lit[sl] += _block_sum(tile["shadow_lit"], spp)
            self.shadow_free[sl] += _block_sum(tile["shadow_free"], spp)

    def shadow(self, height: int, width: int) -> np.ndarray | None:
        """The shadow layer (H, W, 3): per pixel and channel, the holdout samples' direct light with
        the leaves' shadows over the same without them (1 where no holdout is seen or nothing lights
        it); None without holdouts."""
        if self.shadow_lit is None:
            return None
        free = self.shadow_free
        ratio = np.where(free > 0, self.shadow_lit / np.where(free > 0, free, 1.0), 1.0)
        return np.clip(ratio, 0.0, 1.0).reshape(height, width, 3)

    def add_mean(self, sub: "FrameSums") -> None:
        """Add the per-pixel MEANS of another frame's sums ``sub`` (one adaptive sub-frame, whose pixels
        have different sample counts) as one unit of weight: after ``add_mean`` of ``N`` sub-frames
        the beauty, alpha and AOVs are the mean over the sub-frames of each sub-frame's pixel mean
        (every sub-frame of the shutter weighs the same in every pixel); Cryptomatte samples weigh
        ``1 / n`` of their pixel's ``n`` samples. ``spp`` (the samples traced) is kept apart."""
        n = np.maximum(sub.samples, 1).astype(np.float64)
        self.hits = self.hits.astype(np.float64)
        self.rgb += sub.rgb / n[:, None]
        self.samples += 1
        self.spp = getattr(self, "spp", np.zeros(self.n_pix, np.int64)) + sub.samples
        self.hits += sub.hits / n
        self.zmin = np.minimum(self.zmin, sub.zmin)
        self.normal += sub.normal / n[:, None]
        self.albedo += sub.albedo / n[:, None]
        self.motion += sub.motion / n[:, None]
        for key in ("leaf", "object"):
            self.groups[key] += [(p, b, c / n[p]) for p, b, c in sub.groups[key]]
        self.seen |= sub.seen
        if sub.shadow_lit is not None:
            if self.shadow_lit is None:
                self.shadow_lit, self.shadow_free = np.zeros((self.n_pix, 3)), np.zeros((self.n_pix, 3))
            self.shadow_lit += sub.shadow_lit / n[:, None]
            self.shadow_free += sub.shadow_free / n[:, None]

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
    """The frame's :class:`leafpipe.render.tracing.aovs.AovResult` from its sums.

    Args:
        sums: the frame's :class:`FrameSums`.
        info: the scene's :class:`leafpipe.render.tracing.mitsuba_scene.SceneInfo`.
        leaf_ids: its :class:`leafpipe.render.tracing.aovs.LeafIds` (None without leaves).
        far: the camera's far clip (``Z`` of pixels no sample hit).
    """
    h, w = info.height, info.width
    n = np.maximum(sums.samples, 1)
    seen = np.flatnonzero(sums.seen)
    names, float_ids = leaf_ids.manifest_of(seen) if leaf_ids is not None else ([], np.zeros(0, np.float32))
    objects = [o.name for o in info.objects] + ([LEAF_OBJECT] if info.n_leaves else [])
    return AovResult(alpha=(sums.hits / n).reshape(h, w).astype(np.float32),
                     depth=np.where(sums.hits > 0, sums.zmin, far).reshape(h, w).astype(np.float32),
                     normal=(sums.normal / n[:, None]).reshape(h, w, 3).astype(np.float32),
                     albedo=(sums.albedo / n[:, None]).reshape(h, w, 3).astype(np.float32),
                     motion=(np.where(sums.hits[:, None] > 0, sums.motion, 0.0)
                             / np.where(sums.hits > 0, sums.hits, 1)[:, None]).reshape(h, w, 2).astype(np.float32),
                     crypto_leaf=sums.ranked("leaf"), crypto_object=sums.ranked("object"),
                     leaf_names=names, leaf_float_ids=float_ids, object_names=objects,
                     shadow=sums.shadow(h, w))
