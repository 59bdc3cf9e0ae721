"""Primitive-motion trajectory dataset (Li et al. 2015, section 4.1, Eqs. 1-3).

The dataset holds, for each of the six primitive motions ``PRIMITIVES = (SD, PT, TC, PF, TH, PS)``
(labels L1..L6) and each of ``V`` variants, one looping record of ``S`` samples
``(v_x, v_y, v_z, w)`` at ``rate_hz``: the leaf's velocity in its local frame (metres per second,
**y up**, so a falling leaf has ``v_y < 0``) and its angular velocity (rad/s) about the local z axis
(the normal of the vertical x-y plane of planar motion). The simulation rotates each leaf's local
frame by a per-leaf heading and reads the records periodically with a per-leaf phase offset
(the Eq. (5) lookup; :func:`sample` is its numpy reference).

How each primitive is made
--------------------------
* **PF, PT, TC** are chained half-period segments of Eq. (1),
  ``v_x = -A_x cos(Ωt)``, ``v_y = -U + A_y sin(2Ωt)``: one segment is the swing between two zeros
  of ``v_x`` (duration ``π/Ω``); in local time ``τ`` it reads ``v_x = s A_x sin(Ωτ)``,
  ``v_y = -U - A_y sin(2Ωτ)`` with direction ``s = ±1``. Each record draws a library of
  ``library_size`` segments by varying ``A_x = a_x U`` and ``A_y = a_y U`` and selects from it as
  the paper says: PF takes segments whose path length is within ``similar_length_tol`` of a base
  segment, in alternating directions (so it is Eq. (1) itself when all are alike); PT takes such
  segments all in the same direction (the side-gliding of a tumbling leaf); TC takes random
  segments of random durations and random directions. ``U`` is constant within a record, so at
  every joint ``v_x = 0`` and ``v_y = -U`` on both sides: the velocity is continuous. Motion is in
  the x-y plane (``v_z = 0``). Each record adds a constant **glide** ``G = g U`` to ``v_x`` (``g``
  from ``*_glide_ratio``): a falling plate glides sideways at tens of degrees (Andersen et al. 2005),
  which Eq. (1)'s alternating swings alone never do on average.
* **TH, PS** are the analytic derivatives of Eq. (2), ``x = A_e cos(Ωt)(1 + E_e sin(kΩt))``,
  ``z = A_e sin(Ωt)(1 + E_e sin(kΩt))``, ``y = h - Ut``; PS: ``E_e ≈ 0``, ``k = 1`` (a helix of
  radius ``A_e`` and pitch ``2πU/Ω``); TH: ``E_e ≈ 1``, ``k = 4`` (radius spans ``A_e(1 ± E_e)``).
* **SD** is uniform descent ``-U`` plus a small smooth periodic disturbance: a random Fourier series
  of the record's harmonics up to ``sd_disturbance_max_hz`` with 1/h amplitudes, RMS
  ``sd_disturbance`` * U per component, no mean; plus a steady glide ``G = g U`` along +x.

Angular velocity, Eq. (3)
-------------------------
``dw/dt = -k_a w - (3πρV²/l) cos(α+θ) sin(α+θ)``, ``dθ/dt = w``, integrated with classical RK4 at
``dt = 1/(rate_hz * ode_substeps)`` (1/960 s by default; physics-notes: RK4 at 1/240 s is within
1e-3 rad of a fine solution for ``ω₀ = V sqrt(3πρ/l) <= 60`` rad/s, i.e. ``ω₀ dt <= 0.25``; here
``ω₀ <= 175`` rad/s, ``ω₀ dt <= 0.18``). Choices (the paper does not give values):

* ``V = sqrt(v_x² + v_y²)``, the speed in the x-y plane of the primitive's own velocity, as the
  paper defines it. For TH/PS, whose x-y projection is not their plane of motion, ``V = |v|`` and
  the flow angle is taken in the vertical plane through the velocity (so PS, a steady banked
  helix, has ``w ≈ 0`` and TH rocks at ``kΩ``).
* ``α = φ + π/2`` with ``φ = atan2(v_y, v_x)`` the flow angle of that velocity (Tanabe & Kaneko
  1994 measure α from the velocity); the ``π/2`` makes the stable state ``α + θ = 0`` broadside to
  the flow, as thin plates fall (physics-notes marks TK's sign conventions unverified; the offset
  does not change ``w``). The torque is π-periodic in ``α``, so no unwrapping is needed. For PT a
  tumbling drift ``-2π f t`` is added to ``α``: the stable angle
  ``θ = -α`` then turns one revolution per segment, so the leaf tumbles at ``f`` rev/s with
  ``w > 0`` (the sense that sends a falling plate towards ``+x``, where PT glides; Maxwell's
  observation reported by Andersen et al. 2005).
* ``ρ = 40`` (dimensionless fluid-to-plate coefficient of Tanabe & Kaneko's reduced model; with
  ``l`` it only sets ``ω₀``), ``l = 0.06`` m (a 6 cm leaf, inside the 3-10 cm of the
  flutter-frequency estimate), so ``ω₀ ≈ 79 V`` rad/s (18-175 rad/s here) stays well above the
  1-3 Hz forcing; ``k_a = 25`` 1/s (damping ratio 0.1-0.7). With weaker torque or damping
  (tried: ρ = 4-23, k_a = 5-20) the leaf slips out of the flow at 2.5-2.75 Hz and ``w`` is no
  longer periodic; with these values every record locks onto one periodic orbit (PF/TC/TH/PS/SD:
  mean ``w`` = 0; PT: mean ``w`` = 2π f).

Looping: velocities are exactly periodic, each record being an integer number of periods (all
frequencies are multiples of ``1/record_s``; TC's random segment durations are rescaled to fill
the record). ``w`` is integrated from rest over ``warmup_records`` records of the periodic drive,
so it settles on its periodic orbit, and the last window ``[0, T]`` is kept; the residual mismatch
``w(0) - w(T)`` (typically < 1e-6 rad/s) is removed by a linear ramp over the window, so ``w`` is
continuous across the wrap.

Physical scale (physics-notes.md)
---------------------------------
The records are falls of a reference plate of ``reference_mass_per_area_gsm`` = 80 g/m² (the paper
plates of Howison, Hughes & Iida 2020, whose 440 still-air falls descend at 0.67-0.90 m/s p10-p90 over
their first metre, median 0.75); the simulation scales a leaf's motion by sqrt(sigma / 80) for its
species' mass per area sigma (broadside terminal speed sqrt(2 sigma g / (rho_air C_D)), 1.06 m/s at
80 g/m² with C_D = 1.17). Every primitive descends at 0.72-0.92 m/s, 0.68-0.87 of that terminal
speed: fluttering and gliding plates fall slower than a broadside one (Pesavento & Wang 2004), and
the measured plates' speeds spread only +-10 % whatever their motion. (The earlier ranges, PF
0.35-0.65 and SD 0.8-1.5 m/s, spread the leaves twice as wide as the plates.) Flutter
frequency 1.6-2.9 Hz for 3-10 cm leaves (*derived*, pendulum scaling), the paper's Fig. 3 uses
Ω = 9.8 rad/s (1.56 Hz): PF 1.25-2.0 Hz. Tumbling 1-2.5 rev/s (Mahadevan et al. 1999 scaling):
PT 1-2.5 Hz. Lateral half-swing ``A_x/Ω`` of 5-10 cm (about one leaf length) and glide angles of
tens of degrees (Andersen et al. 2005): ``A_x/U`` in 0.9-1.2 (PF, TC), 0.6-1.0 (PT), glide
``G/U`` 0.2-0.8 (SD 0.4-0.8), which put the first metre's sideways travel (median 0.38 of the drop) and path
length (1.28 of it) where the plates' are. Spiral/helical rotation 0.6-1.25 Hz with radii of 4 to
14 cm. All values live in :class:`DatasetParams`.

Files
-----
:func:`save_dataset` writes an uncompressed ``.npz`` (members with a fixed 1980-01-01 timestamp,
so a rebuild is bit-for-bit identical on the same platform) holding the format version, the params
as JSON and the sha256 of the sample bytes; :func:`load_dataset` checks all of them and raises
:class:`~leafpipe.errors.DatasetError` naming the file.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import Field, model_validator

from leafpipe.errors import DatasetError
from leafpipe.config.base import StrictModel

PRIMITIVES: tuple[str, ...] = ("SD", "PT", "TC", "PF", "TH", "PS")
"""Primitive motions in label order L1..L6 (index = label - 1)."""

FORMAT_VERSION = 1
"""Version of the ``.npz`` layout written by :func:`save_dataset`."""

DATA_FILE_NAME = "motion_dataset.npz"


def _shipped_path() -> Path:
    """The shipped dataset: ``dataset/`` of this checkout, else the copy the wheel carries
    (``leafpipe/_dataset/``, mapped from ``dataset/`` by pyproject.toml)."""
    checkout = Path(__file__).resolve().parents[2] / "dataset" / DATA_FILE_NAME
    if checkout.is_file():
        return checkout
    return Path(__file__).resolve().parents[1] / "_dataset" / DATA_FILE_NAME


DEFAULT_PATH = _shipped_path()
"""The shipped dataset: ``dataset/motion_dataset.npz`` of the checkout (``leafpipe/_dataset/`` in the wheel)."""

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_MEMBERS = ("version", "samples", "rate_hz", "mean_descent", "frequency_hz", "params_json", "sha256")

Range = tuple[float, float]
GLIDE_DEFAULTS: dict[str, Range] = {"pf": (0.2, 0.8), "pt": (0.1, 0.4), "tc": (0.2, 0.8)}


class DatasetParams(StrictModel):
    """Every parameter of the motion dataset (ranges are ``(low, high)``, drawn uniformly per variant)."""

    seed: int = Field(20150601, ge=0, lt=2**64, description="Seed of the PCG64 generator of the build.")
    rate_hz: float = Field(120.0, gt=0, description="Sample rate of the records [Hz].")
    record_s: float = Field(8.0, gt=0, description="Length of one looping record [s]; "
                            "record_s * rate_hz must be an integer.")
    variants: int = Field(8, ge=1, le=64, description="Records (variants) per primitive.")
    ode_substeps: int = Field(8, ge=1, description="RK4 steps of Eq. (3) per sample "
                              "(step = 1 / (rate_hz * ode_substeps) s).")
    warmup_records: int = Field(3, ge=1, description="Records of periodic drive integrated before "
                                "the kept window, so w settles on its periodic orbit.")
    # Eq. (3)
    rho: float = Field(40.0, gt=0, description="rho of Eq. (3), dimensionless fluid-to-plate "
                       "coefficient (Tanabe & Kaneko 1994); sets w0 = V sqrt(3 pi rho / l).")
    leaf_length_m: float = Field(0.06, gt=0, description="l of Eq. (3), leaf length [m].")
    k_a_per_s: float = Field(25.0, ge=0, description="k_a of Eq. (3), rotational damping [1/s].")
    tilt_gain: float = Field(0.45, gt=0, le=1, description="Eq. (3) target: the stable tilt is this "
                             "fraction of the flow angle's deviation from vertical (1: broadside to the "
                             "flow, as printed; < 1 keeps leaves closer to face down).")
    band_limit_hz: float = Field(5.0, gt=0, description="Every record is low-passed (Fourier "
                                 "truncation of the periodic record) to this frequency [Hz]: nothing "
                                 "a 24 fps shot with motion-blur sub-frames cannot resolve.")
    # Mass per area: the records' descent speeds are a reference leaf's
    reference_mass_per_area_gsm: float = Field(80.0, gt=0, description="Mass per area of the leaf whose "
                                               "falls the records are [g/m^2] (80: the paper plates of Howison, "
                                               "Hughes & Iida 2020); a leaf of sigma falls sqrt(sigma / this) "
                                               "times as fast (broadside terminal speed sqrt(2 sigma g / (rho_air C_D))).")
    # SD
    sd_descent_mps: Range = Field((0.78, 0.92), description="SD descent speed U [m/s].")
    sd_glide_ratio: Range = Field((0.4, 0.8), description="SD glide: mean sideways velocity along the "
                                  "record's +x over U (a steady plate descends at a glide angle).")
    sd_disturbance: float = Field(0.04, ge=0, description="SD disturbance RMS per velocity "
                                  "component, as a fraction of U.")
    sd_disturbance_max_hz: float = Field(2.0, gt=0, description="Highest harmonic of the SD "
                                         "disturbance [Hz].")
    # Eq. (1) segments
    library_size: int = Field(64, ge=1, description="Eq. (1) segments drawn per planar record.")
    similar_length_tol: float = Field(0.08, gt=0, description="PF/PT: relative tolerance of "
                                      "'similar' segment path lengths.")
    pf_descent_mps: Range = Field((0.72, 0.86), description="PF mean descent U [m/s].")
    pf_frequency_hz: Range = Field((1.25, 2.0), description="PF flutter frequency Omega/2pi [Hz].")
    pf_ax_ratio: Range = Field((0.9, 1.2), description="PF lateral velocity amplitude A_x / U.")
    pf_glide_ratio: Range = Field(GLIDE_DEFAULTS["pf"], description="PF glide: mean sideways "
                                     "velocity along the record's +x over U (added to Eq. (1)'s v_x).")
    pf_ay_ratio: Range = Field((0.3, 0.6), description="PF vertical velocity amplitude A_y / U (< 1: "
                               "the leaf never rises).")
    pt_descent_mps: Range = Field((0.78, 0.92), description="PT mean descent U [m/s].")
    pt_frequency_hz: Range = Field((1.0, 2.5), description="PT tumbling rate = segment rate "
                                   "Omega/pi [rev/s].")
    pt_ax_ratio: Range = Field((0.6, 1.0), description="PT lateral velocity amplitude A_x / U.")
    pt_glide_ratio: Range = Field(GLIDE_DEFAULTS["pt"], description="PT glide: mean sideways "
                                     "velocity along the record's +x over U (added to Eq. (1)'s v_x).")
    pt_ay_ratio: Range = Field((0.2, 0.6), description="PT vertical velocity amplitude A_y / U.")
    tc_descent_mps: Range = Field((0.72, 0.88), description="TC mean descent U [m/s].")
    tc_frequency_hz: Range = Field((1.0, 2.0), description="TC mean flutter frequency "
                                   "(half the segment rate) [Hz].")
    tc_ax_ratio: Range = Field((0.9, 1.2), description="TC lateral velocity amplitude A_x / U.")
    tc_glide_ratio: Range = Field(GLIDE_DEFAULTS["tc"], description="TC glide: mean sideways "
                                     "velocity along the record's +x over U (added to Eq. (1)'s v_x).")
    tc_ay_ratio: Range = Field((0.1, 0.6), description="TC vertical velocity amplitude A_y / U.")
    tc_duration_jitter: float = Field(0.3, ge=0, lt=1, description="TC segment durations vary by "
                                      "+- this fraction before rescaling to fill the record.")
    # Eq. (2)
    th_descent_mps: Range = Field((0.72, 0.86), description="TH descent speed U [m/s].")
    th_frequency_hz: Range = Field((0.6, 0.9), description="TH rotation frequency Omega/2pi [Hz].")
    th_radius_m: Range = Field((0.04, 0.08), description="TH amplitude A_e [m].")
    th_eccentricity: Range = Field((0.8, 0.95), description="TH E_e (close to 1).")
    th_k: int = Field(2, ge=1, description="TH k (ratio of elliptical to rotation frequency).")
    ps_descent_mps: Range = Field((0.74, 0.88), description="PS descent speed U [m/s].")
    ps_frequency_hz: Range = Field((0.75, 1.25), description="PS rotation frequency Omega/2pi [Hz].")
    ps_radius_m: Range = Field((0.08, 0.14), description="PS radius A_e [m].")
    ps_eccentricity: Range = Field((0.0, 0.02), description="PS E_e (close to 0).")
    ps_k: int = Field(1, ge=1, description="PS k.")

    @model_validator(mode="after")
    def _check(self) -> "DatasetParams":
        samples = self.record_s * self.rate_hz
        if abs(samples - round(samples)) > 1e-9 or round(samples) < 2:
            raise ValueError(f"record_s * rate_hz must be an integer >= 2 (got {samples})")
        for name, value in self:
            if name.endswith(("_mps", "_hz", "_ratio", "_m", "_eccentricity")) and isinstance(value, tuple):
                if not 0 <= value[0] <= value[1]:
                    raise ValueError(f"{name}: expected 0 <= low <= high (got {value})")
        for prefix, per_cycle in (("pf", 1), ("pt", 1), ("tc", 2), ("th", 1), ("ps", 1)):
            low, high = _cycle_range(getattr(self, f"{prefix}_frequency_hz"), self.record_s, per_cycle)
            if low > high:
                raise ValueError(f"{prefix}_frequency_hz: no whole number of cycles fits record_s")
        return self

    @property
    def samples_per_record(self) -> int:
        """``S`` = record_s * rate_hz."""
        return int(round(self.record_s * self.rate_hz))

    @property
    def torque_coef(self) -> float:
        """``3πρ/l`` of Eq. (3) [1/m]."""
        return 3.0 * math.pi * self.rho / self.leaf_length_m


def _cycle_range(freq: Range, record_s: float, per_cycle: int) -> tuple[int, int]:
    """Whole cycle counts n (in units of 1/per_cycle cycles) with n / record_s in the range."""
    lo = max(1, math.ceil(freq[0] * record_s * per_cycle - 1e-9))
    hi = math.floor(freq[1] * record_s * per_cycle + 1e-9)
    return lo, hi


@dataclass(frozen=True, eq=False)
class RecordSpec:
    """Closed-form description of one record (what :func:`record_velocity` evaluates).

    Planar records (PF, PT, TC) use the ``seg_*`` arrays (one entry per Eq. (1) half-period
    segment); TH/PS use ``radius_m``, ``eccentricity``, ``k``, ``omega_rad_s``; SD uses
    ``noise_cos``/``noise_sin`` (shape (H, 3), harmonics 1..H of 1/record_s).
    """

    label: str
    variant: int
    record_s: float
    descent_mps: float
    frequency_hz: float
    tumble_rad_s: float = 0.0
    seg_start_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seg_duration_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seg_ax: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seg_ay: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seg_dir: np.ndarray = field(default_factory=lambda: np.zeros(0))
    glide_mps: float = 0.0
    radius_m: float = 0.0
    eccentricity: float = 0.0
    k: int = 1
    omega_rad_s: float = 0.0
    noise_cos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    noise_sin: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


@dataclass(frozen=True, eq=False)
class MotionDataset:
    """The primitive-motion dataset.

    Attributes:
        samples: float32 (6, V, S, 4): (v_x, v_y, v_z [m/s], w [rad/s]) per primitive, variant, sample.
        rate_hz: sample rate [Hz].
        params: the parameters it was built from.
        version: file format version (:data:`FORMAT_VERSION`).
        mean_descent: (6, V) nominal descent speed U [m/s] (positive).
        frequency_hz: (6, V) nominal oscillation frequency [Hz] (NaN for SD, which has none).
    """

    samples: np.ndarray
    rate_hz: float
    params: DatasetParams
    version: int = FORMAT_VERSION
    mean_descent: np.ndarray = field(default_factory=lambda: np.zeros((6, 0)))
    frequency_hz: np.ndarray = field(default_factory=lambda: np.zeros((6, 0)))

    @property
    def record_duration_s(self) -> float:
        """Length of one record, S / rate_hz [s]."""
        return self.samples.shape[2] / self.rate_hz


# --------------------------------------------------------------------------------------------
# Record construction
# --------------------------------------------------------------------------------------------

def _segment_velocity(tau: np.ndarray, duration: np.ndarray | float, ax: np.ndarray, ay: np.ndarray,
                      direction: np.ndarray | float, descent: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (1) half-period segment in local time tau in [0, duration]: (v_x, v_y)."""
    omega = np.pi / duration
    vx = direction * ax * np.sin(omega * tau)
    vy = -descent - ay * np.sin(2.0 * omega * tau)
    return vx, vy


def _segment_length(duration: float, ax: np.ndarray, ay: np.ndarray, descent: float) -> np.ndarray:
    """Path length of Eq. (1) segments [m] (midpoint rule, 256 points)."""
    tau = (np.arange(256) + 0.5) / 256 * duration
    vx, vy = _segment_velocity(tau[None, :], duration, ax[:, None], ay[:, None], 1.0, descent)
    return np.hypot(vx, vy).mean(axis=1) * duration


def _draw(rng: np.random.Generator, rng_range: Range) -> float:
    return float(rng.uniform(rng_range[0], rng_range[1]))


def _planar_spec(rng: np.random.Generator, p: DatasetParams, label: str, variant: int) -> RecordSpec:
    pre = label.lower()
    descent = _draw(rng, getattr(p, f"{pre}_descent_mps"))
    per_cycle = 2 if label == "TC" else 1
    lo, hi = _cycle_range(getattr(p, f"{pre}_frequency_hz"), p.record_s, per_cycle)
    cycles = int(rng.integers(lo, hi + 1))
    # PF: one Omega period = 2 segments; PT: one segment per revolution; TC: 1 segment per count.
    n_seg = 2 * cycles if label == "PF" else cycles
    freq = cycles / (p.record_s * per_cycle)
    lib_ax = rng.uniform(*getattr(p, f"{pre}_ax_ratio"), size=p.library_size) * descent
    lib_ay = rng.uniform(*getattr(p, f"{pre}_ay_ratio"), size=p.library_size) * descent
    if label == "TC":
        # Random selection: random segments, random durations, random directions.
        pick = rng.integers(0, p.library_size, size=n_seg)
        jitter = rng.uniform(-p.tc_duration_jitter, p.tc_duration_jitter, size=n_seg)
        duration = (1.0 + jitter) / (1.0 + jitter).sum() * p.record_s
        direction = rng.choice(np.array([-1.0, 1.0]), size=n_seg)
    else:
        duration = np.full(n_seg, p.record_s / n_seg)
        length = _segment_length(float(duration[0]), lib_ax, lib_ay, descent)
        pool = np.flatnonzero(np.abs(length - length[0]) <= p.similar_length_tol * length[0])
        pick = rng.choice(pool, size=n_seg)
        if label == "PF":   # similar lengths, opposite (alternating) directions
            direction = np.where(np.arange(n_seg) % 2 == 0, 1.0, -1.0)
        else:               # PT: similar lengths, the same direction
            direction = np.ones(n_seg)
    start = np.concatenate([[0.0], np.cumsum(duration)[:-1]])
    tumble = 2.0 * np.pi * freq if label == "PT" else 0.0
    glide = _draw(rng, getattr(p, f"{pre}_glide_ratio")) * descent
    return RecordSpec(label=label, variant=variant, record_s=p.record_s, descent_mps=descent,
                      frequency_hz=freq, tumble_rad_s=tumble, glide_mps=glide, seg_start_s=start,
                      seg_duration_s=duration, seg_ax=lib_ax[pick], seg_ay=lib_ay[pick],
                      seg_dir=direction)


def _helix_spec(rng: np.random.Generator, p: DatasetParams, label: str, variant: int) -> RecordSpec:
    pre = label.lower()
    descent = _draw(rng, getattr(p, f"{pre}_descent_mps"))
    lo, hi = _cycle_range(getattr(p, f"{pre}_frequency_hz"), p.record_s, 1)
    cycles = int(rng.integers(lo, hi + 1))
    freq = cycles / p.record_s
    return RecordSpec(label=label, variant=variant, record_s=p.record_s, descent_mps=descent,
                      frequency_hz=freq, radius_m=_draw(rng, getattr(p, f"{pre}_radius_m")),
                      eccentricity=_draw(rng, getattr(p, f"{pre}_eccentricity")),
                      k=int(getattr(p, f"{pre}_k")), omega_rad_s=2.0 * np.pi * freq)


def _sd_spec(rng: np.random.Generator, p: DatasetParams, variant: int) -> RecordSpec:
    descent = _draw(rng, p.sd_descent_mps)
    n_harm = max(1, int(math.floor(p.sd_disturbance_max_hz * p.record_s + 1e-9)))
    weight = 1.0 / np.arange(1, n_harm + 1)[:, None]
    a = rng.standard_normal((n_harm, 3)) * weight
    b = rng.standard_normal((n_harm, 3)) * weight
    rms = np.sqrt(0.5 * (a ** 2 + b ** 2).sum(axis=0))          # RMS of each component
    scale = p.sd_disturbance * descent / rms
    glide = _draw(rng, p.sd_glide_ratio) * descent
    return RecordSpec(label="SD", variant=variant, record_s=p.record_s, descent_mps=descent,
                      frequency_hz=float("nan"), glide_mps=glide, noise_cos=a * scale, noise_sin=b * scale)


def record_specs(params: DatasetParams = DatasetParams()) -> tuple[tuple[RecordSpec, ...], ...]:
    """The closed-form description of every record, (6, V) nested tuples, drawn from ``params.seed``."""
    rng = np.random.Generator(np.random.PCG64(params.seed))
    out = []
    for label in PRIMITIVES:
        row = []
        for v in range(params.variants):
            if label == "SD":
                row.append(_sd_spec(rng, params, v))
            elif label in ("TH", "PS"):
                row.append(_helix_spec(rng, params, label, v))
            else:
                row.append(_planar_spec(rng, params, label, v))
        out.append(tuple(row))
    return tuple(out)


def record_velocity(spec: RecordSpec, t_s: np.ndarray) -> np.ndarray:
    """Velocity (N, 3) [m/s] of a record at times ``t_s`` (periodic with ``spec.record_s``)."""
    t = np.mod(np.asarray(t_s, dtype=np.float64), spec.record_s)
    out = np.zeros(t.shape + (3,))
    if spec.label == "SD":
        # Uniform descent with slight, smooth, periodic disturbance.
        h = np.arange(1, spec.noise_cos.shape[0] + 1)
        phase = 2.0 * np.pi * t[:, None] * h[None, :] / spec.record_s
        out[:] = np.cos(phase) @ spec.noise_cos + np.sin(phase) @ spec.noise_sin
        out[:, 1] -= spec.descent_mps
        out[:, 0] += spec.glide_mps
    elif spec.label in ("TH", "PS"):
        # Eq. (2), analytic derivative.
        w, a, e, k = spec.omega_rad_s, spec.radius_m, spec.eccentricity, spec.k
        r = a * (1.0 + e * np.sin(k * w * t))
        dr = a * e * k * w * np.cos(k * w * t)
        out[:, 0] = dr * np.cos(w * t) - r * w * np.sin(w * t)
        out[:, 2] = dr * np.sin(w * t) + r * w * np.cos(w * t)
        out[:, 1] = -spec.descent_mps
    else:
        # Eq. (1), chained half-period segments.
        j = np.clip(np.searchsorted(spec.seg_start_s, t, side="right") - 1, 0, len(spec.seg_start_s) - 1)
        tau = np.clip(t - spec.seg_start_s[j], 0.0, spec.seg_duration_s[j])
        out[:, 0], out[:, 1] = _segment_velocity(tau, spec.seg_duration_s[j], spec.seg_ax[j],
                                                 spec.seg_ay[j], spec.seg_dir[j], spec.descent_mps)
        out[:, 0] += spec.glide_mps
    return out


# --------------------------------------------------------------------------------------------
# Eq. (3): angular velocity
# --------------------------------------------------------------------------------------------

def angular_rhs(theta, w, speed, alpha, k_a: float, torque_coef: float):
    """Right-hand side of Eq. (3): returns ``(dθ/dt, dw/dt)``.

    ``dw/dt = -k_a w - torque_coef V² cos(α+θ) sin(α+θ)`` with ``torque_coef = 3πρ/l``.
    All arguments broadcast (numpy arrays or floats).
    """
    x = alpha + theta
    return w, -k_a * w - torque_coef * speed * speed * np.cos(x) * np.sin(x)


def integrate_angular(speed: np.ndarray, alpha: np.ndarray, dt_s: float, theta0, w0, *,
                      k_a: float, torque_coef: float) -> tuple[np.ndarray, np.ndarray]:
    """Integrate Eq. (3) with classical RK4 at a fixed step.

    Args:
        speed, alpha: the drive V [m/s] and α [rad] sampled every HALF step, shape (2N+1, ...):
            index 2i is time i*dt_s, index 2i+1 is (i+½)*dt_s.
        dt_s: step [s].
        theta0, w0: initial angle [rad] and angular velocity [rad/s], broadcast to speed.shape[1:].
        k_a, torque_coef: Eq. (3) constants (1/s, 3πρ/l in 1/m).

    Returns:
        (theta, w), each (N+1, ...), at times i*dt_s.
    """
    speed = np.asarray(speed, dtype=np.float64)
    alpha = np.asarray(alpha, dtype=np.float64)
    n = (speed.shape[0] - 1) // 2
    if speed.shape[0] != 2 * n + 1 or alpha.shape != speed.shape:
        raise ValueError("speed and alpha must have the same shape (2N+1, ...)")
    theta = np.empty((n + 1,) + speed.shape[1:])
    w = np.empty_like(theta)
    theta[0], w[0] = theta0, w0
    th, om = theta[0].copy(), w[0].copy()
    h = dt_s
    for i in range(n):
        s0, s1, s2 = speed[2 * i], speed[2 * i + 1], speed[2 * i + 2]
        a0, a1, a2 = alpha[2 * i], alpha[2 * i + 1], alpha[2 * i + 2]
        k1t, k1w = angular_rhs(th, om, s0, a0, k_a, torque_coef)
        k2t, k2w = angular_rhs(th + 0.5 * h * k1t, om + 0.5 * h * k1w, s1, a1, k_a, torque_coef)
        k3t, k3w = angular_rhs(th + 0.5 * h * k2t, om + 0.5 * h * k2w, s1, a1, k_a, torque_coef)
        k4t, k4w = angular_rhs(th + h * k3t, om + h * k3w, s2, a2, k_a, torque_coef)
        th = th + h / 6.0 * (k1t + 2.0 * k2t + 2.0 * k3t + k4t)
        om = om + h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
        theta[i + 1], w[i + 1] = th, om
    return theta, w


def angular_drive(spec: RecordSpec, t_s: np.ndarray, tilt_gain: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Drive of Eq. (3) for a record: ``(V, α)`` at times ``t_s`` (see the module docstring)."""
    t = np.asarray(t_s, dtype=np.float64)
    vel = record_velocity(spec, t)
    if spec.label in ("TH", "PS"):
        # Plane of the velocity and the vertical: V = |v|, flow angle below the horizontal.
        horizontal = np.hypot(vel[:, 0], vel[:, 2])
        speed = np.hypot(horizontal, vel[:, 1])
        flow = np.arctan2(vel[:, 1], horizontal)
    else:
        speed = np.hypot(vel[:, 0], vel[:, 1])
        flow = np.arctan2(vel[:, 1], vel[:, 0])
    # alpha + theta = 0 (stable): tilted by tilt_gain of the flow's deviation from vertical
    # (broadside to the flow at gain 1); PT adds its tumbling drift.
    alpha = tilt_gain * (flow + 0.5 * np.pi) - spec.tumble_rad_s * t
    return speed, alpha


def _angular_records(specs: list[RecordSpec], p: DatasetParams) -> np.ndarray:
    """Periodic w (R, S) for a batch of records (warm-up, keep last window, ramp the seam)."""
    s = p.samples_per_record
    sub = p.ode_substeps
    dt = 1.0 / (p.rate_hz * sub)
    n_steps = (p.warmup_records + 1) * s * sub
    t = -p.warmup_records * p.record_s + np.arange(2 * n_steps + 1) * (0.5 * dt)
    drives = [angular_drive(spec, t, p.tilt_gain) for spec in specs]
    speed = np.stack([d[0] for d in drives], axis=1)
    alpha = np.stack([d[1] for d in drives], axis=1)
    w0 = np.array([spec.tumble_rad_s for spec in specs])
    _, w = integrate_angular(speed, alpha, dt, -alpha[0], w0, k_a=p.k_a_per_s,
                             torque_coef=p.torque_coef)
    window = w[p.warmup_records * s * sub::sub].T          # (R, S+1): t = 0 .. T
    ramp = np.arange(s + 1) / s
    window = window + (window[:, :1] - window[:, -1:]) * ramp[None, :]
    return window[:, :s]


def band_limit(samples: np.ndarray, rate_hz: float, limit_hz: float) -> np.ndarray:
    """Periodic records (..., S, 4) with every Fourier component above ``limit_hz`` removed (the
    records loop exactly, so truncating their discrete Fourier series keeps them seamless)."""
    spec = np.fft.rfft(samples, axis=-2)
    freq = np.fft.rfftfreq(samples.shape[-2], 1.0 / rate_hz)
    spec[..., freq > limit_hz, :] = 0.0
    return np.fft.irfft(spec, n=samples.shape[-2], axis=-2)


def build_dataset(params: DatasetParams = DatasetParams()) -> MotionDataset:
    """Generate the primitive-motion dataset deterministically from ``params``."""
    specs = record_specs(params)
    s, nv = params.samples_per_record, params.variants
    t = np.arange(s) / params.rate_hz
    samples = np.zeros((len(PRIMITIVES), nv, s, 4))
    flat = [spec for row in specs for spec in row]
    for spec in flat:
        samples[PRIMITIVES.index(spec.label), spec.variant, :, :3] = record_velocity(spec, t)
    samples[..., 3] = _angular_records(flat, params).reshape(len(PRIMITIVES), nv, s)
    samples = band_limit(samples, params.rate_hz, params.band_limit_hz)
    mean_descent = np.array([[spec.descent_mps for spec in row] for row in specs])
    frequency = np.array([[spec.frequency_hz for spec in row] for row in specs])
    return MotionDataset(samples=samples.astype(np.float32), rate_hz=float(params.rate_hz),
                         params=params, version=FORMAT_VERSION, mean_descent=mean_descent,
                         frequency_hz=frequency)


# --------------------------------------------------------------------------------------------
# Eq. (5) reference lookup
# --------------------------------------------------------------------------------------------

def sample(ds: MotionDataset, label, variant, u) -> np.ndarray:
    """Linearly interpolated record values at periodic position ``u`` (in record lengths, mod 1).

    Args:
        ds: the dataset.
        label: primitive index 0..5 (L1..L6 minus one) or name from :data:`PRIMITIVES`; array-like.
        variant: variant index 0..V-1; array-like.
        u: position in record lengths (wraps modulo 1); array-like. The three broadcast together.

    Returns:
        float64 (N, 4) array of (v_x, v_y, v_z, w), N the broadcast size.
    """
    lab = np.asarray(label, dtype=object)
    lab = np.vectorize(lambda x: PRIMITIVES.index(x) if isinstance(x, str) else int(x),
                       otypes=[np.int64])(lab) if lab.size else lab.astype(np.int64)
    lab, var, pos = np.broadcast_arrays(lab.astype(np.int64), np.asarray(variant, dtype=np.int64),
                                        np.asarray(u, dtype=np.float64))
    lab, var, pos = lab.ravel(), var.ravel(), pos.ravel()
    n_samples = ds.samples.shape[2]
    x = np.mod(pos, 1.0) * n_samples
    i0 = np.floor(x).astype(np.int64)
    frac = (x - i0)[:, None]
    i0 %= n_samples
    i1 = (i0 + 1) % n_samples
    data = ds.samples
    return (1.0 - frac) * data[lab, var, i0].astype(np.float64) + frac * data[lab, var, i1].astype(np.float64)


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------

def _checksum(samples: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(samples, dtype="<f4").tobytes()).hexdigest()


def _write_npz(path: Path, members: dict[str, np.ndarray]) -> None:
    """Write an uncompressed .npz with fixed member timestamps, atomically (temp file + rename)."""
    from leafpipe.atomic import atomic_output

    with atomic_output(path) as tmp:
        with open(tmp, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_STORED) as zf:
            for name, array in members.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(array), allow_pickle=False)
                info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
                info.compress_type = zipfile.ZIP_STORED
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getvalue())
        os.chmod(tmp, 0o644)


def save_dataset(ds: MotionDataset, path: Path | str) -> Path:
    """Write ``ds`` to ``path`` (.npz, bit-for-bit reproducible); returns the path."""
    path = Path(path)
    samples = np.ascontiguousarray(ds.samples, dtype="<f4")
    members = {
        "version": np.array(ds.version, dtype="<i8"),
        "samples": samples,
        "rate_hz": np.array(ds.rate_hz, dtype="<f8"),
        "mean_descent": np.asarray(ds.mean_descent, dtype="<f8"),
        "frequency_hz": np.asarray(ds.frequency_hz, dtype="<f8"),
        "params_json": np.array(ds.params.model_dump_json()),
        "sha256": np.array(_checksum(samples)),
    }
    _write_npz(path, members)
    return path


def load_shot_dataset(path: Path | str | None, base_dir: Path | str | None = None) -> MotionDataset:
    """The motion dataset a shot names (its ``simulation.dataset``, relative to ``base_dir``, the
    shot file's folder) or, where ``path`` is None, the shipped one."""
    if path is not None and base_dir is not None and not Path(path).is_absolute():
        path = Path(base_dir) / path
    return load_dataset(path)


def load_dataset(path: Path | str | None = None) -> MotionDataset:
    """Read a dataset written by :func:`save_dataset` (default: the packaged file).

    Raises:
        DatasetError: the file is missing, not a valid .npz, of another format version, fails its
            checksum, or holds arrays of the wrong shape.
    """
    path = Path(path) if path is not None else DEFAULT_PATH
    if not path.is_file():
        raise DatasetError(f"{path}: motion dataset not found")
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:   # our handle: closed even when np.load fails
            names = set(z.files)
            if "version" not in names:
                raise DatasetError(f"{path}: no format version (supported: {FORMAT_VERSION})")
            version = int(z["version"])
            if version != FORMAT_VERSION:
                raise DatasetError(f"{path}: unsupported format version {version} "
                                   f"(supported: {FORMAT_VERSION})")
            missing = [m for m in _MEMBERS if m not in names]
            if missing:
                raise DatasetError(f"{path}: missing member(s) {', '.join(missing)}")
            data = {m: z[m] for m in _MEMBERS}
    except DatasetError:
        raise
    except Exception as exc:   # zipfile.BadZipFile, ValueError, OSError, EOFError, ...
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DatasetError(f"{path}: not a valid .npz motion dataset ({reason})") from exc
    samples = data["samples"]
    if (samples.dtype != np.float32 or samples.ndim != 4 or samples.shape[0] != len(PRIMITIVES)
            or samples.shape[3] != 4 or samples.shape[1] < 1 or samples.shape[2] < 2):
        raise DatasetError(f"{path}: samples have shape {samples.shape} dtype {samples.dtype} "
                           f"(expected float32 ({len(PRIMITIVES)}, V, S, 4))")
    if _checksum(samples) != str(data["sha256"]):
        raise DatasetError(f"{path}: checksum mismatch (sample data corrupt)")
    expect = samples.shape[:2]
    for name in ("mean_descent", "frequency_hz"):
        if data[name].shape != expect:
            raise DatasetError(f"{path}: {name} has shape {data[name].shape} (expected {expect})")
    if not np.all(np.asarray(data["mean_descent"]) > 0):
        raise DatasetError(f"{path}: mean_descent must be > 0 everywhere (each leaf's fall time divides by it)")
    try:
        params = DatasetParams.model_validate_json(str(data["params_json"]))
    except ValueError as exc:
        raise DatasetError(f"{path}: invalid params_json ({str(exc).splitlines()[0]})") from exc
    rate = float(data["rate_hz"])
    if samples.shape[1] != params.variants or samples.shape[2] != params.samples_per_record:
        raise DatasetError(f"{path}: samples have shape {samples.shape}, params say "
                           f"({len(PRIMITIVES)}, {params.variants}, {params.samples_per_record}, 4)")
    return MotionDataset(samples=samples, rate_hz=rate, params=params, version=version,
                         mean_descent=data["mean_descent"], frequency_hz=data["frequency_hz"])


def build_command(out_dir: Path) -> Path:
    """``leafpipe dataset build``: build with default params and write ``<out_dir>/motion_dataset.npz``."""
    return save_dataset(build_dataset(), Path(out_dir) / DATA_FILE_NAME)


__all__ = ["PRIMITIVES", "FORMAT_VERSION", "DEFAULT_PATH", "DatasetParams", "MotionDataset",
           "RecordSpec", "record_specs", "record_velocity", "angular_rhs", "angular_drive",
           "integrate_angular", "build_dataset", "sample", "save_dataset", "load_dataset",
           "build_command"]
