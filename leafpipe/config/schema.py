"""The shot: a versioned, strict YAML schema (``version: 2``; older versions are upgraded to it
on loading, :mod:`.versions`).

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

import math
import typing
from fractions import Fraction
from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, Field, field_validator, model_validator

from leafpipe.frames import parse_fps, template_problem
from leafpipe.scene.asset import MAX_COORD_M
from leafpipe.scene.materials import BARK_SRGB
from leafpipe.scene.species import SPECIES
from leafpipe.config.base import StrictModel
from leafpipe.config.versions import SCHEMA_VERSION

Vec3 = tuple[float, float, float]
PosFloat = Annotated[float, Field(gt=0)]
# A placement of an asset or set piece: within the extent leafpipe's float32 positions resolve a
# leaf (MAX_COORD_M), and a scale up to a file in kilometres times 1000 (what the placed vertices
# reach is checked when the file is read).
Coord = Annotated[float, Field(ge=-MAX_COORD_M, le=MAX_COORD_M)]
Translate = tuple[Coord, Coord, Coord]
MAX_SCALE = 1e6


def _check_colour(value):
    from leafpipe.colour import parse_colour

    parse_colour(value)
    return value


Colour = Annotated[str | tuple[float, float, float], AfterValidator(_check_colour)]


def _located_error(loc: tuple, value, message: str, expected: str | None = None):
    """A ValidationError at ``loc`` (a check across sections, located at the value it refuses;
    ``expected`` is said after the value)."""
    from pydantic import ValidationError
    from pydantic_core import InitErrorDetails, PydanticCustomError

    ctx = {"m": message} if expected is None else {"m": message, "expected": expected}
    err = PydanticCustomError("value_error", "{m}", ctx)
    return ValidationError.from_exception_data("Shot", [InitErrorDetails(type=err, loc=loc, input=value)])


# SD, PT, TC, PF, TH, PS: the fluttering and chaotic motions lead, as in measured still-air falls of
# leaf-sized plates (Howison, Hughes & Iida 2020; docs/motion-model.md); was 6:5:4:3:2:1.
DEFAULT_INITIAL_LABEL_PROBS = (0.08, 0.20, 0.27, 0.33, 0.08, 0.04)

class FeatureSettings(StrictModel):
    """How the per-leaf trajectory features are drawn (shot config key ``features``)."""

    initial_label_probs: tuple[float, float, float, float, float, float] = Field(
        default=DEFAULT_INITIAL_LABEL_PROBS,
        description=("Probabilities of the first stage's primitive motion, in the order SD, PT, TC, "
                     "PF, TH, PS (the paper's L1..L6); each >= 0, summing to 1 within 1e-6. The "
                     "default 0.08, 0.20, 0.27, 0.33, 0.08, 0.04 leads with fluttering, chaotic and "
                     "tumbling motions, as measured still-air falls of leaf-sized plates do."))
    duration_concentration: float = Field(
        default=1.0, gt=0.0, le=1.0e6, allow_inf_nan=False,
        description=("Concentration alpha of the symmetric Dirichlet the five stage durations "
                     "T_1..T_5 (fractions of the fall, Eq. 4) are drawn from: 1 = uniform on the "
                     "simplex, < 1 uneven stages, > 1 stages of similar length."))

    @field_validator("initial_label_probs")
    @classmethod
    def _check_probs(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if any(not math.isfinite(p) or p < 0.0 for p in v):
            raise ValueError(f"initial_label_probs must all be finite and >= 0 (got {list(v)})")
        total = math.fsum(v)
        if abs(total - 1.0) > 1e-6:
            raise ValueError(f"initial_label_probs must sum to 1 within 1e-6 (got sum {total!r} "
                             f"for {list(v)})")
        return v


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


def _check_texture_suffix(value):
    if value is not None and Path(value).suffix.lower() not in (".png", ".exr"):
        raise ValueError(f"unsupported texture file {value!r}: expected a .png or .exr file")
    return value


TexturePath = Annotated[str | None, AfterValidator(_check_texture_suffix)]


class LeafTextures(StrictModel):
    """Scanned leaf textures of a species (files relative to the shot; each optional), resampled
    into the species' column of the leaf atlas. The leaf stands upright in the image: stem at the
    bottom edge, tip at the top, the image spanning the whole leaf card."""

    albedo: TexturePath = Field(None, description=(
        "Leaf colour, RGB or RGBA: a PNG is sRGB-encoded, an EXR linear Rec.709 (premultiplied "
        "alpha). It replaces the procedural vein detail; the leaf's colour is the per-leaf tint x "
        "albedo, and with an albedo the species' colours default to white, so the tint is a "
        "+-15 % variation around the scan's own colour."))
    opacity: TexturePath = Field(None, description=(
        "Cut-out, one channel (linear, 0 = see-through). Default: the albedo's alpha when it has "
        "one, else the species' procedural silhouette."))
    translucency: TexturePath = Field(None, description=(
        "Backlit transmission, one channel (linear) or RGB (PNG sRGB-encoded; its Rec.709 "
        "luminance is used): the share of the leaf's diffuse light that passes through, 0..1 (the "
        "procedural leaf's is 0.225); the transmitted light takes the leaf's colour."))


class Species(StrictModel):
    """One leaf species of the population."""

    name: Literal[SPECIES] = Field(description="Leaf shape from leafpipe's atlas.")  # type: ignore[valid-type]
    weight: float = Field(1.0, ge=0, description="Relative share of the population.")
    size_m: tuple[PosFloat, PosFloat] = Field((0.08, 0.08), description="Mean leaf size (width, length) in metres.")
    size_jitter: float = Field(0.2, ge=0, lt=1, description="Relative per-leaf size variation (uniform +- this fraction).")
    mass_per_area_gsm: float = Field(75.0, ge=10.0, le=400.0, description=(
        "Leaf mass per area, g/m^2 (real leaves 50-100; Niinemets & Kull 1994: mean 69). It sets the "
        "species' fall speed: the motion records are falls of the dataset's reference plate (80 g/m^2), "
        "and a leaf falls sqrt(mass_per_area / 80) times as fast (terminal speed ~ sqrt(mass per area); "
        "docs/motion-model.md)."))
    colours: list[Colour] = Field(default_factory=lambda: list[Colour](["#c8581e"]), min_length=1,
                                  description="Tints (sRGB hex or [r, g, b] in 0..1); each leaf picks one and varies it slightly. Default ['#c8581e'], or ['#ffffff'] with textures.albedo.")
    textures: LeafTextures = Field(default_factory=LeafTextures,
                                   description="Leaf textures from files, in place of the procedural atlas.")

    @model_validator(mode="before")
    @classmethod
    def _white_under_albedo(cls, data):
        """A scanned albedo shows as it is: the tint defaults to white (a variation around 1)."""
        if isinstance(data, dict) and "colours" not in data:
            tx = data.get("textures")
            albedo = tx.get("albedo") if isinstance(tx, dict) else getattr(tx, "albedo", None)
            if albedo:
                data = {**data, "colours": ["#ffffff"]}
        return data


class Leaves(StrictModel):
    """The leaf population."""

    count: int = Field(10000, gt=0, description="Number of leaves in the shot.")
    species: list[Species] = Field(default_factory=lambda: [Species(name="maple")], min_length=1,
                                   description="Species mix of the population.")
    wind_susceptibility: Distribution = Field(default_factory=lambda: Distribution(min=0.6, max=1.2),
                                              description="Per-leaf W_I of Eq. (7): how strongly wind carries the leaf.")
    fall_speed_scale: Distribution = Field(default_factory=lambda: Distribution(min=0.93, max=1.07),
                                           description="Per-leaf scale of the primitive's velocity, on top of "
                                           "the species' mass per area (the leaf-to-leaf spread of mass per area "
                                           "within a species: +-15 % of it is +-7 % of the speed).")

    @model_validator(mode="after")
    def _weights(self):
        if self.fall_speed_scale.min <= 0:
            raise _located_error(("fall_speed_scale", "min"), self.fall_speed_scale.min,
                                 "must be > 0 (a leaf's fall lasts its drop over its descent speed)")
        if sum(s.weight for s in self.species) <= 0:
            raise ValueError("species weights must have a positive sum (all are 0)")
        first = {}
        for i, s in enumerate(self.species):
            j = first.setdefault(s.name, i)
            if s.textures != self.species[j].textures:
                raise ValueError(f"species[{i}] ({s.name}) names other textures than species[{j}]: "
                                 "the leaf atlas holds one set of textures per species name")
        return self


class Release(StrictModel):
    """When an emitter lets its leaves go (defoliation)."""

    start_s: float = Field(0.0, allow_inf_nan=False, description="Seconds after the shot's first frame when the first leaf falls; "
                           "negative (down to -simulation.preroll_s) for leaves that fall before the shot.")
    end_s: float = Field(4.0, allow_inf_nan=False, description="Seconds after the shot's first frame when the last leaf falls "
                         "(>= -simulation.preroll_s).")
    profile: Literal["uniform", "ramp_up", "ramp_down"] = Field(
        "uniform", description="Release-time density over the window: constant, rising or falling linearly.")
    prerelease_sway_m: float = Field(0.01, ge=0, description="Amplitude of the sway of attached leaves, metres.")
    fraction: float = Field(1.0, ge=0, le=1, description="Share of the emitter's leaves that fall in the window "
                            "(each leaf decides from the shot seed and its id); the rest stay on the tree, "
                            "swaying, all shot long.")

    @model_validator(mode="after")
    def _order(self):
        if self.end_s < self.start_s:
            raise _located_error(("end_s",), self.end_s, f"release.end_s ({self.end_s}) is before release.start_s "
                                 f"({self.start_s})")
        return self


ASSET_SUFFIXES = (".ply", ".obj", ".usd", ".usda", ".usdc")


class FromMesh(StrictModel):
    """A tree asset whose leaf cards become the emitter's leaves; the rest of it is set geometry."""

    file: str = Field(description="PLY, OBJ or USD (.usd/.usda/.usdc) file, relative to the shot file.")
    cards: str | None = Field(None, description="Which faces are leaf cards. PLY/OBJ: the quad faces (unset "
                              "or 'quads'; triangles and other polygons are bark). USD (required): the path of "
                              "a Mesh prim whose faces (quads) are cards, or of a PointInstancer whose points are "
                              "cards (each the unit quad +-0.5 in local x and z, normal +y, stem at +z, as leafpipe's cache writes it, through the point's scales, "
                              "orientations and positions); every other Mesh prim is bark. Card corners: stem-left, stem-right, tip-right, "
                              "tip-left (as `leafpipe asset tree` writes them).")
    colour: Colour = Field(BARK_SRGB, description="Albedo (sRGB) of the bark (the asset's non-card geometry, "
                           "object `<name>_bark` in renders and the USD cache).")
    translate: Translate = Field((0.0, 0.0, 0.0), description="Translation, metres.")
    rotate_deg: Vec3 = Field((0.0, 0.0, 0.0), description="Rotation [rx, ry, rz], degrees, as set[].rotate_deg "
                             "(R = Rz Ry Rx, after scale and before translate).")
    scale: PosFloat = Field(1.0, le=MAX_SCALE, description="Uniform scale (the asset's units to metres); "
                            "every placed card corner and bark vertex lies within +-1e6 m.")

    @model_validator(mode="after")
    def _kind(self):
        suffix = Path(self.file).suffix.lower()
        if suffix not in ASSET_SUFFIXES:
            raise ValueError(f"from_mesh.file must be one of {', '.join(ASSET_SUFFIXES)} (got {suffix or 'no suffix'})")
        if suffix in (".ply", ".obj") and self.cards not in (None, "quads"):
            raise ValueError(f"from_mesh.cards must be unset or 'quads' for a {suffix} file (got {self.cards!r})")
        if suffix not in (".ply", ".obj") and not (self.cards or "").startswith("/"):
            raise ValueError(f"from_mesh.cards must be a USD prim path (/...) for a {suffix} file "
                             f"(got {self.cards!r})")
        return self


class Emitter(StrictModel):
    """A tree canopy: an ellipsoid volume where leaves hang before release, or the leaf cards of an
    asset (``from_mesh``). Exactly one of (``center`` and ``radii``) or ``from_mesh``."""

    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", description="Identifier (letters, digits, underscore).")
    center: Vec3 | None = Field(None, description="Centre of the canopy ellipsoid, metres (Y up); with radii, "
                                "unless from_mesh.")
    radii: tuple[PosFloat, PosFloat, PosFloat] | None = Field(None, description="Semi-axes of the canopy "
                                                               "ellipsoid, metres; with center, unless from_mesh.")
    from_mesh: FromMesh | None = Field(None, description="Leaves from an asset's leaf cards instead of an "
                                       "ellipsoid: each card is one leaf (its centre, orientation and size on "
                                       "the tree). Such an emitter holds exactly its card count of leaves (leaf "
                                       "ids 0.. go to the cards of these emitters in shot order; weight does not "
                                       "apply) and draws no trunk. With leaves.count below all the cards' count "
                                       "(a light preview), a uniform subset of the cards holds the leaves and "
                                       "the ellipsoid emitters hold none.")
    weight: float = Field(1.0, gt=0, description="Relative share of the leaves this canopy holds (ellipsoids: "
                          "of the leaves left after the from_mesh cards).")
    release: Release = Field(default_factory=Release, description="Release window and profile.")
    trunk: bool = Field(True, description="Draw a procedural trunk under the canopy in renders (ellipsoids only).")
    species: list[str] | None = Field(None, min_length=1, description="Names of the leaves.species this "
                                      "canopy bears (drawn by their weights among themselves), e.g. [maple] for a "
                                      "maple tree; unset: every species by weight.")

    @model_validator(mode="after")
    def _one_shape(self):
        has_ellipsoid = self.center is not None or self.radii is not None
        if self.from_mesh is not None and has_ellipsoid:
            raise ValueError(f"emitter {self.name}: give either center and radii or from_mesh, not both")
        if self.from_mesh is None and (self.center is None or self.radii is None):
            missing = "center" if self.center is None else "radii"
            raise ValueError(f"emitter {self.name}: {missing} is required (or from_mesh instead of center and radii)")
        return self


class Gust(StrictModel):
    """Optional gust noise added to the wind of Eq. (6)."""

    amplitude: float = Field(0.0, ge=0, description="Gust speed amplitude, m/s (0 disables gusts).")
    frequency_hz: float = Field(0.2, gt=0, description="Typical gust frequency.")
    wavelength_m: float = Field(8.0, gt=0, description="Spatial scale of gusts along the wind.")


class WindKey(StrictModel):
    """A wind keyframe: multipliers of the prevailing speed and of the gust strength, and the
    direction, at a time (smoothstep-interpolated between keys, held before the first and after the
    last)."""

    time_s: float = Field(allow_inf_nan=False, description="Seconds after the shot's first frame (>= -simulation.preroll_s).")
    speed: float = Field(1.0, ge=0, description="Multiplier of wind.base_speed_mps at this time.")
    strength: float = Field(1.0, ge=0, description="Multiplier of wind.strength at this time.")
    direction: Vec3 | None = Field(None, description="Where the wind blows towards at this time (as "
                                   "wind.direction; default wind.direction). Its horizontal angle is "
                                   "interpolated the shortest way round.")

    @field_validator("direction")
    @classmethod
    def _dir(cls, v):
        if v is not None and abs(v[0]) + abs(v[2]) < 1e-6:
            raise ValueError("wind.keys[].direction must have a horizontal (x or z) component")
        return v


class Wind(StrictModel):
    """Wind: a prevailing speed along a direction plus Eq. (6) as the gust term (docs/motion-model.md)."""

    strength: float = Field(1.0, ge=0, description="F_W of Eq. (6), m/s: amplitude of the gust fluctuation; relative to base_speed_mps it is soft-bounded below 0.8, so the wind never reverses.")
    base_speed_mps: float = Field(0.5, ge=0, description="Prevailing (mean) speed along direction (Eq. (6)'s constant, the paper's 0.5 m/s); 0 is calm whatever strength.")
    direction: Vec3 = Field((1.0, 0.0, 0.0), description="Where the wind blows towards (not where it comes from): [1, 0, 0] carries leaves to +X. Projected to horizontal and normalised. See docs/images/conventions.png.")
    gust: Gust = Field(default_factory=Gust, description="Gust noise.")
    wavelength_m: PosFloat = Field(4.0, description="Eq. (6)'s spatial argument is 2 pi s / wavelength_m, "
                                   "s = height + 0.618 x cross-wind position, metres (divergence-free).")
    response_time_s: PosFloat = Field(0.3, description="Drag time constant: a leaf's drift velocity "
                                      "relaxes to W_I V_W with this time constant (starts from rest).")
    keys: list[WindKey] = Field(default_factory=list, description="Wind keyframes over time, "
                                "sorted by time_s (empty: constant speed and strength).")

    @field_validator("direction")
    @classmethod
    def _dir(cls, v):
        if abs(v[0]) + abs(v[2]) < 1e-6:
            raise ValueError("wind.direction must have a horizontal (x or z) component")
        return v

    @field_validator("keys")
    @classmethod
    def _keys(cls, v):
        times = [k.time_s for k in v]
        if any(b <= a for a, b in zip(times, times[1:], strict=False)):
            raise ValueError("wind.keys must be sorted by strictly increasing time_s")
        return v


def _usd_prim_rule(suffix: str, prim: str | None) -> None:
    """A USD file needs a Mesh prim path, a PLY/OBJ file none (an error located at ``prim``)."""
    if suffix in (".ply", ".obj") and prim is not None:
        raise _located_error(("prim",), prim, f"a prim path is for USD files only, not a {suffix} file",
                             expected="no prim")
    if suffix not in (".ply", ".obj") and not (prim or "").startswith("/"):
        raise _located_error(("prim",), prim, f"a {suffix} file needs the path of the Mesh prim to read",
                             expected="a prim path /...")


def _check_mesh_suffix(value: str) -> str:
    suffix = Path(value).suffix.lower()
    if suffix not in ASSET_SUFFIXES:
        raise ValueError(f"mesh file must be one of {', '.join(ASSET_SUFFIXES)} (got {suffix or 'no suffix'})")
    return value


MeshPath = Annotated[str, AfterValidator(_check_mesh_suffix)]
PRIM_DOC = "USD files only (required there): the path of the Mesh prim to read, through its world transform."


HOLDOUT_DOC = ("A holdout (matte) for compositing over a plate: it hides what is behind it and "
               "catches the leaves' shadows (the EXR's shadow layer), but the camera sees it black with "
               "alpha 0 and no Cryptomatte coverage; leaves in front of it, and the light it bounces onto "
               "them, are as without the flag. For the ground, the far ground to the horizon is held out too.")


class GroundMesh(StrictModel):
    """A terrain mesh: every face of a PLY/OBJ file, or one Mesh prim of a USD file."""

    file: MeshPath = Field(description="PLY, OBJ or USD (.usd/.usda/.usdc) file, relative to the shot file. "
                           "It may be open (a sheet): leaves collide with its surface.")
    prim: str | None = Field(None, description=PRIM_DOC)
    translate: Translate = Field((0.0, 0.0, 0.0), description="Translation, metres (ground.height is added to y).")
    rotate_deg: Vec3 = Field((0.0, 0.0, 0.0), description="Rotation [rx, ry, rz], degrees, as set[].rotate_deg.")
    scale: PosFloat = Field(1.0, le=MAX_SCALE, description="Uniform scale (the file's units to metres).")

    @model_validator(mode="after")
    def _prim(self):
        _usd_prim_rule(Path(self.file).suffix.lower(), self.prim)
        return self


class Heightmap(StrictModel):
    """A height field: a greyscale image over a square centred at the origin (its top row at -Z,
    its left column at -X), one vertex per pixel, two triangles per cell."""

    file: str = Field(description="16-bit or 8-bit greyscale PNG (value / 65535 or / 255) or EXR (channel Y, "
                      "else R, else its first; values as they are, any finite value), relative to the shot "
                      "file; 2 to 4096 pixels a side.")
    size_m: PosFloat = Field(description="Side of the square the image covers, metres (a non-square image is "
                             "stretched over it).")
    height_m: float = Field(ge=0, allow_inf_nan=False, description="Height of a pixel value of 1 above "
                            "ground.height, metres.")

    @field_validator("file")
    @classmethod
    def _suffix(cls, v):
        if Path(v).suffix.lower() not in (".png", ".exr"):
            raise ValueError("a height map must be a .png or .exr file")
        return v


class Ground(StrictModel):
    """The ground leaves land on: the flat plane at ``height`` (the default), a mesh or a height
    field. A terrain renders as object ``ground`` and is ``/World/Ground`` in the USD cache; the
    simulation's flat-plane landing then lies at its lowest point."""

    height: float = Field(0.0, description="Ground plane height (y), metres; with a terrain, added to its heights.")
    size_m: PosFloat = Field(40.0, description="Width of the square flat ground in renders and caches (not "
                             "used by a terrain).")
    colour: Colour = Field("#4b5a2c", description="Ground albedo (sRGB hex or [r, g, b]); the USD cache gets it as linear Rec.709 (displayColor and a UsdPreviewSurface diffuseColor).")
    texture: Literal["none", "lawn"] = Field("none", description="Render texture of the ground: 'none' (the "
                                             "flat colour), 'lawn' (a solid procedural lawn: the colour varied "
                                             "towards dry grass in patches of metres to tens of metres, fine "
                                             "tufts and a normal map; the colour stays its mean). Renders only; "
                                             "the USD cache keeps the colour.")
    settle_time_s: PosFloat = Field(0.35, description="Time a landed leaf takes to settle flat.")
    mesh: GroundMesh | None = Field(None, description="The ground as a mesh instead of the plane (not with heightmap).")
    heightmap: Heightmap | None = Field(None, description="The ground as a height field instead of the plane "
                                        "(not with mesh): y = height + value x height_m.")
    holdout: bool = Field(False, description=HOLDOUT_DOC)

    @model_validator(mode="after")
    def _one_terrain(self):
        if self.mesh is not None and self.heightmap is not None:
            raise _located_error(("heightmap",), ["mesh", "heightmap"], "ground.mesh and ground.heightmap are "
                                 "mutually exclusive", expected="one of them")
        return self


class CameraKey(StrictModel):
    """A camera keyframe (linearly interpolated between keys)."""

    frame: int = Field(description="Frame of the key.")
    position: Vec3 = Field(description="Camera position, metres.")
    target: Vec3 = Field(description="Point the camera looks at.")


USD_SUFFIXES = (".usd", ".usda", ".usdc")
#: Camera keys a ``camera.usd`` camera gives itself (refused beside it).
USD_CAMERA_GIVES = ("position", "target", "up", "focal_length_mm", "sensor_width_mm", "f_stop",
                    "focus_distance_m", "near_clip_m", "far_clip_m", "keyframes")


class CameraUsd(StrictModel):
    """A matchmove camera: an animated ``UsdGeom.Camera`` prim of a USD file (leafpipe/scene/usdcamera.py)."""

    file: str = Field(description="USD file (.usd/.usda/.usdc), relative to the shot file.")
    prim: str = Field(pattern=r"^/", description="Path of the Camera prim. Its world transform (parents "
                      "composed, roll included), focalLength, horizontal/verticalAperture and their offsets "
                      "(mm), focusDistance, fStop (depth of field when > 0) and clippingRange are read at "
                      "time code frame x timeCodesPerSecond / fps; sub-frames interpolate between time codes "
                      "as USD does. Every shot frame must lie within its time samples; motion-blur sub-frames "
                      "and the frame after the last (motion vectors) beyond them hold the end values. The "
                      "horizontal aperture spans the image width; the vertical extent follows the resolution.")

    @field_validator("file")
    @classmethod
    def _suffix(cls, v):
        if Path(v).suffix.lower() not in USD_SUFFIXES:
            raise ValueError(f"a USD camera file must be one of {', '.join(USD_SUFFIXES)} "
                             f"(got {Path(v).suffix or 'no suffix'})")
        return v


class Camera(StrictModel):
    """A perspective camera with optional thin-lens depth of field, or a matchmove camera from USD."""

    position: Vec3 = Field((0.0, 1.6, 9.0), description="Camera position, metres (on the flat ground: "
                           "above ground.height).")
    target: Vec3 = Field((0.0, 2.0, 0.0), description="Point the camera looks at.")
    up: Vec3 = Field((0.0, 1.0, 0.0), description="Up vector.")
    focal_length_mm: PosFloat = Field(35.0, description="Focal length in mm.")
    sensor_width_mm: PosFloat = Field(36.0, description="Horizontal film aperture in mm.")
    f_stop: float = Field(0.0, ge=0, description="Aperture f-number for depth of field (0 = pinhole).")
    focus_distance_m: PosFloat = Field(9.0, description="Focus distance for depth of field.")
    ev100: float | None = Field(None, ge=-10, le=25, allow_inf_nan=False, description=(
        "Camera exposure value at ISO 100 (sunny day about 15, low sun 12-13, shade 11). The render "
        "scales the sky's radiance (1 unit = 76 000 nits, see lighting) by 1 / (1.2 x 2^EV100), "
        "ISO 12232's saturation-based exposure; previews show it (outputs.preview.exposure_ev trims it) "
        "and the USD camera's `exposure` is its log2. Not given: from iso, shutter_s and f_stop when "
        "shutter_s is given, else no scaling (the EXR holds the sky's units)."))
    iso: PosFloat = Field(100.0, description="Sensor sensitivity (with shutter_s): EV100 = log2(f_stop^2 / "
                          "shutter_s) - log2(iso / 100).")
    shutter_s: PosFloat | None = Field(None, description="Exposure time in seconds (with iso and f_stop, "
                                       "instead of ev100; the motion blur keeps render.motion_blur).")
    near_clip_m: PosFloat = Field(0.05, description="Near clip.")
    far_clip_m: PosFloat = Field(1000.0, description="Far clip.")
    keyframes: list[CameraKey] = Field(default_factory=list, description=(
        "Optional animation; overrides position/target when given. Keys lie at distinct frames within "
        "frames.start..frames.end; outside, only the nearest key before the first frame and the nearest "
        "after the last, each with a key on the shot's side of it (they shape the motion into the first "
        "and out of the last frame: motion blur, motion vectors). On the flat ground, every camera "
        "position is above ground.height."))
    usd: CameraUsd | None = Field(None, description="Read the camera from a USD Camera prim instead "
                                  f"(its pose and lens: not with {', '.join(USD_CAMERA_GIVES)}).")

    @field_validator("keyframes")
    @classmethod
    def _distinct(cls, v):
        frames = [k.frame for k in v]
        for i, f in enumerate(frames):
            if f in frames[:i]:
                raise _located_error((i, "frame"), f, f"two camera keys at frame {f}")
        return v

    @model_validator(mode="after")
    def _usd_alone(self):
        if self.usd is not None:
            for k in USD_CAMERA_GIVES:
                if k in self.model_fields_set:
                    raise _located_error((k,), getattr(self, k) if k != "keyframes" else "[...]",
                                         "camera.usd gives the camera's pose and lens: this key cannot be "
                                         "used beside it", expected="no such key with camera.usd")
        return self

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
        if self.shutter_s is not None and self.ev100 is not None:
            raise _located_error(("shutter_s",), self.shutter_s, "camera.ev100 and camera.shutter_s both set",
                                 expected="one of them")
        if self.shutter_s is not None and self.f_stop <= 0:
            raise _located_error(("shutter_s",), self.shutter_s, "camera.shutter_s needs camera.f_stop > 0 "
                                 "for the exposure", expected="an f_stop")
        return self


class Lighting(StrictModel):
    """Sun and sky (Mitsuba `sunsky`, rotated for Y up) or an HDR environment map."""

    type: Literal["sunsky", "envmap"] = Field("sunsky", description="Light rig.")
    sun_elevation_deg: float = Field(18.0, ge=-10, le=90, description="Sun elevation above the horizon.")
    sun_azimuth_deg: float = Field(235.0, description="Sun azimuth in degrees, measured in the ground plane from +Z towards +X (0 = sun towards +Z, 90 = towards +X; shadows point the opposite way). See docs/images/conventions.png.")
    turbidity: float = Field(3.0, ge=1, le=10, description="Atmospheric turbidity of the sky model.")
    sun_scale: float = Field(1.0, ge=0, description="Sun radiance multiplier. The USD cache's normalized UsdLux DistantLight gets the sunsky sun's illuminance in lux (1 Mitsuba unit = 76 000 lux: a zenith sun at turbidity 3 and sun_scale 1 gives 100 000 lux), angle 0.53 deg.")
    sky_scale: float = Field(1.0, ge=0, description="Sky radiance multiplier. The USD cache gets a uniform DomeLight whose luminance (nits) gives a horizontal surface the sky's irradiance.")
    envmap: str | None = Field(None, description="HDR environment map (path relative to the shot) when type is envmap.")
    envmap_scale: float = Field(1.0, ge=0, description="Environment radiance multiplier (the USD cache's DomeLight, textured with the map, gets 76 000 nits per unit).")
    background: Literal["visible", "hidden"] = Field("visible", description="What the camera sees where no "
        "surface is: 'visible' the sky or map (and the far ground below the horizon) in RGB with alpha 0; "
        "'hidden' black with alpha 0, for a plate (the sky and sun, or the map, still light the scene).")

    @model_validator(mode="after")
    def _env(self):
        if self.type == "envmap" and not self.envmap:
            raise ValueError("lighting.envmap is required when lighting.type is 'envmap'")
        return self


class Backdrop(StrictModel):
    """A distant tree line round the set: a ring of rolling crowns that breaks the horizon (render only)."""

    distance_m: PosFloat = Field(160.0, description="Radius of the ring round the camera's first position, metres.")
    height_m: PosFloat = Field(14.0, description="Typical height of the crowns, metres (they vary from 0.7 to 1.1 "
                               "times it).")
    colour: Colour = Field("#2a3a1e", description="Albedo of the tree line (sRGB).")


class World(StrictModel):
    """What lies past the set: a distant tree line and aerial perspective (render only; the USD cache
    keeps the set)."""

    backdrop: Backdrop | None = Field(None, description="A distant tree line (object `backdrop`); none by default.")
    haze_distance_m: float = Field(0.0, ge=0, allow_inf_nan=False, description=(
        "Aerial perspective: a surface d metres from the camera shows exp(-d / haze_distance_m) of itself "
        "and the rest the sky's radiance near the horizon (as haze); the ground beyond the edge is all haze. "
        "0 disables it; the AOVs are not hazed."))


class MotionBlur(StrictModel):
    """Motion blur from sub-frame samples (Mitsuba 3.9.1 has none of its own)."""

    shutter_deg: float = Field(180.0, ge=0, le=360, description="Shutter angle; 0 disables motion blur.")
    samples: int = Field(3, ge=1, le=64, description="Sub-frame times across the shutter interval.")


class Adaptive(StrictModel):
    """Adaptive sampling: pixels stop once their error estimate (two half-buffers) is below ``threshold``."""

    threshold: float = Field(0.0, ge=0, le=1, description="Per-pixel relMSE estimate (variance of the pixel's mean "
                             "over (value^2 + 0.01), from two half-buffers, averaged over 3x3 and dilated) below which "
                             "a pixel stops; 0 disables adaptive sampling (every pixel gets render.spp).")
    min_spp: int = Field(8, ge=2, le=65536, description="Samples every pixel gets before its error is estimated "
                         "(split across motion-blur samples as render.spp).")
    max_spp: int = Field(64, ge=2, le=65536, description="Samples a pixel gets at most.")

    @model_validator(mode="after")
    def _order(self):
        if self.max_spp < self.min_spp:
            raise ValueError(f"max_spp ({self.max_spp}) must be >= min_spp ({self.min_spp})")
        return self


class Simplify(StrictModel):
    """Stochastic simplification of small leaves (Cook et al. 2007): a per-leaf-stable subset of the leaves smaller
    than ``size_px`` is rendered, enlarged to keep their coverage (docs/simplification.md)."""

    enabled: bool = Field(False, description="Thin out the leaves whose projected size, over the blur footprint "
                          "(pixel, depth-of-field circle and motion streak), is below size_px.")
    size_px: float = Field(1.0, gt=0, le=64, description="Relative size (pixels of the blur footprint) below which "
                           "leaves are thinned: a leaf of relative size r is kept with probability (r / size_px)^2.")
    min_keep: float = Field(0.1, gt=0, le=1, description="The least fraction kept (survivors are at most "
                            "1 / min_keep times larger in area).")
    fade: float = Field(0.2, gt=0, le=1, description="Width (in keep probability) over which a leaf shrinks away "
                        "instead of vanishing, so no leaf pops from frame to frame.")
    contrast: bool = Field(True, description="Pull the survivors' tints towards the mean tint by sqrt(keep) so the "
                           "pixel-to-pixel tint variance of many sub-pixel leaves is kept (Cook et al. 2007, sec. 4).")


CLAMP_DEFAULT = 10.0   # render.clamp: see benchmarks/README.md (frame) for how it was chosen


class RenderSettings(StrictModel):
    """Path-tracing settings."""

    resolution: tuple[Annotated[int, Field(gt=0, le=16384)], Annotated[int, Field(gt=0, le=16384)]] = Field(
        (960, 540), description="Image width and height in pixels.")
    spp: int = Field(16, gt=0, le=65536, description="Samples per pixel (split across motion-blur samples).")
    max_depth: int = Field(6, ge=1, le=64, description="Maximum path depth.")
    rr_depth: int = Field(5, ge=1, le=64, description="Path depth from which Russian roulette may end a path "
                          "(with probability 1 - min(throughput, 0.95), unbiased; Mitsuba's path default).")
    clamp: float = Field(CLAMP_DEFAULT, ge=0, description="Firefly control: the largest channel value of a sample's indirect radiance (everything after its first scattering), like Arnold's indirect_sample_clamp; 0 disables it.")
    motion_blur: MotionBlur = Field(default_factory=MotionBlur, description="Motion blur.")
    filter: Literal["box", "gaussian", "blackman-harris"] = Field(
        "box", description="Pixel reconstruction filter of the beauty, AOVs and mattes, by importance sampling "
        "(each sample's weight 1, radius 1.5 px for gaussian (sigma 0.5 px) and blackman-harris): what the "
        "denoiser sees.")
    sampler: Literal["sobol", "independent"] = Field(
        "sobol", description="Random numbers of the film, lens and first surface's light and BSDF samples: each "
        "pixel's Owen-scrambled Sobol sequence (stratified: the same estimate with less noise at a given spp; "
        "docs/simplification.md), or independent ones (every frame before render.sampler existed).")
    adaptive: Adaptive = Field(default_factory=Adaptive, description="Adaptive sampling (off by default).")
    simplify: Simplify = Field(default_factory=Simplify, description="Stochastic simplification (off by default).")
    denoise: bool = Field(True, description="Write a `denoised` layer (Intel Open Image Denoise guided by the "
                          "albedo and normal AOVs) beside the raw beauty; previews use it.")


class SetMesh(StrictModel):
    """A piece of set geometry read from a PLY, OBJ or USD file."""

    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", description="Object name (Cryptomatte, USD prim).")
    file: str = Field(description="PLY, OBJ or USD (.usd/.usda/.usdc) file, relative to the shot file.")
    prim: str | None = Field(None, description=PRIM_DOC)
    collide: bool = Field(True, description="Leaves collide with the piece (false: rendered and cached only, "
                          "e.g. a distant piece). Open meshes are fine: leaves collide with surfaces.")
    colour: Colour = Field("#808080", description="Albedo (sRGB); linear Rec.709 displayColor and material in the USD cache.")
    translate: Translate = Field((0.0, 0.0, 0.0), description="Translation, metres.")
    rotate_deg: Vec3 = Field((0.0, 0.0, 0.0), description="Rotation [rx, ry, rz], degrees: about world X, then Y, "
                             "then Z (R = Rz Ry Rx), after scale and before translate; render and USD cache alike.")
    scale: PosFloat = Field(1.0, le=MAX_SCALE, description="Uniform scale; every placed vertex lies "
                            "within +-1e6 m.")
    holdout: bool = Field(False, description=HOLDOUT_DOC)

    @field_validator("file")
    @classmethod
    def _suffix(cls, v):
        if Path(v).suffix.lower() not in ASSET_SUFFIXES:
            raise ValueError(f"set mesh file must be one of {', '.join(ASSET_SUFFIXES)} "
                             f"(got {Path(v).suffix or 'no suffix'})")
        return v

    @model_validator(mode="after")
    def _prim(self):
        _usd_prim_rule(Path(self.file).suffix.lower(), self.prim)
        return self


ExrLayer = Literal["beauty", "depth", "normal", "albedo", "motion", "crypto_leaf", "crypto_object", "shadow"]


class ExrOutput(StrictModel):
    """Multi-layer EXR output."""

    path: str = Field("renders/{shot}/{shot}.####.exr", description="EXR path template; {shot} and #### are replaced "
                      "(exactly one run of #: the frame number).")
    compression: Literal["zip", "dwaa", "piz", "none"] = Field("zip", description="Compression; dwaa applies to the beauty.")
    colour_space: Literal["acescg", "rec709"] = Field("acescg", description="Output colour space (linear).")
    layers: list[ExrLayer] = Field(
        default_factory=lambda: list(typing.get_args(ExrLayer)),
        description="Layers written besides RGBA (shadow: only when the shot has a holdout).")

    @field_validator("path")
    @classmethod
    def _one_placeholder(cls, v):
        problem = template_problem(v)
        if problem:
            raise ValueError(f"the path {problem}")
        return v


class UsdOutput(StrictModel):
    """USD cache output."""

    dir: str = Field("cache/{shot}", description="Cache directory template; {shot} is replaced.")
    format: Literal["usdc", "usda"] = Field("usdc", description="Layer format.")


class PreviewOutput(StrictModel):
    """How ``leafpipe preview`` and ``flipbook`` show the shot (stamped into the EXR header)."""

    exposure_ev: float = Field(0.0, ge=-20, le=20, description="Exposure of previews and review movies, stops "
                               "(header leafpipe/previewExposure; --exposure wins).")
    view: Literal["aces", "standard"] = Field("aces", description="View transform: 'aces' (OpenColorIO's ACES 1.0 "
                                              "SDR Video, sRGB display), 'standard' (sRGB curve, clipped); "
                                              "header leafpipe/previewView; --view wins.")


class Outputs(StrictModel):
    """Where results go (relative paths are relative to the current directory)."""

    exr: ExrOutput = Field(default_factory=ExrOutput, description="EXR sequence.")
    usd: UsdOutput = Field(default_factory=UsdOutput, description="USD cache.")
    preview: PreviewOutput = Field(default_factory=PreviewOutput, description="Previews and review movies.")


PREROLL_MAX_S = 600.0
# Work bounds of a simulation, over its span (simulation.preroll_s plus the shot's frames and one
# frame more, for motion blur and motion vectors past the last frame):
# - wind steps (span / wind_dt_s): a seek to a frame integrates the drift step by step from the
#   simulation start, and every farm chunk seeks. 2^18 steps took about 20 s at 20k leaves here (4 ns
#   a leaf-step; 200k steps in 17 s), 3 hours of simulated time at the default 1/24 s. wind_dt_s = 1e-8
#   with a long pre-roll overflowed the kernels' 32-bit step counter; 2e-7 ran for minutes a chunk.
# - contact steps (span / dt_s): the landing search looks 2^20 contact steps past a leaf's release
#   (sim/contact.py SEARCH_BITS); a leaf landing later than that before the last frame would fall
#   through the ground (dt_s = 1e-5 over the default shot's 23 s put leaves metres off).
MAX_WIND_STEPS = 1 << 18
MAX_CONTACT_STEPS = 1 << 20


class Simulation(StrictModel):
    """Numerical settings of the leaf simulation."""

    dt_s: PosFloat = Field(1.0 / 120.0, le=0.1, description="Ground-contact grid: a leaf lands at the first "
                           "point k dt_s (absolute time) where its lowest vertex is at or below the ground, seconds; "
                           "at most 2^20 steps (the landing search's horizon) over preroll_s + the shot's frames + 1.")
    wind_dt_s: PosFloat = Field(1.0 / 24.0, le=0.1, description="Step of the Eq. (6) wind-drift integration "
                                "(explicit midpoint) on the absolute grid k wind_dt_s, seconds; 1/24 s stays "
                                "within 1 mm of a fine integration after 5 s of flight (tests/test_sim.py). "
                                "A seek integrates from the simulation start: at most 2^18 steps over "
                                "preroll_s + the shot's frames + 1.")
    dataset: str | None = Field(None, description="Motion dataset file (default: the one shipped with leafpipe).")
    preroll_s: float = Field(0.0, ge=0, le=PREROLL_MAX_S, description="Seconds the simulation runs before the "
                             "shot's first frame, so leaves released earlier (release and wind key times "
                             "down to -preroll_s) lie on the ground from the first frame. Seeking to a frame "
                             "integrates the wind drift from the simulation start: cost grows with preroll_s.")


# ----------------------------------------------------------------------------- collision (issue 22)
class Collision(StrictModel):
    """How leaves collide with the set: the ``set[]`` pieces (rest surfaces), the bark of the
    ``from_mesh`` trees and the procedural trunks (deflect only); docs/motion-model.md, collisions."""

    enabled: bool = Field(True, description="Leaves collide with the set pieces, the bark and the trunks "
                          "(false: they fall through them, and only the ground stops them).")
    rest_slope_deg: float = Field(35.0, ge=0.0, le=89.0, description="A leaf touching a set piece where it is "
                                  "flatter than this (degrees from horizontal) comes to rest there and settles "
                                  "flat on it; on steeper parts, and on bark and trunks, it slides or glances off.")
    friction: float = Field(0.3, ge=0.0, lt=1.0, description="Share of a leaf's motion along a surface it "
                            "slides on that contact takes away each step (0: frictionless; below 1, so it never sticks).")


class Shot(StrictModel):
    """A leafpipe shot, schema version 2 (:data:`SCHEMA_VERSION`)."""

    version: Literal[2] = Field(description=(
        f"Schema version of this file ({SCHEMA_VERSION}). Files of version 1 load too, upgraded on "
        "loading (its render.aov_spp, ignored, is dropped); see the schema versions below."))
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
    world: World = Field(default_factory=World, description="The world past the set (backdrop, haze).")
    simulation: Simulation = Field(default_factory=Simulation, description="Simulation.")
    collision: Collision = Field(default_factory=Collision, description="Collisions with the set.")
    outputs: Outputs = Field(default_factory=Outputs, description="Outputs.")

    @model_validator(mode="after")
    def _canopies_above_ground(self):
        for i, e in enumerate(self.emitters):
            if e.from_mesh is None and e.center[1] + e.radii[1] <= self.ground.height:
                raise ValueError(f"emitters[{i}] ({e.name}): the canopy (top at y = {e.center[1] + e.radii[1]:g} m) "
                                 f"lies entirely below the ground (y = {self.ground.height:g} m)")
        return self

    @model_validator(mode="after")
    def _camera_above_ground(self):
        """Every position the camera takes is above the flat ground: its keys' (the path between
        them is a blend of them), else its static position."""
        if self.ground.mesh is not None or self.ground.heightmap is not None or self.camera.usd is not None:
            return self                  # a terrain's surface (a USD camera) is read with its file, not here
        keys = self.camera.keyframes
        poses = [(("camera", "keyframes", i, "position"), k.position) for i, k in enumerate(keys)] if keys \
            else [(("camera", "position"), self.camera.position)]
        for loc, pos in poses:
            if pos[1] <= self.ground.height:
                raise _located_error(loc, list(pos), f"the camera (y = {pos[1]:g} m) is at or below the ground "
                                     f"(ground.height = {self.ground.height:g} m)")
        return self

    @model_validator(mode="after")
    def _camera_keys_in_shot(self):
        """Camera keys lie at the shot's frames; outside them, only the nearest key before the first
        frame and the nearest after the last, each with a key on the shot's side of it: they shape the
        camera's motion into the first and out of the last frame (motion blur, motion vectors). No
        frame of the shot sees any other key."""
        s, e = self.frames.start, self.frames.end
        frames = [k.frame for k in self.camera.keyframes]
        before = max((f for f in frames if f < s), default=None)
        after = min((f for f in frames if f > e), default=None)
        for i, f in enumerate(frames):
            if s <= f <= e:
                continue
            near, inside = (before, any(g >= s for g in frames)) if f < s else (after, any(g <= e for g in frames))
            if f != near:
                why = f"beyond the key at frame {near}"
            elif not inside:
                why = f"with no key {'at or after' if f < s else 'at or before'} frame {s if f < s else e}"
            else:
                continue
            raise _located_error(("camera", "keyframes", i, "frame"), f, f"frame {f} lies outside the shot's "
                                 f"frames {s}:{e}, {why}: no frame of the shot sees it (outside the shot only "
                                 "the nearest key on each side counts, with a key on the shot's side of it)")
        return self

    @model_validator(mode="after")
    def _simulation_bounded(self):
        """The simulation's steps over its span are within :data:`MAX_WIND_STEPS` and
        :data:`MAX_CONTACT_STEPS` (their comment)."""
        sim = self.simulation
        span = sim.preroll_s + (self.frames.count + 1) / float(self.frames.rate)
        for key, dt, most in (("wind_dt_s", sim.wind_dt_s, MAX_WIND_STEPS), ("dt_s", sim.dt_s, MAX_CONTACT_STEPS)):
            if span / dt > most:
                raise _located_error(("simulation", key), dt, f"{span / dt:.3g} steps over the simulation's "
                                     f"{span:g} s (preroll_s and the shot's frames), more than {most}: use "
                                     f"{key} >= {span / most:.3g} s, or a shorter pre-roll or shot")
        return self

    @model_validator(mode="after")
    def _times_after_preroll(self):
        lo = -self.simulation.preroll_s
        times = [(("emitters", i, "release", k), getattr(e.release, k)) for i, e in enumerate(self.emitters)
                 for k in ("start_s", "end_s")]
        times += [(("wind", "keys", i, "time_s"), k.time_s) for i, k in enumerate(self.wind.keys)]
        for loc, t in times:
            if t < lo:
                raise _located_error(loc, t, f"{t:g} s is before the simulation starts, {-lo:g} s before the "
                                     f"first frame (simulation.preroll_s): raise preroll_s or move it later")
        return self

    @model_validator(mode="after")
    def _emitter_species(self):
        known = [s.name for s in self.leaves.species]
        for i, e in enumerate(self.emitters):
            for j, name in enumerate(e.species or []):
                if name not in known:
                    raise _located_error(("emitters", i, "species", j), name, f"no species {name!r} in "
                                         f"leaves.species (there are: {', '.join(dict.fromkeys(known))})")
            if e.species and sum(s.weight for s in self.leaves.species if s.name in e.species) <= 0:
                raise _located_error(("emitters", i, "species"), e.species, "the species this canopy bears "
                                     "all have weight 0 in leaves.species")
        return self

    @model_validator(mode="after")
    def _names(self):
        names = [e.name for e in self.emitters] + [s.name for s in self.set]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"emitter/set names must be unique (duplicated: {', '.join(sorted(dup))})")
        # the objects leafpipe names itself (Cryptomatte objects, USD prims): a set piece may not take one
        taken = {"ground", "leaves", "backdrop"} | {f"{e.name}_{part}" for e in self.emitters for part in ("trunk", "bark")}
        for i, s in enumerate(self.set):
            if s.name in taken:
                raise _located_error(("set", i, "name"), s.name, f"{s.name!r} is the name of an object leafpipe "
                                     "makes (the ground, the leaves, the backdrop, an emitter's trunk or bark): "
                                     "choose another")
        return self
