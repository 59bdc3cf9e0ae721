"""The shot: a versioned, strict YAML schema (``version: 1``) and its loader.

A shot file names everything a render of falling leaves needs: frame range and rate, leaf
population, emitters (tree canopies), wind (Eq. 6), ground, camera, lighting, render settings and
outputs. Each section is a :class:`~leafpipe.schema_base.StrictModel`: unknown keys, wrong types and
out-of-range values are errors, reported with the file, the line and the key path::

    scenes/bad.yaml:12: leaves.count: Input should be greater than 0 (got -5, expected int > 0)

YAML is loaded with PyYAML's safe loader (no object tags), duplicate keys are errors, and
``-D key.path=value`` overrides (value parsed as YAML) are applied before validation.

Stages read their own sections: :mod:`leafpipe.features` owns ``features``; later stages add their
fields here under their section, so one schema describes the whole shot.
"""

from __future__ import annotations

import hashlib
import json
import os
from fractions import Fraction
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import AfterValidator, Field, ValidationError, field_validator, model_validator

from .errors import ConfigError
from .features import FeatureSettings
from .frames import parse_fps
from .schema_base import StrictModel

SCHEMA_VERSION = 1

Vec3 = tuple[float, float, float]
PosFloat = Annotated[float, Field(gt=0)]


def _check_colour(value):
    from .colour_utils import parse_colour

    parse_colour(value)
    return value


Colour = Annotated[str | tuple[float, float, float], AfterValidator(_check_colour)]


# ----------------------------------------------------------------------------- sections
class FrameRange(StrictModel):
    """The shot's frames: integers plus a rate."""

    start: int = Field(1001, description="First frame of the shot (inclusive).")
    end: int = Field(1096, description="Last frame of the shot (inclusive).")
    fps: str | int | float = Field(24, description="Frame rate: a number or a rational such as '24000/1001'.")

    @field_validator("fps")
    @classmethod
    def _fps(cls, v):
        parse_fps(v)
        return v

    @model_validator(mode="after")
    def _order(self):
        if self.end < self.start:
            raise ValueError(f"frames.end ({self.end}) is before frames.start ({self.start})")
        return self

    @property
    def rate(self) -> Fraction:
        return parse_fps(self.fps)

    @property
    def count(self) -> int:
        return self.end - self.start + 1


class Distribution(StrictModel):
    """A positive quantity drawn per leaf: uniform in [min, max]."""

    min: float = Field(ge=0, description="Smallest value.")
    max: float = Field(ge=0, description="Largest value.")

    @model_validator(mode="after")
    def _order(self):
        if self.max < self.min:
            raise ValueError(f"max ({self.max}) is below min ({self.min})")
        return self


class Species(StrictModel):
    """One leaf species of the population."""

    name: Literal["maple", "oak", "birch"] = Field(description="Leaf shape from leafpipe's atlas.")
    weight: float = Field(1.0, ge=0, description="Relative share of the population.")
    size_m: tuple[PosFloat, PosFloat] = Field((0.08, 0.08), description="Mean leaf size (width, length) in metres.")
    size_jitter: float = Field(0.2, ge=0, lt=1, description="Relative per-leaf size variation (uniform +- this fraction).")
    colours: list[Colour] = Field(default_factory=lambda: ["#c8581e"], min_length=1,
                                  description="Tints (sRGB hex or [r, g, b] in 0..1); each leaf picks one and varies it slightly.")


class Leaves(StrictModel):
    """The leaf population."""

    count: int = Field(10000, gt=0, description="Number of leaves in the shot.")
    species: list[Species] = Field(default_factory=lambda: [Species(name="maple")], min_length=1,
                                   description="Species mix of the population.")
    wind_susceptibility: Distribution = Field(default_factory=lambda: Distribution(min=0.6, max=1.2),
                                              description="Per-leaf W_I of Eq. (7): how strongly wind carries the leaf.")
    fall_speed_scale: Distribution = Field(default_factory=lambda: Distribution(min=0.85, max=1.15),
                                           description="Per-leaf scale of the primitive's descent velocity.")


class Release(StrictModel):
    """When an emitter lets its leaves go (defoliation)."""

    start_s: float = Field(0.0, ge=0, description="Seconds after the shot start when the first leaf falls.")
    end_s: float = Field(4.0, ge=0, description="Seconds after the shot start when the last leaf falls.")
    profile: Literal["uniform", "ramp_up", "ramp_down"] = Field(
        "uniform", description="Release-time density over the window: constant, rising or falling linearly.")
    prerelease_sway_m: float = Field(0.01, ge=0, description="Amplitude of the sway of attached leaves, metres.")

    @model_validator(mode="after")
    def _order(self):
        if self.end_s < self.start_s:
            raise ValueError(f"release.end_s ({self.end_s}) is before release.start_s ({self.start_s})")
        return self


class Emitter(StrictModel):
    """A tree canopy: an ellipsoid volume where leaves hang before release."""

    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", description="Identifier (letters, digits, underscore).")
    center: Vec3 = Field(description="Centre of the canopy ellipsoid, metres (Y up).")
    radii: tuple[PosFloat, PosFloat, PosFloat] = Field(description="Semi-axes of the canopy ellipsoid, metres.")
    weight: float = Field(1.0, gt=0, description="Relative share of the leaves this canopy holds.")
    release: Release = Field(default_factory=Release, description="Release window and profile.")
    trunk: bool = Field(True, description="Draw a procedural trunk under the canopy in renders.")


class Gust(StrictModel):
    """Optional gust noise added to the wind of Eq. (6)."""

    amplitude: float = Field(0.0, ge=0, description="Gust speed amplitude, m/s (0 disables gusts).")
    frequency_hz: float = Field(0.2, gt=0, description="Typical gust frequency.")
    wavelength_m: float = Field(8.0, gt=0, description="Spatial scale of gusts along the wind.")


class Wind(StrictModel):
    """Wind of Eq. (6), V_W as a function of time and position along the wind direction."""

    strength: float = Field(1.0, ge=0, description="F_W of Eq. (6): user wind strength.")
    base_speed_mps: float = Field(0.5, ge=0, description="Constant term of Eq. (6) (the paper's 0.5 m/s); 0 with strength 0 is calm.")
    direction: Vec3 = Field((1.0, 0.0, 0.0), description="Wind direction (projected to horizontal, normalised).")
    gust: Gust = Field(default_factory=Gust, description="Gust noise.")

    @field_validator("direction")
    @classmethod
    def _dir(cls, v):
        if abs(v[0]) + abs(v[2]) < 1e-6:
            raise ValueError("wind.direction must have a horizontal (x or z) component")
        return v


class Ground(StrictModel):
    """The ground plane leaves land on."""

    height: float = Field(0.0, description="Ground plane height (y), metres.")
    size_m: PosFloat = Field(40.0, description="Width of the square ground in renders and caches.")
    colour: Colour = Field("#4b5a2c", description="Ground albedo (sRGB hex or [r, g, b]).")
    settle_time_s: PosFloat = Field(0.35, description="Time a landed leaf takes to settle flat.")


class CameraKey(StrictModel):
    """A camera keyframe (linearly interpolated between keys)."""

    frame: int = Field(description="Frame of the key.")
    position: Vec3 = Field(description="Camera position, metres.")
    target: Vec3 = Field(description="Point the camera looks at.")


class Camera(StrictModel):
    """A perspective camera with optional thin-lens depth of field."""

    position: Vec3 = Field((0.0, 1.6, 9.0), description="Camera position, metres.")
    target: Vec3 = Field((0.0, 2.0, 0.0), description="Point the camera looks at.")
    up: Vec3 = Field((0.0, 1.0, 0.0), description="Up vector.")
    focal_length_mm: PosFloat = Field(35.0, description="Focal length in mm.")
    sensor_width_mm: PosFloat = Field(36.0, description="Horizontal film aperture in mm.")
    f_stop: float = Field(0.0, ge=0, description="Aperture f-number for depth of field (0 = pinhole).")
    focus_distance_m: PosFloat = Field(9.0, description="Focus distance for depth of field.")
    near_clip_m: PosFloat = Field(0.05, description="Near clip.")
    far_clip_m: PosFloat = Field(1000.0, description="Far clip.")
    keyframes: list[CameraKey] = Field(default_factory=list,
                                       description="Optional animation; overrides position/target when given.")

    @model_validator(mode="after")
    def _pose(self):
        import numpy as np

        for pos, tgt in [(self.position, self.target)] + [(k.position, k.target) for k in self.keyframes]:
            d = np.subtract(tgt, pos)
            if np.linalg.norm(d) < 1e-9:
                raise ValueError(f"camera position {list(pos)} equals its target")
            if np.linalg.norm(np.cross(d, self.up)) < 1e-9 * np.linalg.norm(d):
                raise ValueError("camera up vector is parallel to the view direction")
        if self.far_clip_m <= self.near_clip_m:
            raise ValueError("camera.far_clip_m must be beyond near_clip_m")
        return self


class Lighting(StrictModel):
    """Sun and sky (Mitsuba `sunsky`, rotated for Y up) or an HDR environment map."""

    type: Literal["sunsky", "envmap"] = Field("sunsky", description="Light rig.")
    sun_elevation_deg: float = Field(18.0, ge=-10, le=90, description="Sun elevation above the horizon.")
    sun_azimuth_deg: float = Field(235.0, description="Sun azimuth, degrees clockwise from +Z towards +X.")
    turbidity: float = Field(3.0, ge=1, le=10, description="Atmospheric turbidity of the sky model.")
    sun_scale: float = Field(1.0, ge=0, description="Sun radiance multiplier.")
    sky_scale: float = Field(1.0, ge=0, description="Sky radiance multiplier.")
    envmap: str | None = Field(None, description="HDR environment map (path relative to the shot) when type is envmap.")
    envmap_scale: float = Field(1.0, ge=0, description="Environment radiance multiplier.")

    @model_validator(mode="after")
    def _env(self):
        if self.type == "envmap" and not self.envmap:
            raise ValueError("lighting.envmap is required when lighting.type is 'envmap'")
        return self


class MotionBlur(StrictModel):
    """Motion blur from sub-frame samples (Mitsuba 3.9.1 has none of its own)."""

    shutter_deg: float = Field(180.0, ge=0, le=360, description="Shutter angle; 0 disables motion blur.")
    samples: int = Field(3, ge=1, le=64, description="Sub-frame times across the shutter interval.")


class RenderSettings(StrictModel):
    """Path-tracing settings."""

    resolution: tuple[Annotated[int, Field(gt=0, le=16384)], Annotated[int, Field(gt=0, le=16384)]] = Field(
        (960, 540), description="Image width and height in pixels.")
    spp: int = Field(16, gt=0, le=65536, description="Samples per pixel (split across motion-blur samples).")
    max_depth: int = Field(6, ge=1, le=64, description="Maximum path depth.")
    aov_spp: int = Field(16, gt=0, le=1024, description="Samples per pixel of the AOV/Cryptomatte pass.")
    motion_blur: MotionBlur = Field(default_factory=MotionBlur, description="Motion blur.")


class SetMesh(StrictModel):
    """A piece of set geometry read from a PLY or OBJ file."""

    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", description="Object name (Cryptomatte, USD prim).")
    file: str = Field(description="PLY or OBJ file, relative to the shot file.")
    colour: Colour = Field("#808080", description="Albedo.")
    translate: Vec3 = Field((0.0, 0.0, 0.0), description="Translation, metres.")
    scale: PosFloat = Field(1.0, description="Uniform scale.")

    @field_validator("file")
    @classmethod
    def _suffix(cls, v):
        if Path(v).suffix.lower() not in (".ply", ".obj"):
            raise ValueError(f"set mesh file must be .ply or .obj (got {Path(v).suffix or 'no suffix'})")
        return v


class ExrOutput(StrictModel):
    """Multi-layer EXR output."""

    path: str = Field("renders/{shot}/{shot}.####.exr", description="EXR path template; {shot} and #### are replaced.")
    compression: Literal["zip", "dwaa", "piz", "none"] = Field("zip", description="Compression; dwaa applies to the beauty.")
    colour_space: Literal["acescg", "rec709"] = Field("acescg", description="Output colour space (linear).")
    layers: list[Literal["beauty", "depth", "normal", "albedo", "motion", "crypto_leaf", "crypto_object"]] = Field(
        default_factory=lambda: ["beauty", "depth", "normal", "albedo", "motion", "crypto_leaf", "crypto_object"],
        description="Layers written besides RGBA.")


class UsdOutput(StrictModel):
    """USD cache output."""

    dir: str = Field("cache/{shot}", description="Cache directory template; {shot} is replaced.")
    format: Literal["usdc", "usda"] = Field("usdc", description="Layer format.")


class Outputs(StrictModel):
    """Where results go (relative paths are relative to the current directory)."""

    exr: ExrOutput = Field(default_factory=ExrOutput, description="EXR sequence.")
    usd: UsdOutput = Field(default_factory=UsdOutput, description="USD cache.")


class Simulation(StrictModel):
    """Numerical settings of the leaf simulation."""

    dt_s: PosFloat = Field(1.0 / 120.0, le=0.1, description="Ground-contact grid: a leaf lands at the first "
                           "point k dt_s (absolute time) where its lowest vertex is at or below the ground, seconds.")
    wind_dt_s: PosFloat = Field(1.0 / 24.0, le=0.1, description="Step of the Eq. (6) wind-drift integration "
                                "(explicit midpoint) on the absolute grid k wind_dt_s, seconds; 1/24 s stays "
                                "within 1 mm of a fine integration after 5 s of flight (tests/test_sim.py).")
    fall_time_s: PosFloat = Field(6.0, description="Nominal fall duration that the stage fractions T_i of Eq. (4) divide.")
    dataset: str | None = Field(None, description="Motion dataset file (default: the one shipped with leafpipe).")


class Shot(StrictModel):
    """A leafpipe shot, schema version 1."""

    version: Literal[1] = Field(description="Schema version of this file (1).")
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$",
                      description="Shot name: letters, digits, '_', '.', '-' (used in file names).")
    seed: int = Field(1, ge=0, lt=2**63, description="Shot seed: every per-leaf random value derives from it and the leaf id.")
    backend: Literal["llvm", "cuda"] = Field("llvm", description="Dr.Jit backend (the --backend option wins).")
    frames: FrameRange = Field(default_factory=FrameRange, description="Frame range and rate.")
    leaves: Leaves = Field(default_factory=Leaves, description="Leaf population.")
    features: FeatureSettings = Field(default_factory=FeatureSettings, description="Trajectory features (paper 4.2).")
    emitters: list[Emitter] = Field(min_length=1, description="Tree canopies the leaves fall from.")
    wind: Wind = Field(default_factory=Wind, description="Wind.")
    ground: Ground = Field(default_factory=Ground, description="Ground.")
    camera: Camera = Field(default_factory=Camera, description="Camera.")
    lighting: Lighting = Field(default_factory=Lighting, description="Lighting.")
    render: RenderSettings = Field(default_factory=RenderSettings, description="Render settings.")
    set: list[SetMesh] = Field(default_factory=list, description="Set geometry from files.")
    simulation: Simulation = Field(default_factory=Simulation, description="Simulation.")
    outputs: Outputs = Field(default_factory=Outputs, description="Outputs.")

    @model_validator(mode="after")
    def _names(self):
        names = [e.name for e in self.emitters] + [s.name for s in self.set]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"emitter/set names must be unique (duplicated: {', '.join(sorted(dup))})")
        return self


# ----------------------------------------------------------------------------- loading
class LoadedShot:
    """A validated shot plus where it came from (for located errors and relative paths)."""

    def __init__(self, shot: Shot, path: Path | None, raw: dict, overrides: list[str],
                 lines: dict | None = None):
        self.shot, self.path, self.raw, self.overrides = shot, path, raw, list(overrides)
        self.lines = lines or {}

    def line_of(self, *key) -> int | None:
        return _locate(self.lines, tuple(key))

    @property
    def base_dir(self) -> Path:
        return self.path.parent if self.path else Path.cwd()

    def resolve(self, rel: str) -> Path:
        p = Path(rel)
        return p if p.is_absolute() else self.base_dir / p

    def config_hash(self) -> str:
        """sha256 of the validated shot (canonical JSON): equal shots, equal hash."""
        text = json.dumps(self.shot.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


class _Loader(yaml.SafeLoader):
    """Safe loader that rejects duplicate keys."""


def _compose(text: str, file: str):
    try:
        return yaml.compose(text, Loader=_Loader)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        line = mark.line + 1 if mark else None
        raise ConfigError(f"YAML syntax error: {e.problem or e}", file=file, line=line) from None
    except yaml.YAMLError as e:
        raise ConfigError(f"YAML error: {e}", file=file) from None


def _to_python(node, file: str, path: tuple, lines: dict):
    """Convert a composed YAML node into plain Python, recording each key path's line."""
    lines[path] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        out = {}
        for knode, vnode in node.value:
            if not isinstance(knode, yaml.ScalarNode):
                raise ConfigError("mapping keys must be plain strings", file=file,
                                  line=knode.start_mark.line + 1, key=_dotted(path))
            key = knode.value
            if key in out:
                raise ConfigError(f"duplicate key {key!r}", file=file, line=knode.start_mark.line + 1,
                                  key=_dotted(path + (key,)))
            out[key] = _to_python(vnode, file, path + (key,), lines)
            lines[path + (key,)] = knode.start_mark.line + 1
        return out
    if isinstance(node, yaml.SequenceNode):
        return [_to_python(v, file, path + (i,), lines) for i, v in enumerate(node.value)]
    if node.tag.startswith("!") and not node.tag.startswith("tag:yaml.org"):
        raise ConfigError(f"YAML tags are not allowed ({node.tag})", file=file, line=node.start_mark.line + 1,
                          key=_dotted(path))
    try:
        return _construct_scalar(node)
    except yaml.YAMLError as e:
        raise ConfigError(f"bad value: {e}", file=file, line=node.start_mark.line + 1, key=_dotted(path)) from None


def _construct_scalar(node):
    loader = _Loader("")
    try:
        return loader.construct_object(node, deep=True)
    finally:
        loader.dispose()


def _dotted(path: tuple) -> str:
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def parse_override(text: str) -> tuple[tuple, Any]:
    """Parse ``key.path=value`` (value as YAML; list items as ``emitters.0.center``)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} is not key.path=value", file="-D")
    key, _, value = text.partition("=")
    key = key.strip()
    if not key:
        raise ConfigError(f"override {text!r} has no key", file="-D")
    try:
        parsed = yaml.load(value, Loader=_Loader) if value.strip() else ""
    except yaml.YAMLError:
        parsed = value
    parts = tuple(int(p) if p.isdigit() else p for p in key.split("."))
    return parts, parsed


def _apply_override(raw: dict, parts: tuple, value, text: str):
    node = raw
    for i, p in enumerate(parts[:-1]):
        if isinstance(node, list):
            if not isinstance(p, int) or p >= len(node):
                raise ConfigError(f"override {text!r}: no list item {p}", file="-D", key=_dotted(parts[:i + 1]))
            node = node[p]
        else:
            if p not in node or not isinstance(node[p], (dict, list)):
                node[p] = {}
            node = node[p]
    last = parts[-1]
    if isinstance(node, list):
        if not isinstance(last, int) or last >= len(node):
            raise ConfigError(f"override {text!r}: no list item {last}", file="-D", key=_dotted(parts))
    node[last] = value


def _expected(err: dict) -> str | None:
    t = err.get("type", "")
    ctx = err.get("ctx") or {}
    table = {
        "int_parsing": "an integer", "int_type": "an integer", "int_from_float": "an integer",
        "float_parsing": "a number", "float_type": "a number", "bool_parsing": "true or false",
        "bool_type": "true or false", "string_type": "a string", "dict_type": "a mapping",
        "list_type": "a list", "tuple_type": "a list", "model_type": "a mapping",
        "missing": "a value", "extra_forbidden": "one of the known keys",
    }
    if t in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}[t]
        bound = next(iter(ctx.values())) if ctx else "?"
        return f"a value {op} {bound}"
    if t == "literal_error":
        return ctx.get("expected")
    if t in ("too_short", "too_long"):
        return f"{ctx.get('min_length', ctx.get('max_length', '?'))} items" if t == "too_short" else \
            f"at most {ctx.get('max_length')} items"
    if t == "string_pattern_mismatch":
        return f"a string matching {ctx.get('pattern')}"
    return table.get(t)


def _known_keys(model, loc: tuple) -> list[str]:
    """Names of the fields valid at the mapping that holds ``loc[-1]``."""
    cur = model
    for p in loc[:-1]:
        if isinstance(p, int):
            continue
        f = getattr(cur, "model_fields", {}).get(p)
        if f is None:
            return []
        ann = f.annotation
        cur = _model_of(ann)
        if cur is None:
            return []
    return sorted(getattr(cur, "model_fields", {}).keys())


def _model_of(ann):
    import typing

    if isinstance(ann, type) and issubclass(ann, StrictModel):
        return ann
    for a in typing.get_args(ann):
        m = _model_of(a)
        if m is not None:
            return m
    return None


def _locate(lines: dict, loc: tuple) -> int | None:
    for n in range(len(loc), -1, -1):
        if loc[:n] in lines:
            return lines[loc[:n]]
    return None


def validate_dict(raw: Any, *, file: str, lines: dict | None = None,
                  override_paths: dict | None = None) -> Shot:
    """Validate plain data as a Shot, raising the first error as a located ConfigError."""
    lines = lines or {}
    override_paths = override_paths or {}
    if not isinstance(raw, dict):
        raise ConfigError("a shot file must be a YAML mapping", file=file, line=1,
                          got=type(raw).__name__, expected="a mapping with version: 1")
    if "version" not in raw:
        raise ConfigError("missing schema version", file=file, line=1, key="version", expected=f"version: {SCHEMA_VERSION}")
    if raw.get("version") != SCHEMA_VERSION:
        raise ConfigError("unsupported schema version", file=file, line=lines.get(("version",)), key="version",
                          got=raw.get("version"), expected=f"{SCHEMA_VERSION}")
    try:
        shot = Shot.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors(include_url=False)[0]
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith(("function-", "tagged-"))))
        # pydantic appends the union member name to locs of union-typed fields: drop those not in data
        full_loc = loc
        loc = _trim_loc(raw, loc)
        key = _dotted(loc)
        msg = err["msg"]
        if err["type"] == "missing" and len(full_loc) > len(loc) and isinstance(full_loc[len(loc)], int):
            n = _node_at(raw, loc)
            err = {"type": "too_short", "input": n, "ctx": {}}
            msg = f"too few items"
            expected_override = f"at least {full_loc[len(loc)] + 1} items"
        else:
            expected_override = None
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        expected = expected_override or _expected(err)
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
            known = _known_keys(Shot, loc)
            expected = f"one of: {', '.join(known)}" if known else None
        where_file, where_line = file, _locate(lines, loc)
        for opath, otext in override_paths.items():
            if loc[:len(opath)] == opath or opath[:len(loc)] == loc:
                where_file, where_line = f"{file} (-D {otext})", None
        has_got = err["type"] != "missing" and "input" in err
        got = err.get("input") if has_got else None
        if isinstance(got, dict):
            got, has_got = "a mapping", True
        raise ConfigError(msg, file=where_file, line=where_line, key=key or None, got=got,
                          expected=expected, has_got=has_got) from None
    return shot


def _node_at(raw, loc):
    node = raw
    for p in loc:
        node = node[p]
    return node


def _trim_loc(raw, loc):
    out, node = [], raw
    for p in loc:
        if isinstance(node, dict) and p in node:
            out.append(p)
            node = node[p]
        elif isinstance(node, list) and isinstance(p, int) and p < len(node):
            out.append(p)
            node = node[p]
        elif isinstance(node, (dict,)) and isinstance(p, str):
            out.append(p)  # missing or unknown key
            break
        else:
            break
    return tuple(out)


def load_shot(path: str | os.PathLike, overrides: list[str] = (), workload: str = "render") -> LoadedShot:
    """Load, override and validate a shot file; raise ConfigError with file/line/key on any problem
    (including a leaf count that ``workload``, see :data:`WORKLOADS`, cannot hold in memory)."""
    path = Path(path)
    file = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("shot file not found", file=file) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read shot file: {e}", file=file) from None
    node = _compose(text, file)
    if node is None:
        raise ConfigError("shot file is empty", file=file, line=1, expected="a mapping with version: 1")
    lines: dict = {}
    raw = _to_python(node, file, (), lines)
    override_paths = {}
    for text_ov in overrides:
        parts, value = parse_override(text_ov)
        if isinstance(raw, dict):
            _apply_override(raw, parts, value, text_ov)
        override_paths[parts] = text_ov
    shot = validate_dict(raw, file=file, lines=lines, override_paths=override_paths)
    loaded = LoadedShot(shot, path, raw, list(overrides), lines)
    check_resources(loaded, workload)
    return loaded


# ----------------------------------------------------------------------------- checks that need the machine
# Peak resident memory per workload, measured here (LLVM backend, 1M leaves, `/usr/bin/time -v`):
# `features` 0.37 GB; the simulation alone (`bench sim`) 0.93 GB; `simulate` (8 frames, host
# copies and the .npz streams) 1.49 GB; `cache` 1.26 GB; a 1920x1080 frame (`render`) 2.8 GB (leaf
# mesh, Embree BVH, per-leaf render attributes, plus the bounded render/AOV wavefronts). About
# 0.2 GB of each is the interpreter and libraries. Nothing scales with the number of frames.
BYTES_PER_LEAF_SIM = 900
BYTES_PER_LEAF_RENDER = 1500
RENDER_BASE_BYTES = 600 << 20
WORKLOADS = {                        # name: (bytes per leaf, fixed bytes)
    "features": (200, 200 << 20),
    "simulate": (1400, 200 << 20),   # simulate, cache, bench sim
    "render": (BYTES_PER_LEAF_SIM + BYTES_PER_LEAF_RENDER, RENDER_BASE_BYTES),
}


def memory_estimate_bytes(shot: Shot, *, workload: str = "render") -> int:
    """Peak memory of a workload ('features', 'simulate' or 'render') on the shot's leaves, from
    the figures measured above."""
    per, base = WORKLOADS[workload]
    return shot.leaves.count * per + base


def machine_memory_bytes() -> int:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 16 << 30


def check_resources(loaded: LoadedShot, workload: str = "render") -> None:
    """Values that validate but cannot work on this machine (memory) are errors too: the leaf count
    the command's workload (:data:`WORKLOADS`) cannot hold in 80% of this machine's memory."""
    shot = loaded.shot
    need = memory_estimate_bytes(shot, workload=workload)
    per, base = WORKLOADS[workload]
    have = machine_memory_bytes()
    if need > 0.8 * have:
        line = loaded.line_of("leaves", "count")
        where = str(loaded.path)
        ov = [o for o in loaded.overrides if o.replace(" ", "").startswith("leaves.count=")]
        if ov:
            where, line = f"{where} (-D {ov[-1]})", None
        raise ConfigError(
            f"leaf count needs about {need / 2**30:.1f} GiB to {workload} ({per} bytes/leaf"
            f" + {base >> 20} MiB), more than 80% of this machine's {have / 2**30:.1f} GiB",
            file=where, line=line, key="leaves.count", got=shot.leaves.count,
            expected=f"at most {int((0.8 * have - base) / per)}")
