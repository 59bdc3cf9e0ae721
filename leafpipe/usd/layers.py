"""USD leaf caches: per-chunk value-clip layers, a stitched shot root, validation and read-back.

Layout of one shot's cache (``out_dir``)::

    <shot>.usdc | <shot>.usda          root layer: stage metadata, prototypes, materials, camera,
                                       ground, set, sun, static per-leaf data, value-clip metadata
    clips/<shot>.leaves.####.usdc      one layer per farm chunk (#### = its first frame): time
                                       samples of /World/Leaves and /World/Camera
    clips/<shot>.manifest.usda         value-clip manifest (which attributes the clips animate)

Contracts (tested in ``tests/test_usdcache.py``):

* Units and axes: metres (``metersPerUnit = 1``), Y up, time codes are frame numbers,
  ``timeCodesPerSecond = framesPerSecond = float(fps)`` (24000/1001 -> 23.976...).
* Leaf local frame: the prototype is a unit quad in the XY plane, x in [-0.5, 0.5] along the leaf's
  width, y in [-0.5, 0.5] along its length, normal +Z; ``scales = (size_x, size_y, 1)``.
* Orientations: the simulation's quaternions are ``(x, y, z, w)``; ``GfQuath`` stores
  ``(i, j, k, real)`` in memory, i.e. the same order, so the array is handed to USD unchanged
  (as float16, ~5e-4 absolute error per component). ``Gf.Quath(real, i, j, k)`` is only the
  constructor's argument order.
* Angular velocities: radians/s in the simulation, degrees/s in USD (the schema's unit).
* Per-leaf tint: ``primvars:displayColor`` on the PointInstancer with interpolation ``vertex``,
  one value per instance (the PointInstancer's per-instance primvar convention).
* Time-sampled leaf data reaches the root through value clips authored with
  :class:`pxr.Usd.ClipsAPI` on ``/World/Leaves`` (identity time mapping, one clip per chunk, an
  explicit manifest). USD brackets time samples across clip boundaries, so sub-frame values
  (motion-blur shutter times) interpolate between the last frame of one chunk and the first of
  the next: the composed stage equals a single-chunk cache at every time.
* The camera is small: its samples are copied from the chunks into the root layer, so it
  interpolates across chunk boundaries. ``camera_to_world`` is column-vector (``p_w = M p_c``);
  USD matrices are row-vector, so the authored ``xformOp:transform`` is ``M.T``. Focal length
  and apertures are in mm (the DCC convention; only their ratio sets the projection).
* ``sun_direction`` points from the scene towards the sun (as in Mitsuba's ``sunsky``); a
  DistantLight emits along its local -Z, so its local +Z is aimed at ``sun_direction``.
* Writes are atomic: every layer is written to ``.<name>.tmp-<host>-<pid>-<n><suffix>`` in the target
  directory and moved into place with :func:`os.replace`; on any failure the temp file is removed
  and nothing appears at the final path.
"""

from __future__ import annotations

import itertools
import os
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdLux, UsdShade, UsdValidation, Vt

from leafpipe.atomic import temp_tag
from leafpipe.errors import InputError, LeafpipeError
from leafpipe.frames import format_frame_spec

WORLD_PATH = Sdf.Path("/World")
LEAVES_PATH = Sdf.Path("/World/Leaves")
CAMERA_PATH = Sdf.Path("/World/Camera")
PROTOTYPES_PATH = LEAVES_PATH.AppendChild("Prototypes")
LOOKS_PATH = Sdf.Path("/World/Looks")

LAYER_SUFFIXES = (".usd", ".usda", ".usdc")
ROOT_FORMATS = ("usdc", "usda")

#: Unit leaf quad (normal +Z, counter-clockwise seen from +Z) and its texture coordinates.
#: :func:`_instances_extent` relies on it spanning +-0.5 in x and y.
QUAD_POINTS = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]],
                       dtype=np.float32)
QUAD_ST = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=np.float32)

#: Camera attributes carried per frame (chunk layers -> copied into the root).
CAMERA_ATTRS = ("xformOp:transform", "focalLength", "horizontalAperture", "verticalAperture",
                "clippingRange", "focusDistance", "fStop")

_OPACITY_THRESHOLD = 0.5
_TMP_SERIAL = itertools.count()
_SUN_ANGLE_DEG = 0.53


# ------------------------------------------------------------------------------------------------
# Plain data between the simulation and this module
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class InstancerStatic:
    """Per-leaf data, constant over the shot (row ``i`` of every array is leaf ``leaf_id[i]``)."""

    leaf_id: np.ndarray        # (N,) uint32 stable ids -> ``ids`` (int64)
    proto_index: np.ndarray    # (N,) int32 index into ``species``
    scales: np.ndarray         # (N, 3) float32 (size_x, size_y, 1) in metres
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
    sun_intensity: float
    ground_size: float              # metres, side of the square ground plane
    ground_height: float            # metres, y of the ground plane
    set_meshes: list = field(default_factory=list)  # [(name, points (P,3), counts, indices)]
    leaf_textures: dict = field(default_factory=dict)  # species -> texture path (rel. root) | None


@dataclass(frozen=True)
class ClipInfo:
    """One chunk layer found on disk."""

    path: Path
    start: int
    end: int


# ------------------------------------------------------------------------------------------------
# Public API
# ------------------------------------------------------------------------------------------------

def clip_path(out_dir: str | os.PathLike, shot_name: str, chunk_start: int,
              suffix: str = ".usdc") -> Path:
    """The conventional path of a chunk layer: ``out_dir/clips/<shot>.leaves.####<suffix>``."""
    _check_suffix(Path(f"x{suffix}"))
    return Path(out_dir) / "clips" / f"{shot_name}.leaves.{chunk_start:04d}{suffix}"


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
    _check_suffix(path)
    _check_static(static)
    flush_each_frame = path.suffix != ".usda"

    def fill(layer: Sdf.Layer) -> None:
        stage = Usd.Stage.Open(layer)
        try:
            _stamp_stage(stage, meta)
            UsdGeom.Xform.Define(stage, WORLD_PATH)
            inst = UsdGeom.PointInstancer.Define(stage, LEAVES_PATH)
            attrs = (inst.CreatePositionsAttr(), inst.CreateOrientationsAttr(),
                     inst.CreateVelocitiesAttr(), inst.CreateAngularVelocitiesAttr(),
                     inst.CreateExtentAttr())
            cam_iter: Iterator[CameraSample] | None = iter(cameras) if cameras is not None else None
            cam_attrs = _define_camera(stage, meta) if cam_iter is not None else None
            first = last = None
            for sample in samples:
                frame = _check_sample(sample, static, last)
                _author_leaf_frame(attrs, sample, static)
                if cam_iter is not None:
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
            if first is None:
                raise LeafpipeError(f"{path.name}: no frames to write")
            if cam_iter is not None and next(cam_iter, None) is not None:
                raise LeafpipeError(f"{path.name}: more camera samples than leaf frames "
                                    f"(leaf frames {first}:{last})")
            stage.SetStartTimeCode(first)
            stage.SetEndTimeCode(last)
            data = dict(layer.customLayerData)
            data["leafpipe"] = dict(data["leafpipe"], chunkStart=first, chunkEnd=last,
                                    leafCount=int(static.leaf_id.shape[0]))
            layer.customLayerData = data
            layer.Save()
        finally:
            stage = None  # drop the stage before the layer is moved (also on error)

    _atomic_layer_write(path, fill, create_on_disk=True)
    return path


def write_root(path: str | os.PathLike, meta: CacheMeta, static: InstancerStatic,
               clip_dir: str | os.PathLike) -> Path:
    """Write the shot's root layer over the chunk layers found in ``clip_dir``, atomically.

    Checks the chunks first (see :func:`find_clips`), writes ``clip_dir/<shot>.manifest.usda``,
    then the root: stage metadata, ``/World/Leaves`` (prototypes, static per-leaf data, value
    clips), ``/World/Looks``, ``/World/Camera`` (when the chunks carry one), ``/World/Ground``,
    ``/World/Set/*`` and ``/World/Sun``.

    Args:
        path: root layer path; ``.usdc``/``.usd`` (binary) or ``.usda`` (text).
        meta: shot facts.
        static: per-leaf constants.
        clip_dir: folder holding ``<shot>.leaves.####.usd[ac]``.

    Returns:
        The root path.

    Raises:
        InputError: a missing, overlapping, incomplete or foreign chunk; bad set geometry; a
            zero sun direction; duplicate prototype or set names.
    """
    path = Path(path)
    _check_suffix(path)
    _check_meta(meta)
    _check_static(static)
    clips = find_clips(clip_dir, meta, static)
    clip_layers = [_open_fresh(c.path) for c in clips]

    manifest_path = Path(clip_dir) / f"{meta.shot_name}.manifest.usda"
    manifest = Usd.ClipsAPI.GenerateClipManifestFromLayers(clip_layers, LEAVES_PATH)

    def fill_manifest(layer: Sdf.Layer) -> None:
        layer.TransferContent(manifest)

    _atomic_layer_write(manifest_path, fill_manifest, create_on_disk=False)

    def fill_root(layer: Sdf.Layer) -> None:
        stage = Usd.Stage.Open(layer)
        try:
            _stamp_stage(stage, meta)
            UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
            UsdGeom.SetStageMetersPerUnit(stage, 1.0)
            stage.SetStartTimeCode(meta.frame_start)
            stage.SetEndTimeCode(meta.frame_end)
            world = UsdGeom.Xform.Define(stage, WORLD_PATH)
            stage.SetDefaultPrim(world.GetPrim())
            looks = _author_materials(stage, meta, static)
            _author_instancer(stage, static, looks)
            if any(_has_camera(cl) for cl in clip_layers):
                cam_attrs = _define_camera(stage, meta)
                _copy_camera_samples(layer, clip_layers, clips, cam_attrs, meta)
            _author_ground(stage, meta)
            _author_set(stage, meta)
            _author_sun(stage, meta)
        finally:
            stage = None
        # Clip metadata last, through Sdf: a live stage over the (anonymous) layer would try to
        # open the clips relative to nothing.
        _author_clips(layer, path.parent, clips, manifest_path)

    _atomic_layer_write(path, fill_root, create_on_disk=False)
    return path


def stitch(out_dir: str | os.PathLike, meta: CacheMeta, static: InstancerStatic,
           root_format: str = "usdc") -> Path:
    """Stitch ``out_dir/clips/<shot>.leaves.*`` into the root ``out_dir/<shot>.<root_format>``.

    Raises:
        InputError: unknown ``root_format`` (lists the known ones), or any chunk problem
            reported by :func:`find_clips` (a gap names the missing frames).
    """
    if root_format not in ROOT_FORMATS:
        raise InputError(f"unknown USD root format {root_format!r} "
                         f"(expected one of {', '.join(ROOT_FORMATS)})")
    out_dir = Path(out_dir)
    return write_root(out_dir / f"{meta.shot_name}.{root_format}", meta, static, out_dir / "clips")


def find_clips(clip_dir: str | os.PathLike, meta: CacheMeta,
               static: InstancerStatic | None = None) -> list[ClipInfo]:
    """The shot's chunk layers in ``clip_dir``, sorted, checked to tile the shot exactly.

    Every frame of ``meta.frame_start..frame_end`` must be in exactly one chunk, every chunk must
    hold a ``positions`` sample at each of its frames, and carry this shot's config hash (and
    leaf count when ``static`` is given).

    Raises:
        InputError: no chunks; missing frames (named as a frame spec); overlapping chunks;
            frames outside the shot; a chunk without time-code range, with missing samples or
            from another config.
    """
    clip_dir = Path(clip_dir)
    pattern = re.compile(rf"^{re.escape(meta.shot_name)}\.leaves\.-?\d+\.usd[ac]?$")
    files = sorted(p for p in clip_dir.glob(f"{glob_escape(meta.shot_name)}.leaves.*")
                   if pattern.match(p.name)) if clip_dir.is_dir() else []
    shot_spec = f"{meta.frame_start}:{meta.frame_end}"
    if not files:
        raise InputError(f"{clip_dir}: no clip layers {meta.shot_name}.leaves.####.usd[ac] "
                         f"(expected chunks covering frames {shot_spec})")
    clips: list[ClipInfo] = []
    for f in files:
        layer = _open_fresh(f)
        if not (layer.HasStartTimeCode() and layer.HasEndTimeCode()):
            raise InputError(f"{f}: not a leafpipe clip layer (no startTimeCode/endTimeCode)")
        start, end = int(layer.startTimeCode), int(layer.endTimeCode)
        info = dict(layer.customLayerData).get("leafpipe", {})
        if info.get("configHash") != meta.config_hash:
            raise InputError(f"{f}: written for config {info.get('configHash')!r}, the shot's is "
                             f"{meta.config_hash!r} (stale chunk; re-run it)")
        if static is not None and info.get("leafCount") != int(static.leaf_id.shape[0]):
            raise InputError(f"{f}: holds {info.get('leafCount')} leaves, the shot has "
                             f"{static.leaf_id.shape[0]}")
        times = layer.ListTimeSamplesForPath(LEAVES_PATH.AppendProperty("positions"))
        have = {int(t) for t in times if float(t).is_integer()}
        lacking = [fr for fr in range(start, end + 1) if fr not in have]
        if lacking:
            raise InputError(f"{f}: no leaf samples for frames {format_frame_spec(lacking)} "
                             f"of its range {start}:{end}")
        clips.append(ClipInfo(f, start, end))
    clips.sort(key=lambda c: (c.start, c.end))

    outside = [c for c in clips if c.start < meta.frame_start or c.end > meta.frame_end]
    if outside:
        c = outside[0]
        raise InputError(f"{c.path}: frames {c.start}:{c.end} are outside the shot's range "
                         f"{shot_spec}")
    for a, b in zip(clips, clips[1:]):
        if b.start <= a.end:
            both = format_frame_spec(list(range(b.start, min(a.end, b.end) + 1)))
            raise InputError(f"overlapping clips: {a.path.name} ({a.start}:{a.end}) and "
                             f"{b.path.name} ({b.start}:{b.end}) both hold frames {both}")
    covered = {fr for c in clips for fr in range(c.start, c.end + 1)}
    missing = [fr for fr in range(meta.frame_start, meta.frame_end + 1) if fr not in covered]
    if missing:
        raise InputError(f"{clip_dir}: missing clips for frames {format_frame_spec(missing)} of "
                         f"shot {meta.shot_name} ({shot_spec}); found "
                         f"{', '.join(f'{c.start}:{c.end}' for c in clips)}")
    return clips


def validate(path: str | os.PathLike) -> list[str]:
    """Run every registered UsdValidation validator on the composed stage at ``path``.

    Returns:
        One line per error or warning (``"Error validator: message @ site"``); empty = clean.
    """
    stage = Usd.Stage.Open(str(path))
    if stage is None:
        return [f"{path}: cannot be opened as a USD stage"]
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    ctx = UsdValidation.ValidationContext(list(validators))
    out = []
    for err in ctx.Validate(stage):
        if err.HasNoError() or err.GetType() == UsdValidation.ValidationErrorType.Info:
            continue
        sites = ", ".join(str(s.GetPrim().GetPath()) if s.IsPrim() else
                          str(s.GetProperty().GetPath()) if s.IsProperty() else "stage"
                          for s in err.GetSites())
        out.append(f"{err.GetType().displayName} {err.GetIdentifier()}: {err.GetMessage()}"
                   + (f" @ {sites}" if sites else ""))
    return out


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


def glob_escape(text: str) -> str:
    """Escape glob metacharacters in a literal file-name part."""
    return re.sub(r"([\[\]*?])", r"[\1]", text)


# ------------------------------------------------------------------------------------------------
# Checks
# ------------------------------------------------------------------------------------------------

def _check_suffix(path: Path) -> None:
    if path.suffix not in LAYER_SUFFIXES:
        raise InputError(f"{path}: unknown USD layer suffix {path.suffix!r} "
                         f"(expected one of {', '.join(LAYER_SUFFIXES)})")


def _check_static(static: InstancerStatic) -> None:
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


def _check_meta(meta: CacheMeta) -> None:
    if meta.frame_end < meta.frame_start:
        raise InputError(f"shot {meta.shot_name}: frame_end {meta.frame_end} is before "
                         f"frame_start {meta.frame_start}")
    if Fraction(meta.fps) <= 0:
        raise InputError(f"shot {meta.shot_name}: fps must be positive (got {meta.fps})")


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

def _atomic_layer_write(path: Path, fill, *, create_on_disk: bool) -> None:
    """Author a layer through ``fill(layer)`` at a temp name, then move it to ``path``.

    ``create_on_disk``: the layer lives at the temp path while it is filled (streamed saves);
    otherwise it is filled in memory and exported once.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    # Unique per call: a failed write's layer may stay registered while its traceback lives.
    tmp = path.with_name(f".{path.stem}.tmp-{temp_tag()}-{next(_TMP_SERIAL)}{path.suffix}")
    layer = None
    try:
        tmp.unlink(missing_ok=True)
        if create_on_disk:
            layer = Sdf.Layer.CreateNew(str(tmp))
            if layer is None:
                raise LeafpipeError(f"{tmp}: cannot create layer")
            fill(layer)
            layer.Save()
        else:
            layer = Sdf.Layer.CreateAnonymous(path.stem)
            fill(layer)
            if not layer.Export(str(tmp)):
                raise LeafpipeError(f"{tmp}: cannot write layer")
        layer = None
        os.replace(tmp, path)
    except BaseException:
        layer = None
        tmp.unlink(missing_ok=True)
        raise
    stale = Sdf.Layer.Find(str(path))
    if stale is not None:  # a layer of this path is open in this process: show it the new file
        stale.Reload(force=True)


def _open_fresh(path: Path) -> Sdf.Layer:
    layer = Sdf.Layer.FindOrOpen(str(path))
    if layer is None:
        raise InputError(f"{path}: cannot be read as a USD layer")
    return layer


def _stamp_stage(stage: Usd.Stage, meta: CacheMeta) -> None:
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


def _open_instancer(root_path) -> tuple[Usd.Stage, UsdGeom.PointInstancer]:
    stage = Usd.Stage.Open(str(root_path))
    if stage is None:
        raise InputError(f"{root_path}: cannot be opened as a USD stage")
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath(LEAVES_PATH))
    if not inst:
        raise InputError(f"{root_path}: no PointInstancer at {LEAVES_PATH}")
    return stage, inst


# ------------------------------------------------------------------------------------------------
# Per-frame authoring
# ------------------------------------------------------------------------------------------------

def _instances_extent(positions: np.ndarray, orientations: np.ndarray,
                      scales: np.ndarray) -> np.ndarray:
    """Axis-aligned bounds of all instanced leaf quads, (2, 3) float32.

    Uses the stored float16 orientations, as ``UsdGeomPointInstancer.ComputeExtentAtTime`` does.
    The quad spans +-0.5 along local x and y, so an instance's half-widths per world axis are
    ``0.5 * (|R e_x| * size_x + |R e_y| * size_y)``: exact, without forming the 4 corners.
    """
    q = orientations.astype(np.float16).astype(np.float32)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    col_x = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], axis=1)
    col_y = np.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], axis=1)
    half = 0.5 * (np.abs(col_x) * np.abs(scales[:, 0:1]) + np.abs(col_y) * np.abs(scales[:, 1:2]))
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


def _define_camera(stage: Usd.Stage, meta: CacheMeta) -> dict[str, Usd.Attribute]:
    cam = UsdGeom.Camera.Define(stage, CAMERA_PATH)
    op = cam.AddTransformOp()
    cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    cam.CreateShutterOpenAttr(float(meta.shutter_open))
    cam.CreateShutterCloseAttr(float(meta.shutter_close))
    return {"xformOp:transform": op.GetAttr(),
            "focalLength": cam.CreateFocalLengthAttr(),
            "horizontalAperture": cam.CreateHorizontalApertureAttr(),
            "verticalAperture": cam.CreateVerticalApertureAttr(),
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
    attrs["clippingRange"].Set(Gf.Vec2f(float(cam.clipping[0]), float(cam.clipping[1])), t)
    attrs["focusDistance"].Set(float(cam.focus_distance), t)
    attrs["fStop"].Set(float(cam.f_stop), t)


# ------------------------------------------------------------------------------------------------
# Root authoring
# ------------------------------------------------------------------------------------------------

def _prim_names(names: Iterable[str], what: str) -> list[str]:
    out = [Tf.MakeValidIdentifier(str(n)) for n in names]
    dup = sorted({n for n in out if out.count(n) > 1})
    if dup:
        raise InputError(f"{what}: names {dup} are not unique as USD prim names "
                         f"(from {list(names)})")
    return out


def _anchored(asset: str) -> str:
    """Relative asset paths anchored to the layer (``./x``) rather than search paths."""
    asset = str(asset).replace(os.sep, "/")
    if os.path.isabs(asset) or asset.startswith(("./", "../")) or ":" in asset.split("/")[0]:
        return asset
    return "./" + asset


def _author_materials(stage: Usd.Stage, meta: CacheMeta,
                      static: InstancerStatic) -> dict[str, UsdShade.Material]:
    """One UsdPreviewSurface material per species: texture colour + alpha cut-out when the
    species has a texture, else the per-instance tint (``displayColor``)."""
    UsdGeom.Scope.Define(stage, LOOKS_PATH)
    looks = {}
    for species, name in zip(static.species, _prim_names(static.species, "species")):
        mat = UsdShade.Material.Define(stage, LOOKS_PATH.AppendChild(name))
        surf = UsdShade.Shader.Define(stage, mat.GetPath().AppendChild("PreviewSurface"))
        surf.CreateIdAttr("UsdPreviewSurface")
        surf.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.6)
        surf.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(0)
        diffuse = surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
        texture = (meta.leaf_textures or {}).get(species)
        if texture:
            st = UsdShade.Shader.Define(stage, mat.GetPath().AppendChild("stReader"))
            st.CreateIdAttr("UsdPrimvarReader_float2")
            st.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
            st_out = st.CreateOutput("result", Sdf.ValueTypeNames.Float2)
            tex = UsdShade.Shader.Define(stage, mat.GetPath().AppendChild("leafTexture"))
            tex.CreateIdAttr("UsdUVTexture")
            tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(_anchored(texture)))
            tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
            tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
            tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("clamp")
            tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st_out)
            diffuse.ConnectToSource(tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))
            surf.CreateInput("opacity", Sdf.ValueTypeNames.Float).ConnectToSource(
                tex.CreateOutput("a", Sdf.ValueTypeNames.Float))
            surf.CreateInput("opacityThreshold", Sdf.ValueTypeNames.Float).Set(_OPACITY_THRESHOLD)
        else:
            tint = UsdShade.Shader.Define(stage, mat.GetPath().AppendChild("tintReader"))
            tint.CreateIdAttr("UsdPrimvarReader_float3")
            tint.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayColor")
            tint.CreateInput("fallback", Sdf.ValueTypeNames.Float3).Set(Gf.Vec3f(0.3, 0.5, 0.1))
            diffuse.ConnectToSource(tint.CreateOutput("result", Sdf.ValueTypeNames.Float3))
        mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
        looks[species] = mat
    return looks


def _author_instancer(stage: Usd.Stage, static: InstancerStatic,
                      looks: dict[str, UsdShade.Material]) -> UsdGeom.PointInstancer:
    inst = UsdGeom.PointInstancer.Define(stage, LEAVES_PATH)
    UsdGeom.Scope.Define(stage, PROTOTYPES_PATH)
    targets = []
    for species, name in zip(static.species, _prim_names(static.species, "species")):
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


def _author_clips(layer: Sdf.Layer, root_dir: Path, clips: list[ClipInfo],
                  manifest_path: Path) -> None:
    """Clip set ``default`` on /World/Leaves: one clip per chunk, active from its first frame,
    identity time mapping, explicit manifest (the same fields ``Usd.ClipsAPI`` writes)."""
    def rel(p: Path) -> str:
        return _anchored(os.path.relpath(p.resolve(), root_dir.resolve()))

    knots = sorted({float(t) for c in clips for t in (c.start, c.end)})
    clip_set = {
        "assetPaths": Sdf.AssetPathArray([Sdf.AssetPath(rel(c.path)) for c in clips]),
        "primPath": str(LEAVES_PATH),
        "active": Vt.Vec2dArray([Gf.Vec2d(c.start, i) for i, c in enumerate(clips)]),
        "times": Vt.Vec2dArray([Gf.Vec2d(t, t) for t in knots]),
        "manifestAssetPath": Sdf.AssetPath(rel(manifest_path)),
        "interpolateMissingClipValues": False,
    }
    layer.GetPrimAtPath(LEAVES_PATH).SetInfo("clips", {"default": clip_set})


def _has_camera(layer: Sdf.Layer) -> bool:
    return bool(layer.ListTimeSamplesForPath(CAMERA_PATH.AppendProperty("xformOp:transform")))


def _copy_camera_samples(root: Sdf.Layer, clip_layers: list[Sdf.Layer], clips: list[ClipInfo],
                         attrs: dict[str, Usd.Attribute], meta: CacheMeta) -> None:
    lacking = []
    for layer, clip in zip(clip_layers, clips):
        have = set()
        for name in CAMERA_ATTRS:
            prop = CAMERA_PATH.AppendProperty(name)
            for t in layer.ListTimeSamplesForPath(prop):
                root.SetTimeSample(attrs[name].GetPath(), t, layer.QueryTimeSample(prop, t))
                if name == "xformOp:transform":
                    have.add(int(t))
        lacking += [f for f in range(clip.start, clip.end + 1) if f not in have]
    if lacking:
        raise InputError(f"shot {meta.shot_name}: camera samples missing for frames "
                         f"{format_frame_spec(lacking)} (chunks written without cameras)")


def _mesh_extent(points: np.ndarray) -> Vt.Vec3fArray:
    lo, hi = points.min(axis=0), points.max(axis=0)
    return Vt.Vec3fArray([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))])


def _author_ground(stage: Usd.Stage, meta: CacheMeta) -> None:
    h, s = float(meta.ground_height), 0.5 * float(meta.ground_size)
    if s <= 0:
        return
    # Counter-clockwise seen from +Y: the right-handed normal is +Y.
    pts = np.array([[-s, h, -s], [-s, h, s], [s, h, s], [s, h, -s]], dtype=np.float32)
    mesh = UsdGeom.Mesh.Define(stage, "/World/Ground")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([4]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2, 3]))
    mesh.CreateExtentAttr(_mesh_extent(pts))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.18, 0.16, 0.12)]))


def _author_set(stage: Usd.Stage, meta: CacheMeta) -> None:
    if not meta.set_meshes:
        return
    UsdGeom.Xform.Define(stage, "/World/Set")
    names = _prim_names([m[0] for m in meta.set_meshes], "set_meshes")
    for prim_name, (name, points, counts, indices) in zip(names, meta.set_meshes):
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


def _author_sun(stage: Usd.Stage, meta: CacheMeta) -> None:
    d = np.asarray(meta.sun_direction, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
        raise InputError(f"sun_direction must be a non-zero 3-vector (got {list(d.ravel())})")
    d /= np.linalg.norm(d)
    sun = UsdLux.DistantLight.Define(stage, "/World/Sun")
    sun.CreateIntensityAttr(float(meta.sun_intensity))
    sun.CreateAngleAttr(_SUN_ANGLE_DEG)
    # The light travels along local -Z: aim local +Z at the sun.
    rot = Gf.Rotation(Gf.Vec3d(0.0, 0.0, 1.0), Gf.Vec3d(*d))
    sun.AddOrientOp().Set(Gf.Quatf(rot.GetQuat()))
