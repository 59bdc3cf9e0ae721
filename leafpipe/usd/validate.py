"""Validation of a composed cache with every registered ``UsdValidation`` validator."""

from __future__ import annotations

import os

from pxr import Sdr, Usd, UsdShade, UsdValidation

_MISSING_ID = "usdShadeValidators:ShaderSdrCompliance.MissingShaderIdInRegistry"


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
        if err.HasNoError() or err.GetType() == UsdValidation.ValidationErrorType.Info or _unknown_mtlx(err):
            continue
        sites = ", ".join(str(s.GetPrim().GetPath()) if s.IsPrim() else
                          str(s.GetProperty().GetPath()) if s.IsProperty() else "stage"
                          for s in err.GetSites())
        out.append(f"{err.GetType().displayName} {err.GetIdentifier()}: {err.GetMessage()}"
                   + (f" @ {sites}" if sites else ""))
    return out


def _unknown_mtlx(err) -> bool:
    """A MaterialX node (``info:id`` ``ND_...``, the looks' ``mtlx`` context) that the shader
    registry cannot know because this USD has no MaterialX plugin: not an error of the stage."""
    if err.GetIdentifier() != _MISSING_ID or "mtlx" in Sdr.Registry().GetAllShaderNodeSourceTypes():
        return False
    for site in err.GetSites():
        prim = site.GetPrim() if site.IsPrim() else site.GetProperty().GetPrim() if site.IsProperty() else None
        shader_id = UsdShade.Shader(prim).GetIdAttr().Get() if prim and prim.IsA(UsdShade.Shader) else None
        if not (isinstance(shader_id, str) and shader_id.startswith("ND_")):
            return False
    return bool(err.GetSites())
