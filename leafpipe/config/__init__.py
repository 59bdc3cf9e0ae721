"""The shot configuration: schema (:mod:`.schema`), its versions and upgrades (:mod:`.versions`),
YAML loader (:mod:`.loader`) and the resource (memory) policy (:mod:`.resources`). Imports only the package's base modules (errors, frames, colour)."""

from leafpipe.config.loader import LoadedShot, load_shot, parse_override, validate_dict
from leafpipe.config.resources import WORKLOADS, check_resources, machine_memory_bytes, memory_estimate_bytes
from leafpipe.config.schema import FeatureSettings, Shot
from leafpipe.config.versions import SCHEMA_VERSION

__all__ = ["LoadedShot", "load_shot", "parse_override", "validate_dict", "WORKLOADS", "check_resources",
           "machine_memory_bytes", "memory_estimate_bytes", "SCHEMA_VERSION", "FeatureSettings", "Shot"]
