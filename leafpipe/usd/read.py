"""Reading a stitched cache back through the composed stage, in the simulation's units."""

from __future__ import annotations

import os

import numpy as np
from pxr import Usd, UsdGeom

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


def _open_instancer(root_path) -> tuple[Usd.Stage, UsdGeom.PointInstancer]:
    """The stage (kept alive by the caller) and its leaf PointInstancer."""
    stage = Usd.Stage.Open(str(root_path))
    if stage is None:
        raise InputError(f"{root_path}: cannot be opened as a USD stage")
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath(LEAVES_PATH))
    if not inst:
        raise InputError(f"{root_path}: no PointInstancer at {LEAVES_PATH}")
    return stage, inst
