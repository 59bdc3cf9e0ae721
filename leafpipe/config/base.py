"""Base class for every settings model of the shot schema.

Each stage owns the pydantic model of its own settings (``FeatureSettings`` in
:mod:`leafpipe.features`, ...); :mod:`leafpipe.config` composes them into the shot. All models are
strict: unknown keys are errors, and every field carries a type, a default and a description (the
config reference in ``docs/`` is generated from them).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class StrictModel(BaseModel):
    """A frozen pydantic model that forbids unknown keys and NaN/Inf floats."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False,
                              use_attribute_docstrings=False)
