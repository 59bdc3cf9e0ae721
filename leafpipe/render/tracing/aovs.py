"""A frame's AOVs as the EXR writer takes them (:class:`AovResult`), and the Cryptomatte names of
what they show: each leaf ``leaf.<leaf_id>`` (:class:`LeafIds`, hashed once per scene) and the
leaves as one object, :data:`LEAF_OBJECT`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from leafpipe.render.outputs import cryptomatte as cm

#: The Cryptomatte object name of the leaf mesh (the other objects are named by the scene).
LEAF_OBJECT = "leaves"


def leaf_name(leaf_id: int) -> str:
    """Cryptomatte name of a leaf."""
    return f"leaf.{int(leaf_id)}"


@dataclass
class AovResult:
    """Per-pixel AOVs (H, W[, C]) and ranked Cryptomatte pairs (H*W, ranks, 2)."""

    alpha: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    albedo: np.ndarray
    motion: np.ndarray
    crypto_leaf: np.ndarray
    crypto_object: np.ndarray
    leaf_names: list[str]          # the leaves seen in the frame, by leaf id
    object_names: list[str]
    leaf_float_ids: np.ndarray | None = None   # their Cryptomatte float IDs (same order), from LeafIds
    shadow: np.ndarray | None = None           # (H, W, 3) the shadow layer, with holdouts only


class LeafIds:
    """Cryptomatte float IDs of the leaves (computed once per scene)."""

    def __init__(self, leaf_ids: np.ndarray):
        self.leaf_ids = np.asarray(leaf_ids, np.int64)
        _, self.ids = cm.name_hashes(leaf_name(i) for i in self.leaf_ids)

    def manifest_of(self, seen: np.ndarray) -> tuple[list[str], np.ndarray]:
        """Names and float IDs of the leaves at simulation indices ``seen``, in leaf-id order (the
        Cryptomatte manifest's order)."""
        if not len(seen):
            return [], np.zeros(0, np.float32)
        seen = np.asarray(seen)
        ids_of_seen = self.leaf_ids[seen]
        order = np.argsort(ids_of_seen, kind="stable")
        return list(map(leaf_name, ids_of_seen[order].tolist())), self.ids[seen[order]]
