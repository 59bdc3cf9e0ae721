"""The shot's root layer over its chunk layers: finding and checking the clips, the value-clip
metadata and manifest, the camera copied from the chunks, and the shot's static prims
(prototypes, materials, per-leaf constants, ground, set, sun, sky dome).

The look (what Karma / Storm need to render the cache like leafpipe's frame):

* Colours are linear Rec.709 (USD's default ``lin_rec709_scene``, stamped on ``/World`` with
  ``ColorSpaceAPI``), converted from the shot's sRGB values as the render converts them.
* Leaves: ``UsdPreviewSurface`` whose ``diffuseColor`` is the per-leaf tint, read by a
  ``UsdPrimvarReader_float3`` from the instancer's per-instance ``primvars:displayColor``; its
  ``opacity`` is the leaf texture's alpha (the atlas silhouette) with ``opacityThreshold`` 0.5, a
  cut-out. The render multiplies the tint by the atlas' grey vein detail; UsdPreviewSurface has no
  multiply node, and ``UsdUVTexture.inputs:scale`` (the only multiplier it has) is declared
  ``connectability = "interfaceOnly"`` in usdShaders' ``shaderDefs.usda`` (MaterialX's
  ``ND_UsdUVTexture`` makes it ``uniform``; Storm reads it as a constant parameter): it cannot take
  a per-instance primvar reader, so a connected ``scale`` would render white in Storm. The tint
  alone is therefore the diffuse colour: the hue of every leaf is right everywhere, the veins are
  not drawn (the texture's grey RGB stays in the file for a MaterialX graph). Known differences
  from the render: the detail map averages 0.85 over a leaf, so USD leaves are ~0.23 EV brighter;
  UsdPreviewSurface has no diffuse transmission (the render's ``LEAF_DIFF_TRANS``), so backlit leaves do not glow.
* Leaves of a species with texture files (``leaves.species[].textures``, see
  :mod:`leafpipe.scene.leaftextures`): the material references the shot's own files (relative to
  the root's folder): ``diffuseColor`` is the albedo (``sourceColorSpace`` sRGB for a PNG, raw for
  an EXR) scaled by the species' mean tint (white by default, then no ``scale``), as the render's
  tint x albedo less the per-leaf +-15 % variation; ``opacity`` is the opacity file's ``r``, else
  the albedo's ``a``, else the procedural alpha. The translucency map has no UsdPreviewSurface input.
* Ground and set pieces (trunks included): ``displayColor`` and a bound ``UsdPreviewSurface``
  (roughness 1) of their albedo.
* Lights (:mod:`leafpipe.scene.lighting` for the units): ``/World/Sun``, a normalized
  ``DistantLight`` of the sun's illuminance in lux, angle 0.53 deg; ``/World/Sky``, a ``DomeLight``
  (uniform, of the sky's luminance in nits, or textured with the lat-long environment map).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdLux, UsdShade, Vt

from leafpipe.errors import InputError
from leafpipe.frames import format_frame_spec
from leafpipe.scene.materials import LEAF_ROUGHNESS
from leafpipe.usd.layers import (CAMERA_ATTRS, CAMERA_PATH, LEAVES_PATH, WORLD_PATH, CacheMeta,
                                 InstancerStatic, check_static, check_suffix, define_camera,
                                 open_layer, stamp_stage, write_layer)

PROTOTYPES_PATH = LEAVES_PATH.AppendChild("Prototypes")
LOOKS_PATH = Sdf.Path("/World/Looks")

ROOT_FORMATS = ("usdc", "usda")

#: Unit leaf quad in the simulation's leaf frame (:mod:`leafpipe.sim.quads`): width along x,
#: normal +Y, stem (v = 0) at z = +0.5 and tip (v = 1) at z = -0.5 (the length runs along -z),
#: counter-clockwise seen from +Y; with ``scales = (size_x, 1, size_y)`` an instance is exactly the
#: render's quad. The chunk layers' extents (``leafpipe.usd.layers._instances_extent``) rely on it
#: spanning +-0.5 in x and z.
QUAD_POINTS = np.array([[-0.5, 0.0, 0.5], [0.5, 0.0, 0.5], [0.5, 0.0, -0.5], [-0.5, 0.0, -0.5]],
                       dtype=np.float32)
QUAD_ST = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=np.float32)

_OPACITY_THRESHOLD = 0.5
_SUN_ANGLE_DEG = 0.53
_FALLBACK_TINT = (0.3, 0.5, 0.1)


@dataclass(frozen=True)
class ClipInfo:
    """One chunk layer found on disk: its frames and the config it was written for."""

    path: Path
    start: int
    end: int
    config_hash: str | None = None


# ------------------------------------------------------------------------------------------------
# Public API
# ------------------------------------------------------------------------------------------------

def stitch(out_dir: str | os.PathLike, meta: CacheMeta, static: InstancerStatic,
           root_format: str = "usdc", frames: Sequence[int] | None = None) -> Path:
    """Stitch ``out_dir/clips/<shot>.leaves.*`` into the root ``out_dir/<shot>.<root_format>``,
    covering exactly ``frames`` (default: the whole shot).

    Raises:
        InputError: unknown ``root_format`` (lists the known ones), or any chunk problem
            reported by :func:`find_clips` (a gap names the missing frames).
    """
    if root_format not in ROOT_FORMATS:
        raise InputError(f"unknown USD root format {root_format!r} "
                         f"(expected one of {', '.join(ROOT_FORMATS)})")
    out_dir = Path(out_dir)
    return write_root(out_dir / f"{meta.shot_name}.{root_format}", meta, static, out_dir / "clips", frames)


def write_root(path: str | os.PathLike, meta: CacheMeta, static: InstancerStatic,
               clip_dir: str | os.PathLike, frames: Sequence[int] | None = None) -> Path:
    """Write the shot's root layer over the chunk layers found in ``clip_dir``, atomically.

    Checks the chunks first (see :func:`find_clips`), writes ``clip_dir/<shot>.manifest.usda``,
    then the root: stage metadata, ``/World/Leaves`` (prototypes, static per-leaf data, value
    clips), ``/World/Looks``, ``/World/Camera`` (when the chunks carry one), ``/World/Ground``,
    ``/World/Set/*``, ``/World/Sun`` (when the sun has an intensity) and ``/World/Sky`` (when the
    dome has one).

    Args:
        path: root layer path; ``.usdc``/``.usd`` (binary) or ``.usda`` (text).
        meta: shot facts.
        static: per-leaf constants.
        clip_dir: folder holding ``<shot>.leaves.####.usd[ac]``.
        frames: the frames the root covers (its start/end time codes are their first and last);
            default: the whole shot.

    Returns:
        The root path.

    Raises:
        InputError: a missing, overlapping, incomplete or foreign chunk; bad set geometry; a
            zero sun direction; duplicate prototype or set names.
    """
    path = Path(path)
    check_suffix(path)
    _check_meta(meta)
    check_static(static)
    frames = _frames_of(meta, frames)
    clips = find_clips(clip_dir, meta, static, frames)
    clip_layers = [open_layer(c.path) for c in clips]
    meta = dataclasses.replace(meta, frame_start=frames[0], frame_end=frames[-1])   # the root's range

    manifest_path = Path(clip_dir) / f"{meta.shot_name}.manifest.usda"
    manifest = Usd.ClipsAPI.GenerateClipManifestFromLayers(clip_layers, LEAVES_PATH)
    write_layer(manifest_path, lambda layer: layer.TransferContent(manifest), streamed=False)

    def fill_root(layer: Sdf.Layer) -> None:
        _fill_root(layer, meta, static, clips, clip_layers, path.parent)
        record_clips(layer, path.parent, clips)
        # Clip metadata last, through Sdf: a live stage over the (anonymous) layer would try to
        # open the clips relative to nothing.
        _author_clips(layer, path.parent, clips, manifest_path)

    write_layer(path, fill_root, streamed=False)
    return path


def find_clips(clip_dir: str | os.PathLike, meta: CacheMeta,
               static: InstancerStatic | None = None, frames: Sequence[int] | None = None) -> list[ClipInfo]:
    """The shot's chunk layers in ``clip_dir`` that hold ``frames`` (default: the whole shot),
    sorted, checked to tile them exactly.

    Every frame asked for must be in exactly one chunk, every chunk must hold a ``positions`` sample
    at each of its frames and carry this shot's config hash (and leaf count when ``static`` is
    given). Chunks wholly outside the frames are not looked at.

    Raises:
        InputError: no chunks; missing frames (named as a frame spec); overlapping chunks;
            frames outside the shot; chunks of another config among those asked for (named);
            a chunk without time-code range or with missing samples.
    """
    clip_dir = Path(clip_dir)
    frames = _frames_of(meta, frames)
    pattern = re.compile(rf"^{re.escape(meta.shot_name)}\.leaves\.-?\d+\.usd[ac]?$")
    files = sorted(p for p in clip_dir.glob(f"{glob_escape(meta.shot_name)}.leaves.*")
                   if pattern.match(p.name)) if clip_dir.is_dir() else []
    if not files:
        raise InputError(f"{clip_dir}: no clip layers {meta.shot_name}.leaves.####.usd[ac] "
                         f"(expected chunks covering frames {format_frame_spec(frames)})")
    found = [_clip_header(f) for f in files]
    clips = sorted((c for c in found if c.end >= frames[0] and c.start <= frames[-1]),
                   key=lambda c: (c.start, c.end))
    _check_config(clip_dir, clips, meta)
    for c in clips:
        _check_clip(c, static)
    _check_tiling(clip_dir, clips, meta, frames)
    return clips


def record_clips(layer: Sdf.Layer, root_dir: Path, clips: list[ClipInfo]) -> None:
    """Stamp the root with what it was stitched from: each clip layer's path (relative to the
    root), frames and sha256, so a root over since-rewritten layers is recognised
    (:func:`leafpipe.usd.read.check_root`)."""
    data = dict(layer.customLayerData)
    stamp = dict(data.get("leafpipe", {}))
    stamp["clips"] = {os.path.relpath(c.path.resolve(), root_dir.resolve()):
                      {"start": c.start, "end": c.end, "sha256": file_sha256(c.path)} for c in clips}
    data["leafpipe"] = stamp
    layer.customLayerData = data


def file_sha256(path: Path) -> str:
    """sha256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _frames_of(meta: CacheMeta, frames: Sequence[int] | None) -> list[int]:
    out = sorted({int(f) for f in frames}) if frames else list(range(meta.frame_start, meta.frame_end + 1))
    if not out:
        raise InputError(f"shot {meta.shot_name}: no frames to stitch")
    return out


def glob_escape(text: str) -> str:
    """Escape glob metacharacters in a literal file-name part."""
    return re.sub(r"([\[\]*?])", r"[\1]", text)


# ------------------------------------------------------------------------------------------------
# Checks
# ------------------------------------------------------------------------------------------------

def _check_meta(meta: CacheMeta) -> None:
    if meta.frame_end < meta.frame_start:
        raise InputError(f"shot {meta.shot_name}: frame_end {meta.frame_end} is before "
                         f"frame_start {meta.frame_start}")
    if Fraction(meta.fps) <= 0:
        raise InputError(f"shot {meta.shot_name}: fps must be positive (got {meta.fps})")


def _clip_header(f: Path) -> ClipInfo:
    """A chunk layer's frame range and config hash (its metadata only)."""
    layer = open_layer(f)
    if not (layer.HasStartTimeCode() and layer.HasEndTimeCode()):
        raise InputError(f"{f}: not a leafpipe clip layer (no startTimeCode/endTimeCode)")
    info = dict(layer.customLayerData).get("leafpipe", {})
    return ClipInfo(f, int(layer.startTimeCode), int(layer.endTimeCode), info.get("configHash"))


def _check_config(clip_dir: Path, clips: list[ClipInfo], meta: CacheMeta) -> None:
    """Chunks of another config of the same shot among those asked for are an error naming them."""
    foreign = [c for c in clips if c.config_hash != meta.config_hash]
    if foreign:
        names = ", ".join(f"{c.path.name} ({c.start}:{c.end})" for c in foreign)
        raise InputError(f"{clip_dir}: clip layers of another config of shot {meta.shot_name} hold frames "
                         f"asked for: {names} (written for config {str(foreign[0].config_hash)[:12]}, the "
                         f"shot's is {meta.config_hash[:12]}); re-run `leafpipe cache` for those frames "
                         "(it replaces them) or remove them")


def _check_clip(clip: ClipInfo, static: InstancerStatic | None) -> None:
    """A chunk's leaf count and a leaf sample at each of its frames."""
    layer = open_layer(clip.path)
    info = dict(layer.customLayerData).get("leafpipe", {})
    if static is not None and info.get("leafCount") != int(static.leaf_id.shape[0]):
        raise InputError(f"{clip.path}: holds {info.get('leafCount')} leaves, the shot has "
                         f"{static.leaf_id.shape[0]}")
    times = layer.ListTimeSamplesForPath(LEAVES_PATH.AppendProperty("positions"))
    have = {int(t) for t in times if float(t).is_integer()}
    lacking = [fr for fr in range(clip.start, clip.end + 1) if fr not in have]
    if lacking:
        raise InputError(f"{clip.path}: no leaf samples for frames {format_frame_spec(lacking)} "
                         f"of its range {clip.start}:{clip.end}")


def _check_tiling(clip_dir: Path, clips: list[ClipInfo], meta: CacheMeta, frames: list[int]) -> None:
    """The sorted ``clips`` hold every one of ``frames`` once, and nothing outside the shot."""
    shot_spec = f"{meta.frame_start}:{meta.frame_end}"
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
    missing = [fr for fr in frames if fr not in covered]
    if missing:
        raise InputError(f"{clip_dir}: missing clips for frames {format_frame_spec(missing)} of "
                         f"shot {meta.shot_name} (stitching {format_frame_spec(frames)}); found "
                         f"{', '.join(f'{c.start}:{c.end}' for c in clips) or 'none there'}")


# ------------------------------------------------------------------------------------------------
# Root authoring
# ------------------------------------------------------------------------------------------------

def _fill_root(layer: Sdf.Layer, meta: CacheMeta, static: InstancerStatic,
               clips: list[ClipInfo], clip_layers: list[Sdf.Layer], root_dir: Path) -> None:
    """Everything of the root but the clip metadata, through a stage over ``layer``."""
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
        looks = _author_materials(stage, meta, static, root_dir)
        _author_instancer(stage, static, looks)
        if any(_has_camera(cl) for cl in clip_layers):
            cam_attrs = define_camera(stage, meta)
            _copy_camera_samples(layer, clip_layers, clips, cam_attrs, meta)
        _author_ground(stage, meta)
        _author_set(stage, meta)
        _author_sun(stage, meta)
        _author_dome(stage, meta, root_dir)
    finally:
        stage = None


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


def _author_materials(stage: Usd.Stage, meta: CacheMeta, static: InstancerStatic,
                      root_dir: Path) -> dict[str, UsdShade.Material]:
    """One UsdPreviewSurface material per species: diffuse colour from the per-instance tint
    (``displayColor``), opacity cut-out from the species texture's alpha when it has one; a species
    with texture files (``meta.leaf_looks``) reads them instead (:func:`_file_look`)."""
    UsdGeom.Scope.Define(stage, LOOKS_PATH)
    looks = {}
    for species, name in zip(static.species, _prim_names(static.species, "species")):
        mat, surf = _preview_material(stage, LOOKS_PATH.AppendChild(name), LEAF_ROUGHNESS)
        look = (meta.leaf_looks or {}).get(species) or {}
        if not look.get("albedo"):
            _tint_network(stage, mat, surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f))
        texture = (meta.leaf_textures or {}).get(species)
        if look:
            _file_look(stage, mat, surf, look, texture, root_dir)
        elif texture:
            _opacity_network(stage, mat, surf, texture)
        looks[species] = mat
    return looks


def _file_look(stage: Usd.Stage, mat: UsdShade.Material, surf: UsdShade.Shader, look: dict,
               texture: str | None, root_dir: Path) -> None:
    """The shot's own leaf files, referenced relative to the root's folder (as the dome's map).

    ``diffuseColor`` is the albedo file (PNG: sRGB, EXR: raw) times the species' mean tint through
    ``inputs:scale`` (a constant: UsdPreviewSurface cannot multiply by the per-leaf primvar, so the
    per-leaf +-15 % variation is not drawn); ``opacity`` is the opacity file's red channel, else the
    albedo's alpha, else the procedural ``texture``'s alpha."""
    def rel(path: str) -> str:
        return _anchored(os.path.relpath(Path(path).resolve(), root_dir.resolve()))

    diffuse = surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    albedo = None
    if look.get("albedo"):
        srgb = Path(look["albedo"]).suffix.lower() == ".png"
        albedo = _uv_texture(stage, mat, "albedoTexture", rel(look["albedo"]), "sRGB" if srgb else "raw")
        tint = tuple(float(x) for x in look.get("tint", (1.0, 1.0, 1.0)))
        if any(abs(x - 1.0) > 1e-6 for x in tint):
            albedo.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*tint, 1.0))
        diffuse.ConnectToSource(albedo.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))
    if look.get("opacity"):
        src, channel = _uv_texture(stage, mat, "opacityTexture", rel(look["opacity"]), "raw"), "r"
    elif albedo is not None and look.get("alpha"):
        src, channel = albedo, "a"
    elif texture:
        _opacity_network(stage, mat, surf, texture)
        return
    else:
        return
    surf.CreateInput("opacity", Sdf.ValueTypeNames.Float).ConnectToSource(
        src.CreateOutput(channel, Sdf.ValueTypeNames.Float))
    surf.CreateInput("opacityThreshold", Sdf.ValueTypeNames.Float).Set(_OPACITY_THRESHOLD)


def _uv_texture(stage: Usd.Stage, mat: UsdShade.Material, name: str, file: str,
                colour_space: str) -> UsdShade.Shader:
    """A clamped UsdUVTexture of ``file`` read at the quad's ``st`` (one ``stReader`` per material)."""
    st = UsdShade.Shader.Define(stage, mat.GetPath().AppendChild("stReader"))
    st.CreateIdAttr("UsdPrimvarReader_float2")
    st.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    tex = UsdShade.Shader.Define(stage, mat.GetPath().AppendChild(name))
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(file))
    tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set(colour_space)
    tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
    tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("clamp")
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        st.CreateOutput("result", Sdf.ValueTypeNames.Float2))
    return tex


def _preview_material(stage: Usd.Stage, path: Sdf.Path,
                      roughness: float) -> tuple[UsdShade.Material, UsdShade.Shader]:
    """A Material at ``path`` with a UsdPreviewSurface (metallic workflow) as its surface."""
    mat = UsdShade.Material.Define(stage, path)
    surf = UsdShade.Shader.Define(stage, path.AppendChild("PreviewSurface"))
    surf.CreateIdAttr("UsdPreviewSurface")
    surf.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(roughness))
    surf.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(0)
    mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
    return mat, surf


def _opacity_network(stage: Usd.Stage, mat: UsdShade.Material, surf: UsdShade.Shader,
                     texture: str) -> None:
    """Opacity cut-out from the leaf texture's alpha, read at the quad's ``st``."""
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
    surf.CreateInput("opacity", Sdf.ValueTypeNames.Float).ConnectToSource(
        tex.CreateOutput("a", Sdf.ValueTypeNames.Float))
    surf.CreateInput("opacityThreshold", Sdf.ValueTypeNames.Float).Set(_OPACITY_THRESHOLD)


def _tint_network(stage: Usd.Stage, mat: UsdShade.Material, diffuse: UsdShade.Input) -> None:
    """Diffuse colour from the instancer's per-instance ``displayColor``."""
    tint = UsdShade.Shader.Define(stage, mat.GetPath().AppendChild("tintReader"))
    tint.CreateIdAttr("UsdPrimvarReader_float3")
    tint.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayColor")
    tint.CreateInput("fallback", Sdf.ValueTypeNames.Float3).Set(Gf.Vec3f(*_FALLBACK_TINT))
    diffuse.ConnectToSource(tint.CreateOutput("result", Sdf.ValueTypeNames.Float3))


def _colour_look(stage: Usd.Stage, prim: Usd.Prim, look_name: str, rgb) -> None:
    """``displayColor`` and a bound diffuse-only UsdPreviewSurface of the linear colour ``rgb``."""
    rgb = Gf.Vec3f(*map(float, rgb))
    UsdGeom.Gprim(prim).CreateDisplayColorAttr(Vt.Vec3fArray([rgb]))
    UsdGeom.Scope.Define(stage, LOOKS_PATH)
    mat, surf = _preview_material(stage, LOOKS_PATH.AppendChild(look_name), 1.0)
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(rgb)
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat)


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
    _colour_look(stage, mesh.GetPrim(), "GroundLook", meta.ground_colour)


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
        colour = (meta.set_colours or {}).get(name)
        if colour is not None:
            _colour_look(stage, mesh.GetPrim(), f"Set_{prim_name}", colour)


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
        dome.CreateTextureFileAttr(Sdf.AssetPath(_anchored(rel)))
        dome.CreateTextureFormatAttr(UsdLux.Tokens.latlong)
