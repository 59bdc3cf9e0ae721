"""Validation of a composed cache with every registered ``UsdValidation`` validator."""

from __future__ import annotations

import os

from pxr import Usd, UsdValidation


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
