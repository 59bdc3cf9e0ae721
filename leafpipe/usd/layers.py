"""Chunk layers: the data handed over by the simulation and the writer of one value-clip layer.

Also the authoring helpers shared with :mod:`leafpipe.usd.stitch`, :mod:`leafpipe.usd.root` and
:mod:`leafpipe.usd.looks` (stage stamp, camera definition, prim names, anchored asset paths, atomic
layer writes). The cache's layout and contracts are in :mod:`leafpipe.usd`.
"""

from __future__ import annotations

import os
import re
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Tf, Usd, UsdGeom, Vt

from leafpipe.atomic import atomic_output
from leafpipe.errors import InputError, LeafpipeError

WORLD_PATH = Sdf.Path("/World")
LEAVES_PATH = Sdf.Path("/World/Leaves")
CAMERA_PATH = Sdf.Path("/World/Camera")

LAYER_SUFFIXES = (".usd", ".usda", ".usdc")

#: Camera attributes carried per frame (chunk layers -> copied into the root).
CAMERA_ATTRS = ("xformOp:transform", "focalLength", "horizontalAperture", "verticalAperture",
                "horizontalApertureOffset", "verticalApertureOffset", "clippingRange", "focusDistance", "fStop")


# ------------------------------------------------------------------------------------------------
# Plain data between the simulation and the USD writers
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class InstancerStatic:
    """Per-leaf data, constant over the shot (row ``i`` of every array is leaf ``leaf_id[i]``)."""

    leaf_id: np.ndarray        # (N,) uint32 stable ids -> ``ids`` (int64)
    proto_index: np.ndarray    # (N,) int32 index into ``species``
    scales: np.ndarray         # (N, 3) float32 (size_x, 1, size_y) in metres (the quad spans local x and z)
    tint: np.ndarray           # (N, 3) float32 linear RGB -> per-instance primvars:displayColor
    species: tuple[str, ...]   # prototype names, e.g. ("maple", "oak", "birch")


@dataclass(frozen=True)
class InstancerSample:
    """One frame of every leaf, in the row order of :class:`InstancerStatic`."""

    frame: int
    positions: np.ndarray           # (N, 3) float32 metres, Y up
    orientations: np.ndarray        # (N, 4) float32 unit quaternion (x, y, z, w)
    velocities: np.ndarray          # (N, 3) float32 metres/s
    angular_velocities: np.ndarray  # (N, 3) float32 radians/s (world frame)


@dataclass(frozen=True)
class CameraSample:
    """The camera at one frame. ``camera_to_world`` is column-vector, Y up, looking down -Z."""

    frame: int
    camera_to_world: np.ndarray     # (4, 4)
    focal_length_mm: float
    horizontal_aperture_mm: float
    vertical_aperture_mm: float
    clipping: tuple[float, float]   # (near, far) metres
    focus_distance: float           # metres
    f_stop: float                   # 0 = no depth of field
    horizontal_offset_mm: float = 0.0
    vertical_offset_mm: float = 0.0


@dataclass(frozen=True)
class CacheMeta:
    """Shot-level facts stamped into the cache."""

    shot_name: str
    fps: Fraction
    frame_start: int
    frame_end: int
    leafpipe_version: str
    config_hash: str
    command_line: str
    shutter_open: float             # frames, relative to the frame (e.g. -0.25)
    shutter_close: float            # frames, relative to the frame (e.g. +0.25)
    sun_direction: Sequence[float]  # (3,) from the scene towards the sun
    sun_intensity: float            # lux (normalized UsdLux DistantLight); 0 = no sun
    ground_size: float              # metres, side of the square ground plane
    ground_height: float            # metres, y of the ground plane
    # the terrain instead of the plane: (points (P, 3), triangles (F, 3), vertex normals (P, 3)), or None
    ground_mesh: tuple | None = None
    set_meshes: list = field(default_factory=list)  # [(name, points (P,3), counts, indices)]
    leaf_textures: dict = field(default_factory=dict)  # species -> texture path (rel. root) | None
    # species -> the shot's texture files: {"albedo"/"opacity": absolute path, "alpha": the
    # albedo has alpha, "tint": the species' mean linear tint}; absent: the procedural look
    leaf_looks: dict = field(default_factory=dict)
    # Colours are linear Rec.709 (USD's default lin_rec709_scene, stamped on /World).
    ground_colour: Sequence[float] = (0.18, 0.16, 0.12)
    set_colours: dict = field(default_factory=dict)  # set mesh name -> (r, g, b); absent: no colour
    sun_colour: Sequence[float] = (1.0, 1.0, 1.0)    # unit luminance
    dome_intensity: float = 0.0     # nits (UsdLux DomeLight); 0 = no dome
    dome_colour: Sequence[float] = (1.0, 1.0, 1.0)
    dome_texture: str | None = None  # absolute path of a lat-long environment map, or None
    camera_exposure: float = 0.0    # UsdGeomCamera exposure (log2): the render's EV100 (scene.camera.usd_exposure)


# ------------------------------------------------------------------------------------------------
# Chunk layers
# ------------------------------------------------------------------------------------------------

def root_paths(out_dir: str | os.PathLike, shot_name: str) -> list[Path]:
    """Where a shot's stitched root (either format) and its clip manifest live."""
    out_dir = Path(out_dir)
    return [out_dir / f"{shot_name}.usdc", out_dir / f"{shot_name}.usda",
            out_dir / "clips" / f"{shot_name}.manifest.usda"]


def remove_roots(out_dir: str | os.PathLike, shot_name: str) -> list[Path]:
    """Remove the shot's stitched root before any of its clip layers is rewritten (an unlink is
    atomic): a root never points at layers written after it. Returns what was removed."""
    removed = [p for p in root_paths(out_dir, shot_name) if p.exists()]
    for p in removed:
        p.unlink(missing_ok=True)
    return removed


def write_clip_layer(path: str | os.PathLike, samples: Iterable[InstancerSample],
                     static: InstancerStatic, meta: CacheMeta,
                     cameras: Iterable[CameraSample] | None = None) -> Path:
    """Write one chunk's value-clip layer, streaming frame by frame, atomically.

    Authors time samples of ``positions``, ``orientations``, ``velocities``,
    ``angularVelocities`` and ``extent`` on ``/World/Leaves`` and, when ``cameras`` is given, the
    camera's transform and lens on ``/World/Camera``. ``startTimeCode``/``endTimeCode`` are the
    first and last frame received. For ``.usdc``/``.usd`` the layer is saved after every frame, so
    memory stays at about one frame (crate saves are incremental); ``.usda`` is saved once.

    Args:
        path: final layer path; its suffix (``.usdc``, ``.usd``, ``.usda``) picks the format.
        samples: consecutive frames, in order; consumed once.
        static: per-leaf constants (only their count and scales are used here).
        meta: shot facts (fps, version, config hash are stamped into the layer).
        cameras: camera samples in lockstep with ``samples`` (same frames), or None.

    Returns:
        The final path.

    Raises:
        InputError: unknown suffix.
        LeafpipeError: no frames, non-consecutive frames, wrong array shapes, non-finite values,
            camera frames not matching leaf frames. Any exception (also from ``samples``) leaves
            no file at ``path``.
    """
    path = Path(path)
    check_suffix(path)
    check_static(static)
    write_layer(path, lambda layer: _fill_clip(layer, path, samples, static, meta, cameras),
                streamed=True)
    return path


def _fill_clip(layer: Sdf.Layer, path: Path, samples: Iterable[InstancerSample],
               static: InstancerStatic, meta: CacheMeta,
               cameras: Iterable[CameraSample] | None) -> None:
    """Author the chunk into the on-disk ``layer``: stamp, every frame, then its frame range."""
    stage = Usd.Stage.Open(layer)
    try:
        stamp_stage(stage, meta)
        UsdGeom.Xform.Define(stage, WORLD_PATH)
        inst = UsdGeom.PointInstancer.Define(stage, LEAVES_PATH)
        attrs = (inst.CreatePositionsAttr(), inst.CreateOrientationsAttr(),
                 inst.CreateVelocitiesAttr(), inst.CreateAngularVelocitiesAttr(),
                 inst.CreateExtentAttr())
        cam_iter: Iterator[CameraSample] | None = iter(cameras) if cameras is not None else None
        cam_attrs = define_camera(stage, meta) if cam_iter is not None else None
        first, last = _stream_frames(layer, path, samples, static, attrs, cam_iter, cam_attrs)
        stage.SetStartTimeCode(first)
        stage.SetEndTimeCode(last)
        data = dict(layer.customLayerData)
        data["leafpipe"] = dict(data["leafpipe"], chunkStart=first, chunkEnd=last,
                                leafCount=int(static.leaf_id.shape[0]))
        layer.customLayerData = data
        layer.Save()
    finally:
        stage = None  # drop the stage before the layer is moved (also on error)


def _stream_frames(layer: Sdf.Layer, path: Path, samples: Iterable[InstancerSample],
                   static: InstancerStatic, attrs: tuple, cam_iter: Iterator[CameraSample] | None,
                   cam_attrs: dict[str, Usd.Attribute] | None) -> tuple[int, int]:
    """Author every sample (and its camera), saving crate layers after each; first, last frame."""
    flush_each_frame = path.suffix != ".usda"
    first: int | None = None
    last: int | None = None
    for sample in samples:
        frame = _check_sample(sample, static, last)
        _author_leaf_frame(attrs, sample, static)
        if cam_iter is not None and cam_attrs is not None:
            cam = next(cam_iter, None)
            if cam is None or int(cam.frame) != frame:
                got = "no camera sample" if cam is None else f"camera frame {cam.frame}"
                raise LeafpipeError(f"{path.name}: {got} for leaf frame {frame} "
                                    "(cameras must be in lockstep with samples)")
            _author_camera_frame(cam_attrs, cam)
        first = frame if first is None else first
        last = frame
        if flush_each_frame:
            layer.Save()
    if first is None or last is None:
        raise LeafpipeError(f"{path.name}: no frames to write")
    if cam_iter is not None and next(cam_iter, None) is not None:
        raise LeafpipeError(f"{path.name}: more camera samples than leaf frames "
                            f"(leaf frames {first}:{last})")
    return first, last


# ------------------------------------------------------------------------------------------------
# Per-frame authoring
# ------------------------------------------------------------------------------------------------

def _instances_extent(positions: np.ndarray, orientations: np.ndarray,
                      scales: np.ndarray) -> np.ndarray:
    """Axis-aligned bounds of all instanced leaf quads, (2, 3) float32.

    Uses the stored float16 orientations, as ``UsdGeomPointInstancer.ComputeExtentAtTime`` does.
    The prototype quad (:data:`leafpipe.usd.root.QUAD_POINTS`) spans +-0.5 along local x and z,
    so an instance's half-widths per world axis are ``0.5 * (|R e_x| * scale_x + |R e_z| * scale_z)``:
    exact, without forming the 4 corners.
    """
    q = orientations.astype(np.float16).astype(np.float32)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    col_x = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=1)
    col_z = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)
    half = 0.5 * (np.abs(col_x) * np.abs(scales[:, 0:1]) + np.abs(col_z) * np.abs(scales[:, 2:3]))
    return np.stack([(positions - half).min(axis=0),
                     (positions + half).max(axis=0)]).astype(np.float32)


def _author_leaf_frame(attrs, sample: InstancerSample, static: InstancerStatic) -> None:
    pos_a, ori_a, vel_a, angv_a, ext_a = attrs
    t = Usd.TimeCode(int(sample.frame))
    pos = np.ascontiguousarray(sample.positions, dtype=np.float32)
    ori = np.ascontiguousarray(sample.orientations, dtype=np.float32)
    pos_a.Set(Vt.Vec3fArray.FromNumpy(pos), t)
    # GfQuath memory order is (i, j, k, real) == the simulation's (x, y, z, w).
    ori_a.Set(Vt.QuathArray.FromNumpy(ori.astype(np.float16)), t)
    vel_a.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(sample.velocities, dtype=np.float32)), t)
    degrees = np.degrees(np.asarray(sample.angular_velocities, dtype=np.float64)).astype(np.float32)
    angv_a.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(degrees)), t)
    if pos.shape[0]:
        extent = _instances_extent(pos, ori, np.asarray(static.scales, dtype=np.float32))
        ext_a.Set(Vt.Vec3fArray.FromNumpy(extent), t)


def define_camera(stage: Usd.Stage, meta: CacheMeta) -> dict[str, Usd.Attribute]:
    """Define ``/World/Camera`` (perspective, the shot's shutter) on ``stage``.

    Returns:
        Its per-frame attributes by name (:data:`CAMERA_ATTRS`), to receive time samples.
    """
    cam = UsdGeom.Camera.Define(stage, CAMERA_PATH)
    op = cam.AddTransformOp()
    cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    cam.CreateShutterOpenAttr(float(meta.shutter_open))
    cam.CreateShutterCloseAttr(float(meta.shutter_close))
    cam.CreateExposureAttr(float(meta.camera_exposure))
    return {"xformOp:transform": op.GetAttr(),
            "focalLength": cam.CreateFocalLengthAttr(),
            "horizontalAperture": cam.CreateHorizontalApertureAttr(),
            "verticalAperture": cam.CreateVerticalApertureAttr(),
            "horizontalApertureOffset": cam.CreateHorizontalApertureOffsetAttr(),
            "verticalApertureOffset": cam.CreateVerticalApertureOffsetAttr(),
            "clippingRange": cam.CreateClippingRangeAttr(),
            "focusDistance": cam.CreateFocusDistanceAttr(),
            "fStop": cam.CreateFStopAttr()}


def _author_camera_frame(attrs: dict[str, Usd.Attribute], cam: CameraSample) -> None:
    t = Usd.TimeCode(int(cam.frame))
    m = np.asarray(cam.camera_to_world, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise LeafpipeError(f"frame {cam.frame}: camera_to_world must be a finite 4x4 matrix")
    attrs["xformOp:transform"].Set(Gf.Matrix4d(m.T.tolist()), t)  # column- -> row-vector
    attrs["focalLength"].Set(float(cam.focal_length_mm), t)
    attrs["horizontalAperture"].Set(float(cam.horizontal_aperture_mm), t)
    attrs["verticalAperture"].Set(float(cam.vertical_aperture_mm), t)
    attrs["horizontalApertureOffset"].Set(float(cam.horizontal_offset_mm), t)
    attrs["verticalApertureOffset"].Set(float(cam.vertical_offset_mm), t)
    attrs["clippingRange"].Set(Gf.Vec2f(float(cam.clipping[0]), float(cam.clipping[1])), t)
    attrs["focusDistance"].Set(float(cam.focus_distance), t)
    attrs["fStop"].Set(float(cam.f_stop), t)


# ------------------------------------------------------------------------------------------------
# Checks
# ------------------------------------------------------------------------------------------------

def check_suffix(path: Path) -> None:
    """Refuse a layer path whose suffix is not one of :data:`LAYER_SUFFIXES`.

    Raises:
        InputError: naming the path and the known suffixes.
    """
    if path.suffix not in LAYER_SUFFIXES:
        raise InputError(f"{path}: unknown USD layer suffix {path.suffix!r} "
                         f"(expected one of {', '.join(LAYER_SUFFIXES)})")


def check_static(static: InstancerStatic) -> None:
    """Check the per-leaf arrays' shapes, prototype indices and id uniqueness.

    Raises:
        LeafpipeError: naming the offending field.
    """
    n = static.leaf_id.shape[0]
    shapes = {"leaf_id": (static.leaf_id, (n,)), "proto_index": (static.proto_index, (n,)),
              "scales": (static.scales, (n, 3)), "tint": (static.tint, (n, 3))}
    for name, (arr, shape) in shapes.items():
        if np.shape(arr) != shape:
            raise LeafpipeError(f"InstancerStatic.{name}: shape {np.shape(arr)}, expected {shape}")
    if not static.species:
        raise LeafpipeError("InstancerStatic.species: no prototypes")
    if n and (static.proto_index.min() < 0 or static.proto_index.max() >= len(static.species)):
        raise LeafpipeError("InstancerStatic.proto_index: values outside "
                            f"0..{len(static.species) - 1}")
    if len(np.unique(static.leaf_id)) != n:
        raise LeafpipeError("InstancerStatic.leaf_id: ids are not unique")


def _check_sample(sample: InstancerSample, static: InstancerStatic, last: int | None) -> int:
    frame = int(sample.frame)
    if last is not None and frame != last + 1:
        raise LeafpipeError(f"frame {frame} follows frame {last}: chunk frames must be consecutive")
    n = static.leaf_id.shape[0]
    for name, width in (("positions", 3), ("orientations", 4), ("velocities", 3),
                        ("angular_velocities", 3)):
        arr = getattr(sample, name)
        if np.shape(arr) != (n, width):
            raise LeafpipeError(f"frame {frame}: {name} has shape {np.shape(arr)}, "
                                f"expected {(n, width)}")
        if not np.all(np.isfinite(arr)):
            bad = int(np.flatnonzero(~np.all(np.isfinite(arr), axis=1))[0])
            raise LeafpipeError(f"frame {frame}: {name} of leaf {int(static.leaf_id[bad])} "
                                "is not finite")
    return frame


# ------------------------------------------------------------------------------------------------
# Layer plumbing
# ------------------------------------------------------------------------------------------------

def write_layer(path: Path, fill: Callable[[Sdf.Layer], None], *, streamed: bool) -> None:
    """Author a layer through ``fill(layer)`` at a temporary path, then move it to ``path``.

    The temporary path comes from :func:`leafpipe.atomic.atomic_output` (beside ``path``, same
    suffix, so the same file format); on any failure it is removed and ``path`` is untouched, and
    a failure of pxr's writing (a full disk...) is one line, ``cannot write PATH: REASON``.
    A layer of ``path`` already open in this process is reloaded to show the new file.

    Args:
        path: final layer path.
        fill: authors the layer's content.
        streamed: the layer lives at the temporary path while it is filled (``fill`` may save
            as it goes); otherwise it is filled in memory and exported once.
    """
    with atomic_output(path) as tmp:
        tmp.unlink(missing_ok=True)  # a leftover of an earlier writer of the same name
        try:
            _fill_at(tmp, path.stem, fill, streamed)
        except Tf.ErrorException as e:      # pxr's save or export (a full disk, an I/O error): one line
            raise LeafpipeError(f"cannot write {path}: {pxr_reason(e)}") from None
    stale = Sdf.Layer.Find(str(path))
    if stale is not None:
        stale.Reload(force=True)


def pxr_reason(e: Exception) -> str:
    """The first message of a pxr error (``Error in 'FN' at line N in file F : 'MESSAGE'``), e.g.
    ``No space left on device`` for ``'Error occurred writing file: No space left on device'``."""
    text = str(e).strip()
    m = re.search(r" : '(.*?)'\s*(?:\n|$)", text, flags=re.S)     # the message may hold a newline
    lines = [ln.strip() for ln in (m.group(1) if m else text).splitlines() if ln.strip()]
    reason = lines[0] if lines else type(e).__name__
    return reason.removeprefix("Error occurred writing file: ")


def _fill_at(tmp: Path, tag: str, fill: Callable[[Sdf.Layer], None], streamed: bool) -> None:
    """Fill a new layer and leave it complete at ``tmp``; the layer is released on return."""
    if streamed:
        layer = Sdf.Layer.CreateNew(str(tmp))
        if layer is None:
            raise LeafpipeError(f"{tmp}: cannot create layer")
        try:
            fill(layer)
            layer.Save()
        except BaseException:
            # A failed layer stays registered while its traceback lives: give the temporary
            # name back (in memory only; nothing is saved) so the next write of ``tmp`` can
            # create it again.
            layer.identifier = str(tmp.with_name(f"{tmp.stem}.failed-{uuid.uuid4().hex}"
                                                 f"{tmp.suffix}"))
            raise
    else:
        layer = Sdf.Layer.CreateAnonymous(tag)
        fill(layer)
        if not layer.Export(str(tmp)):
            raise LeafpipeError(f"{tmp}: cannot write layer")


def stamp_stage(stage: Usd.Stage, meta: CacheMeta) -> None:
    """Stage metadata of every cache layer: rates, Y up, metres, and the shot's leafpipe stamp."""
    fps = float(Fraction(meta.fps))
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    layer = stage.GetRootLayer()
    fraction = Fraction(meta.fps)
    layer.customLayerData = {"leafpipe": {
        "version": meta.leafpipe_version, "shot": meta.shot_name,
        "configHash": meta.config_hash, "commandLine": meta.command_line,
        "fps": f"{fraction.numerator}/{fraction.denominator}",
        "frameStart": int(meta.frame_start), "frameEnd": int(meta.frame_end)}}
    layer.comment = (f"leafpipe {meta.leafpipe_version} shot {meta.shot_name} "
                     f"config {meta.config_hash}: {meta.command_line}")


def prim_names(names: Iterable[str], what: str) -> list[str]:
    """Valid USD prim names of ``names`` (``Tf.MakeValidIdentifier``).

    Raises:
        InputError: two names give the same prim name (``what`` names the field).
    """
    names = list(names)
    out = [Tf.MakeValidIdentifier(str(n)) for n in names]
    dup = sorted({n for n in out if out.count(n) > 1})
    if dup:
        raise InputError(f"{what}: names {dup} are not unique as USD prim names "
                         f"(from {names})")
    return out


def anchored(asset: str) -> str:
    """Relative asset paths anchored to the layer (``./x``) rather than search paths."""
    asset = str(asset).replace(os.sep, "/")
    if os.path.isabs(asset) or asset.startswith(("./", "../")) or ":" in asset.split("/")[0]:
        return asset
    return "./" + asset
