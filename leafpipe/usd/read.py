"""Reading a stitched cache back through the composed stage, in the simulation's units."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom

from leafpipe.errors import InputError
from leafpipe.usd.layers import LEAVES_PATH, InstancerSample


def read_positions(root_path: str | os.PathLike, frame: float) -> tuple[np.ndarray, np.ndarray]:
    """Leaf ids (int64) and positions (float32, metres) at ``frame`` of the composed stage."""
    _stage, inst = _open_instancer(root_path)
    return (np.array(inst.GetIdsAttr().Get(), dtype=np.int64),
            np.array(inst.GetPositionsAttr().Get(frame), dtype=np.float32))


def read_sample(root_path: str | os.PathLike, frame: int) -> tuple[np.ndarray, InstancerSample]:
    """Inverse of the writers: ids and one frame in the simulation's units and conventions.

    Orientations come back as (x, y, z, w) float32 (from float16), angular velocities in rad/s.
    """
    _stage, inst = _open_instancer(root_path)
    ids = np.array(inst.GetIdsAttr().Get(), dtype=np.int64)
    sample = InstancerSample(
        frame=int(frame),
        positions=np.array(inst.GetPositionsAttr().Get(frame), dtype=np.float32),
        orientations=np.array(inst.GetOrientationsAttr().Get(frame), dtype=np.float32),
        velocities=np.array(inst.GetVelocitiesAttr().Get(frame), dtype=np.float32),
        angular_velocities=np.radians(
            np.array(inst.GetAngularVelocitiesAttr().Get(frame), dtype=np.float32)),
    )
    return ids, sample


_VERIFIED: dict[tuple, bool] = {}


def check_root(root_path: str | os.PathLike) -> None:
    """A stitched root whose clip layers were rewritten or removed since it was stitched is an
    error: the root records each layer's path, frames and sha256 (:func:`leafpipe.usd.stitch.record_clips`).

    Raises:
        InputError: a recorded layer is missing or its bytes changed (a stale root).
    """
    from leafpipe.usd.stitch import file_sha256

    root_path = Path(root_path)
    layer = Sdf.Layer.FindOrOpen(str(root_path))
    clips = (dict(layer.customLayerData).get("leafpipe", {}).get("clips") or {}) if layer else {}
    for rel, c in sorted(clips.items()):
        c = {**c, "path": rel}
        clip = (root_path.parent / rel).resolve()
        if not clip.is_file():
            raise InputError(f"{root_path}: stale root: its clip layer {c['path']} ({c['start']}:{c['end']}) is gone; "
                             f"run `leafpipe cache --stitch {root_path.parent}`")
        st = clip.stat()
        key = (str(clip), st.st_size, st.st_mtime_ns, c["sha256"])
        if key not in _VERIFIED:
            _VERIFIED[key] = file_sha256(clip) == c["sha256"]
        if not _VERIFIED[key]:
            raise InputError(f"{root_path}: stale root: its clip layer {c['path']} was rewritten since it was "
                             f"stitched; run `leafpipe cache --stitch {root_path.parent}`")


def _open_instancer(root_path) -> tuple[Usd.Stage, UsdGeom.PointInstancer]:
    """The stage (kept alive by the caller) and its leaf PointInstancer, after :func:`check_root`."""
    check_root(root_path)
    stage = Usd.Stage.Open(str(root_path))
    if stage is None:
        raise InputError(f"{root_path}: cannot be opened as a USD stage")
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath(LEAVES_PATH))
    if not inst:
        raise InputError(f"{root_path}: no PointInstancer at {LEAVES_PATH}")
    return stage, inst
