"""The shot configuration: schema (:mod:`.schema`), YAML loader with line tracking (:mod:`.loader`),
the from_mesh assets' checks (:mod:`.assets`), the resource (memory) policy (:mod:`.resources`) and
the generated config reference (:mod:`.reference`). Imports the base modules (errors, frames,
colour) and the shot facts of :mod:`leafpipe.scene` (species, materials, set pieces, textures)."""

from leafpipe.config.loader import LoadedShot, load_shot, parse_override, validate_dict
from leafpipe.config.resources import WORKLOADS, check_resources, machine_memory_bytes, memory_estimate_bytes
from leafpipe.config.schema import SCHEMA_VERSION, FeatureSettings, Shot

__all__ = ["LoadedShot", "load_shot", "parse_override", "validate_dict", "WORKLOADS", "check_resources",
           "machine_memory_bytes", "memory_estimate_bytes", "SCHEMA_VERSION", "FeatureSettings", "Shot"]
