"""The shot configuration: schema (:mod:`.schema`), YAML loader (:mod:`.loader`) and the resource
(memory) policy (:mod:`.resources`). Imports only the package's base modules (errors, frames, colour)."""

from leafpipe.config.loader import LoadedShot, load_shot, parse_override, validate_dict
from leafpipe.config.resources import WORKLOADS, check_resources, machine_memory_bytes, memory_estimate_bytes
from leafpipe.config.schema import SCHEMA_VERSION, FeatureSettings, Shot

__all__ = ["LoadedShot", "load_shot", "parse_override", "validate_dict", "WORKLOADS", "check_resources",
           "machine_memory_bytes", "memory_estimate_bytes", "SCHEMA_VERSION", "FeatureSettings", "Shot"]
