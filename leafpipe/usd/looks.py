"""The cache's looks: ``UsdPreviewSurface`` materials under ``/World/Looks`` for the leaves (one per
species), the ground and the set pieces, so Karma and Storm render the cache like leafpipe's frame.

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
  UsdPreviewSurface has no diffuse transmission (the render's ``LEAF_DIFF_TRANS``), so backlit leaves do
  not glow.
* Leaves of a species with texture files (``leaves.species[].textures``, see
  :mod:`leafpipe.scene.leaftextures`): the material references the shot's own files (relative to
  the root's folder): ``diffuseColor`` is the albedo (``sourceColorSpace`` sRGB for a PNG, raw for
  an EXR) scaled by the species' mean tint (white by default, then no ``scale``), as the render's
  tint x albedo less the per-leaf +-15 % variation; ``opacity`` is the opacity file's ``r``, else
  the albedo's ``a``, else the procedural alpha. The translucency map has no UsdPreviewSurface input.
  The per-leaf tint is kept in a second network, the material's MaterialX render context
  (``outputs:mtlx:surface``, :func:`_mtlx_file_look`): MaterialX's own ``ND_UsdPreviewSurface_surfaceshader``
  whose ``diffuseColor`` is ``ND_multiply_color3`` of the albedo (``ND_image_color3``) and the
  per-instance ``displayColor`` (``ND_geompropvalue_color3``), exactly the render's tint x albedo,
  with the same opacity. Karma (Houdini) and Hydra with MaterialX read that context; a host
  without MaterialX (Blender's importer, a usd-core without it) takes the universal UsdPreviewSurface.
* Ground and set pieces (trunks included): ``displayColor`` and a bound ``UsdPreviewSurface``
  (roughness 1) of their albedo.
"""

from __future__ import annotations

import os
from pathlib import Path

from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

from leafpipe.scene.materials import LEAF_ROUGHNESS
from leafpipe.usd.layers import CacheMeta, InstancerStatic, anchored, prim_names

LOOKS_PATH = Sdf.Path("/World/Looks")

_OPACITY_THRESHOLD = 0.5
_FALLBACK_TINT = (0.3, 0.5, 0.1)


def author_materials(stage: Usd.Stage, meta: CacheMeta, static: InstancerStatic,
                      root_dir: Path) -> dict[str, UsdShade.Material]:
    """One UsdPreviewSurface material per species: diffuse colour from the per-instance tint
    (``displayColor``), opacity cut-out from the species texture's alpha when it has one; a species
    with texture files (``meta.leaf_looks``) reads them instead (:func:`_file_look`)."""
    UsdGeom.Scope.Define(stage, LOOKS_PATH)
    looks = {}
    for species, name in zip(static.species, prim_names(static.species, "species"), strict=True):
        mat, surf = _preview_material(stage, LOOKS_PATH.AppendChild(name), LEAF_ROUGHNESS)
        look = (meta.leaf_looks or {}).get(species) or {}
        if not look.get("albedo"):
            _tint_network(stage, mat, surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f))
        texture = (meta.leaf_textures or {}).get(species)
        if look:
            _file_look(stage, mat, surf, look, texture, root_dir)
            if look.get("albedo"):
                _mtlx_file_look(stage, mat, look, texture, root_dir)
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
        return _rel(path, root_dir)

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


def _rel(path: str, root_dir: Path) -> str:
    return anchored(os.path.relpath(Path(path).resolve(), root_dir.resolve()))


#: MaterialX types of the ports used here -> USD value types (as usdMtlx maps them)
_MTLX_TYPES = {"color3": Sdf.ValueTypeNames.Color3f, "color4": Sdf.ValueTypeNames.Color4f,
               "float": Sdf.ValueTypeNames.Float, "vector2": Sdf.ValueTypeNames.Float2,
               "string": Sdf.ValueTypeNames.String, "filename": Sdf.ValueTypeNames.Asset,
               "integer": Sdf.ValueTypeNames.Int, "surfaceshader": Sdf.ValueTypeNames.Token}


def _mtlx_node(stage: Usd.Stage, mat: UsdShade.Material, name: str, nodedef: str, out_type: str,
               inputs: dict) -> UsdShade.Output:
    """A MaterialX node under ``mat`` (``info:id`` = its nodedef); ``inputs``: port -> (MaterialX
    type, a value or an upstream :class:`UsdShade.Output`). Returns its ``out``."""
    node = UsdShade.Shader.Define(stage, mat.GetPath().AppendChild(name))
    node.CreateIdAttr(nodedef)
    for port, (typ, value) in inputs.items():
        inp = node.CreateInput(port, _MTLX_TYPES[typ])
        if isinstance(value, UsdShade.Output):
            inp.ConnectToSource(value)
        else:
            inp.Set(value)
    return node.CreateOutput("out", _MTLX_TYPES[out_type])


def _mtlx_file_look(stage: Usd.Stage, mat: UsdShade.Material, look: dict, texture: str | None,
                    root_dir: Path) -> None:
    """The MaterialX context of a textured species: albedo x per-leaf ``displayColor`` as the
    diffuse colour of MaterialX's UsdPreviewSurface, the opacity as in :func:`_file_look`."""
    def image(name: str, file: str, typ: str, colour_space: str) -> UsdShade.Output:
        out = _mtlx_node(stage, mat, name, f"ND_image_{typ}", typ,
                         {"file": ("filename", Sdf.AssetPath(file)), "texcoord": ("vector2", st),
                          "uaddressmode": ("string", "clamp"), "vaddressmode": ("string", "clamp")})
        UsdShade.Shader(out.GetPrim()).GetInput("file").GetAttr().SetColorSpace(colour_space)
        return out

    st = _mtlx_node(stage, mat, "mtlxTexcoord", "ND_geompropvalue_vector2", "vector2",
                    {"geomprop": ("string", "st")})
    srgb = Path(look["albedo"]).suffix.lower() == ".png"
    albedo4 = image("mtlxAlbedo", _rel(look["albedo"], root_dir), "color4", "srgb_texture" if srgb else "lin_rec709")
    albedo = _mtlx_node(stage, mat, "mtlxAlbedoRgb", "ND_convert_color4_color3", "color3", {"in": ("color4", albedo4)})
    tint = _mtlx_node(stage, mat, "mtlxTint", "ND_geompropvalue_color3", "color3",
                      {"geomprop": ("string", "displayColor"), "default": ("color3", Gf.Vec3f(1.0, 1.0, 1.0))})
    tinted = _mtlx_node(stage, mat, "mtlxTinted", "ND_multiply_color3", "color3",
                        {"in1": ("color3", albedo), "in2": ("color3", tint)})
    surface: dict = {"diffuseColor": ("color3", tinted), "roughness": ("float", float(LEAF_ROUGHNESS)),
                     "useSpecularWorkflow": ("integer", 0)}
    if look.get("opacity"):
        opacity = image("mtlxOpacity", _rel(look["opacity"], root_dir), "float", "raw")
    elif look.get("alpha"):
        opacity = _mtlx_node(stage, mat, "mtlxAlbedoAlpha", "ND_extract_color4", "float",
                             {"in": ("color4", albedo4), "index": ("integer", 3)})
    elif texture:
        leaf = image("mtlxLeafTexture", anchored(texture), "color4", "srgb_texture")
        opacity = _mtlx_node(stage, mat, "mtlxLeafAlpha", "ND_extract_color4", "float",
                             {"in": ("color4", leaf), "index": ("integer", 3)})
    else:
        opacity = None
    if opacity is not None:
        surface.update(opacity=("float", opacity), opacityThreshold=("float", _OPACITY_THRESHOLD))
    out = _mtlx_node(stage, mat, "mtlxSurface", "ND_UsdPreviewSurface_surfaceshader", "surfaceshader", surface)
    mat.CreateSurfaceOutput("mtlx").ConnectToSource(out)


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
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(anchored(texture)))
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


def colour_look(stage: Usd.Stage, prim: Usd.Prim, look_name: str, rgb) -> None:
    """``displayColor`` and a bound diffuse-only UsdPreviewSurface of the linear colour ``rgb``."""
    rgb = Gf.Vec3f(*map(float, rgb))
    UsdGeom.Gprim(prim).CreateDisplayColorAttr(Vt.Vec3fArray([rgb]))
    UsdGeom.Scope.Define(stage, LOOKS_PATH)
    mat, surf = _preview_material(stage, LOOKS_PATH.AppendChild(look_name), 1.0)
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(rgb)
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat)
