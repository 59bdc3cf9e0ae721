"""The shot's root layer without its clips: stage metadata, ``/World/Leaves`` (prototypes and the
static per-leaf data), the looks (:mod:`.looks`), ``/World/Camera`` (samples copied from the chunks),
``/World/Ground``, ``/World/Set/*`` and the lights.

Lights (:mod:`leafpipe.scene.lighting` for the units): ``/World/Sun``, a normalized
  ``DistantLight`` of the sun's illuminance in lux, angle 0.53 deg; ``/World/Sky``, a ``DomeLight``
  (uniform, of the sky's luminance in nits, or textured with the lat-long environment map).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt

from leafpipe.errors import InputError
from leafpipe.frames import format_frame_spec
from leafpipe.usd.clips import Segment
from leafpipe.usd.layers import (CAMERA_ATTRS, CAMERA_PATH, LEAVES_PATH, WORLD_PATH, CacheMeta, InstancerStatic,
                                 anchored, define_camera, prim_names, stamp_stage)
from leafpipe.usd.looks import author_materials, colour_look

PROTOTYPES_PATH = LEAVES_PATH.AppendChild("Prototypes")

#: Unit leaf quad in the simulation's leaf frame (:mod:`leafpipe.sim.quads`): width along x,
#: normal +Y, stem (v = 0) at z = +0.5 and tip (v = 1) at z = -0.5 (the length runs along -z),
#: counter-clockwise seen from +Y; with ``scales = (size_x, 1, size_y)`` an instance is exactly the
#: render's quad. The chunk layers' extents (``leafpipe.usd.layers._instances_extent``) rely on it
#: spanning +-0.5 in x and z.
QUAD_POINTS = np.array([[-0.5, 0.0, 0.5], [0.5, 0.0, 0.5], [0.5, 0.0, -0.5], [-0.5, 0.0, -0.5]],
                       dtype=np.float32)
QUAD_ST = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=np.float32)

_SUN_ANGLE_DEG = 0.53


def fill_root(layer: Sdf.Layer, meta: CacheMeta, static: InstancerStatic, segments: list[Segment],
              root_dir: Path) -> None:
    """Everything of the root but the clip metadata, through a stage over ``layer``; the camera's
    samples come from the chunk layer of each segment (``segments[i].clip.layer``)."""
    stage = Usd.Stage.Open(layer)
    try:
        stamp_stage(stage, meta)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetStartTimeCode(meta.frame_start)
        stage.SetEndTimeCode(meta.frame_end)
        world = UsdGeom.Xform.Define(stage, WORLD_PATH)
        stage.SetDefaultPrim(world.GetPrim())
        Usd.ColorSpaceAPI.Apply(world.GetPrim()).CreateColorSpaceNameAttr(Gf.ColorSpaceNames.LinearRec709)
        looks = author_materials(stage, meta, static, root_dir)
        _author_instancer(stage, static, looks)
        if any(_has_camera(s.clip.layer) for s in segments):
            cam_attrs = define_camera(stage, meta)
            _copy_camera_samples(layer, segments, cam_attrs, meta)
        _author_ground(stage, meta)
        _author_set(stage, meta)
        _author_sun(stage, meta)
        _author_dome(stage, meta, root_dir)
    finally:
        stage = None


def _author_instancer(stage: Usd.Stage, static: InstancerStatic,
                      looks: dict[str, UsdShade.Material]) -> UsdGeom.PointInstancer:
    inst = UsdGeom.PointInstancer.Define(stage, LEAVES_PATH)
    UsdGeom.Scope.Define(stage, PROTOTYPES_PATH)
    targets = []
    for species, name in zip(static.species, prim_names(static.species, "species"), strict=True):
        mesh = UsdGeom.Mesh.Define(stage, PROTOTYPES_PATH.AppendChild(name))
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(QUAD_POINTS))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray([4]))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2, 3]))
        mesh.CreateExtentAttr(_mesh_extent(QUAD_POINTS))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateDoubleSidedAttr(True)
        st = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.vertex)
        st.Set(Vt.Vec2fArray.FromNumpy(QUAD_ST))
        UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(looks[species])
        targets.append(mesh.GetPath())
    inst.CreatePrototypesRel().SetTargets(targets)
    inst.CreateProtoIndicesAttr(Vt.IntArray.FromNumpy(
        np.ascontiguousarray(static.proto_index, dtype=np.int32)))
    inst.CreateIdsAttr(Vt.Int64Array.FromNumpy(
        np.ascontiguousarray(static.leaf_id, dtype=np.int64)))
    inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(
        np.ascontiguousarray(static.scales, dtype=np.float32)))
    # Per-instance primvar on a PointInstancer: 'vertex' interpolation, one value per instance.
    tint = UsdGeom.PrimvarsAPI(inst).CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray,
                                                   UsdGeom.Tokens.vertex)
    tint.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(static.tint, dtype=np.float32)))
    # Declared here so the root alone shows the schema; their time samples come from the clips.
    for create in (inst.CreatePositionsAttr, inst.CreateOrientationsAttr,
                   inst.CreateVelocitiesAttr, inst.CreateAngularVelocitiesAttr,
                   inst.CreateExtentAttr):
        create()
    return inst


def _has_camera(layer: Sdf.Layer) -> bool:
    return bool(layer.ListTimeSamplesForPath(CAMERA_PATH.AppendProperty("xformOp:transform")))


def _copy_camera_samples(root: Sdf.Layer, segments: list[Segment], attrs: dict[str, Usd.Attribute],
                         meta: CacheMeta) -> None:
    """Each segment's samples from its layer, from the segment's start to the next one's (the last:
    to its layer's end), as the value clips give the leaves."""
    lacking = []
    for seg, nxt in zip(segments, [*segments[1:], None], strict=True):
        layer, stop = seg.clip.layer, (nxt.active if nxt is not None else seg.clip.end + 1)
        have = set()
        for name in CAMERA_ATTRS:
            prop = CAMERA_PATH.AppendProperty(name)
            for t in layer.ListTimeSamplesForPath(prop):
                if seg.active <= t < stop:
                    root.SetTimeSample(attrs[name].GetPath(), t, layer.QueryTimeSample(prop, t))
                    if name == "xformOp:transform":
                        have.add(int(t))
        lacking += [f for f in range(seg.active, min(stop, seg.clip.end + 1)) if f not in have]
    if lacking:
        raise InputError(f"shot {meta.shot_name}: camera samples missing for frames "
                         f"{format_frame_spec(lacking)} (chunks written without cameras)")


def _mesh_extent(points: np.ndarray) -> Vt.Vec3fArray:
    lo, hi = points.min(axis=0), points.max(axis=0)
    return Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])


def _author_ground(stage: Usd.Stage, meta: CacheMeta) -> None:
    """``/World/Ground``: the terrain (``meta.ground_mesh``: triangles, vertex normals) or the
    flat square of side ``ground_size`` at ``ground_height``."""
    h, s = float(meta.ground_height), 0.5 * float(meta.ground_size)
    if meta.ground_mesh is not None:
        pts, tris, normals = (np.ascontiguousarray(a) for a in meta.ground_mesh)
        pts = pts.astype(np.float32)
        counts = np.full(len(tris), 3, np.int32)
        indices = tris.astype(np.int32).reshape(-1)
    elif s > 0:
        # Counter-clockwise seen from +Y: the right-handed normal is +Y.
        pts = np.array([[-s, h, -s], [-s, h, s], [s, h, s], [s, h, -s]], dtype=np.float32)
        counts, indices, normals = np.array([4], np.int32), np.array([0, 1, 2, 3], np.int32), None
    else:
        return
    mesh = UsdGeom.Mesh.Define(stage, "/World/Ground")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(indices))
    if normals is not None:
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(normals, np.float32)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateExtentAttr(_mesh_extent(pts))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    colour_look(stage, mesh.GetPrim(), "GroundLook", meta.ground_colour)


def _author_set(stage: Usd.Stage, meta: CacheMeta) -> None:
    if not meta.set_meshes:
        return
    UsdGeom.Xform.Define(stage, "/World/Set")
    names = prim_names([m[0] for m in meta.set_meshes], "set_meshes")
    for prim_name, (name, points, counts, indices) in zip(names, meta.set_meshes, strict=True):
        points = np.asarray(points, dtype=np.float32)
        counts = np.asarray(counts, dtype=np.int32)
        indices = np.asarray(indices, dtype=np.int32)
        if points.ndim != 2 or points.shape[1] != 3 or not len(points):
            raise InputError(f"set mesh {name!r}: points have shape {points.shape}, "
                             "expected (P, 3)")
        if counts.sum() != len(indices) or (counts < 3).any():
            raise InputError(f"set mesh {name!r}: face vertex counts sum to {counts.sum()} "
                             f"(expected {len(indices)}, each >= 3)")
        if len(indices) and (indices.min() < 0 or indices.max() >= len(points)):
            raise InputError(f"set mesh {name!r}: face vertex index out of range "
                             f"0..{len(points) - 1}")
        mesh = UsdGeom.Mesh.Define(stage, f"/World/Set/{prim_name}")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(points)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(counts)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(indices)))
        mesh.CreateExtentAttr(_mesh_extent(points))
        colour = (meta.set_colours or {}).get(name)
        if colour is not None:
            colour_look(stage, mesh.GetPrim(), f"Set_{prim_name}", colour)


def _author_sun(stage: Usd.Stage, meta: CacheMeta) -> None:
    d = np.asarray(meta.sun_direction, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
        raise InputError(f"sun_direction must be a non-zero 3-vector (got {list(d.ravel())})")
    d /= np.linalg.norm(d)
    if not meta.sun_intensity > 0:
        return
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    # normalize: intensity is the illuminance (lux) on a surface facing the sun, whatever the angle.
    sun.CreateNormalizeAttr(True)
    sun.CreateIntensityAttr(float(meta.sun_intensity))
    sun.CreateColorAttr(Gf.Vec3f(*map(float, meta.sun_colour)))
    sun.CreateAngleAttr(_SUN_ANGLE_DEG)
    # The light travels along local -Z: aim local +Z at the sun.
    rot = Gf.Rotation(Gf.Vec3d(0.0, 0.0, 1.0), Gf.Vec3d(*d))
    sun.AddOrientOp().Set(Gf.Quatf(rot.GetQuat()))


def _author_dome(stage: Usd.Stage, meta: CacheMeta, root_dir: Path) -> None:
    """``/World/Sky``: a DomeLight of ``meta.dome_intensity`` nits, uniform in ``dome_colour`` or
    textured with the lat-long ``dome_texture`` (written relative to the root's folder)."""
    if not meta.dome_intensity > 0:
        return
    dome = UsdLux.DomeLight.Define(stage, "/World/Sky")
    dome.CreateIntensityAttr(float(meta.dome_intensity))
    dome.CreateColorAttr(Gf.Vec3f(*map(float, meta.dome_colour)))
    if meta.dome_texture:
        texture = Path(meta.dome_texture)
        rel = os.path.relpath(texture.resolve(), root_dir.resolve()) if texture.is_absolute() else str(texture)
        dome.CreateTextureFileAttr(Sdf.AssetPath(anchored(rel)))
        dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
