"""Per-leaf trajectory features D = {S_1..S_5}, S_i = {L_i, T_i, P_i} (Li et al. 2015, Sec. 4.2).

Each leaf's falling motion is five stages. Stage i plays primitive motion ``L_i`` (0..5 = SD, PT,
TC, PF, TH, PS, the paper's L_1..L_6) for a fraction ``T_i`` of the fall, starting at phase ``P_i``
of the primitive; Eq. (5) then samples the primitive at ``(t - t_s) / T_i + P_i``. We also draw which
of the dataset's V variants of the primitive each stage plays.

Every value is a pure function of (shot seed, leaf id), drawn through :func:`leafpipe.rng.leaf_uniforms`
on named streams, so it does not depend on the number or order of leaves.

Documented choices (the paper leaves them open):

* **First label** L_1 ~ ``FeatureSettings.initial_label_probs``; the default is 0.08, 0.20, 0.27,
  0.33, 0.08, 0.04 (PF most likely, PS least: measured still-air falls of leaf-sized plates flutter,
  tumble and glide from the start, Howison, Hughes & Iida 2020; it was 6:5:4:3:2:1, SD most likely,
  whose straight first metre fell too straight). Randomness grows from L_1 to L_6, and right after release
  the wake behind a leaf has not formed yet (Xie & Miyata's hypothesis, Sec. 4.1), but the measured
  first metre shows the plates gliding and fluttering at once, so the straight SD and the tight
  helix TH are the rare first stages. The probabilities
  are renormalised to sum exactly 1 before sampling.
* **Later labels** L_{k+1} ~ row L_k of Table 1 (:data:`TRANSITION`), by inverse CDF. Table 1 is
  kept exactly as printed; its first row sums to 1.0001 (rounding in the paper), so every row is
  divided by its sum before sampling (:data:`TRANSITION_NORMALISED`). The matrix is upper
  triangular, so labels never decrease; PS is absorbing.
* **Durations** (T_1..T_5) ~ symmetric Dirichlet(alpha), alpha = ``duration_concentration``,
  which satisfies Eq. (4) (T_i >= 0, sum 1). alpha = 1 (default) is uniform on the simplex (the
  flat Dirichlet, = normalised exponentials); alpha < 1 gives uneven stages (some nearly vanish,
  i.e. fewer effective switches), alpha > 1 stages of similar length. Gamma(alpha) variates are
  drawn with Marsaglia & Tsang (2000) at shape alpha + 1 with a fixed number of proposals
  (:data:`GAMMA_PROPOSALS`; no accepted proposal, probability < 2e-8 per draw, falls back to the
  mode-like value d), times U^(1/alpha); normalised in log space (a softmax), so tiny alphas do not
  underflow. Equal consecutive labels just mean a longer run of that primitive.
* **Phases** P_i ~ U[0, 1) (Eq. (4) allows [0, 1]; the closed end is dropped because the phase is a
  start position along a primitive record, and [0, 1) is what the generator gives).
* **Variants** ~ uniform on {0..V-1}, as floor(U * V).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from leafpipe import backend, rng
from leafpipe.atomic import atomic_output
from leafpipe.config.schema import FeatureSettings
from leafpipe.errors import InputError
from leafpipe.motion.dataset import PRIMITIVES

N_STAGES = 5
N_LABELS = len(PRIMITIVES)      # labels 0..5: the primitives SD, PT, TC, PF, TH, PS
GAMMA_PROPOSALS = 6

# Table 1 of Li et al. 2015, exactly as printed (row = current label, column = next label).
TRANSITION = np.array([
    [0.1538, 0.3462, 0.0385, 0.0385, 0.3077, 0.1154],
    [0.0, 0.3261, 0.0217, 0.0870, 0.3043, 0.2609],
    [0.0, 0.0, 0.4444, 0.0833, 0.2500, 0.2222],
    [0.0, 0.0, 0.0, 0.6957, 0.0870, 0.2174],
    [0.0, 0.0, 0.0, 0.0, 0.9231, 0.0769],
    [0.0, 0.0, 0.0, 0.0, 0.0, 1.0000],
], dtype=np.float64)
TRANSITION.setflags(write=False)

#: Table 1 with each row divided by its sum (row 1 sums to 1.0001): what sampling uses.
TRANSITION_NORMALISED = TRANSITION / TRANSITION.sum(axis=1, keepdims=True)
TRANSITION_NORMALISED.setflags(write=False)


STREAM_LABELS = "features.labels"
STREAM_VARIANTS = "features.variants"
STREAM_PHASES = "features.phases"
STREAM_GAMMA_NORMALS = "features.durations.normals"
STREAM_GAMMA_ACCEPT = "features.durations.accept"
STREAM_GAMMA_BOOST = "features.durations.boost"




def _initial_cdf(settings: FeatureSettings) -> np.ndarray:
    """Float32 thresholds C_0..C_4 of the (renormalised) initial distribution."""
    p = np.asarray(settings.initial_label_probs, dtype=np.float64)
    return (np.cumsum(p / p.sum())[:N_LABELS - 1]).astype(np.float32)


def _transition_cdf() -> np.ndarray:
    """Float32 (6, 5) thresholds per row of :data:`TRANSITION_NORMALISED` (last column dropped)."""
    return np.cumsum(TRANSITION_NORMALISED, axis=1)[:, :N_LABELS - 1].astype(np.float32)


def _check_n_variants(n_variants: int) -> int:
    if isinstance(n_variants, bool) or not isinstance(n_variants, (int, np.integer)) or n_variants < 1:
        raise InputError(f"features: n_variants must be an integer >= 1 (got {n_variants!r})")
    return int(n_variants)


# ----------------------------------------------------------------------------------------------
# Random draws (the only randomness of this module)
# ----------------------------------------------------------------------------------------------

def _draw(seed: int, ids) -> dict[str, list]:
    """All uniforms/normals the mapping consumes, per leaf, as lists of backend Float arrays."""
    k = N_STAGES * GAMMA_PROPOSALS
    return {
        "labels": rng.leaf_uniforms(seed, ids, STREAM_LABELS, N_STAGES),
        "variants": rng.leaf_uniforms(seed, ids, STREAM_VARIANTS, N_STAGES),
        "phases": rng.leaf_uniforms(seed, ids, STREAM_PHASES, N_STAGES),
        "gamma_normals": rng.leaf_normals(seed, ids, STREAM_GAMMA_NORMALS, k),
        "gamma_accept": rng.leaf_uniforms(seed, ids, STREAM_GAMMA_ACCEPT, k),
        "gamma_boost": rng.leaf_uniforms(seed, ids, STREAM_GAMMA_BOOST, N_STAGES),
    }


def draw_numpy(seed: int, leaf_ids: np.ndarray) -> dict[str, np.ndarray]:
    """The draws of :func:`compute_features` as numpy arrays (K, N): the random input of the tests'
    independent reference of the draws -> features mapping (tests/features_reference.py).

    Keys: ``labels``, ``variants``, ``phases``, ``gamma_boost`` (5, N) uniforms; ``gamma_normals``
    (standard normals) and ``gamma_accept`` (uniforms), (5 * GAMMA_PROPOSALS, N), proposal-major per
    stage (row ``stage * GAMMA_PROPOSALS + k``).
    """
    m = backend.current().module
    ids = np.ascontiguousarray(leaf_ids, dtype=np.uint32)
    d = _draw(seed, m.UInt32(ids))
    return {key: np.stack([np.asarray(x, dtype=np.float32) for x in arrs]) for key, arrs in d.items()}


# ----------------------------------------------------------------------------------------------
# Dr.Jit path (in-device form the simulation uses)
# ----------------------------------------------------------------------------------------------

@dataclass
class FeaturesDr:
    """Features of N leaves as backend arrays: one array of N per stage."""

    leaf_ids: Any            # UInt32 (N,)
    labels: list             # 5 x UInt32 (N,), 0..5, non-decreasing over stages
    variants: list           # 5 x UInt32 (N,), 0..V-1
    durations: list          # 5 x Float (N,), >= 0, summing to 1 over stages
    phases: list             # 5 x Float (N,), [0, 1)

    @property
    def size(self) -> int:
        return len(self.leaf_ids)

    def to_numpy(self) -> "LeafFeatures":
        """Copy to host as :class:`LeafFeatures`."""
        n = self.size

        def stack(arrs, dtype):
            if n == 0:
                return np.zeros((0, N_STAGES), dtype=dtype)
            return np.stack([np.asarray(a) for a in arrs], axis=1).astype(dtype)

        return LeafFeatures(
            leaf_id=np.asarray(self.leaf_ids, dtype=np.uint32).reshape(n),
            labels=stack(self.labels, np.int32),
            durations=stack(self.durations, np.float32),
            phases=stack(self.phases, np.float32),
            variants=stack(self.variants, np.int32),
        )


def _map_dr(d: dict[str, list], settings: FeatureSettings, n_variants: int) -> tuple[list, list, list, list]:
    import drjit as dr

    m = backend.current().module
    init_cdf = _initial_cdf(settings)
    trans_cdf = m.Float(_transition_cdf().ravel())

    # Labels: L_1 from the initial distribution, L_{k+1} from row L_k of Table 1 (inverse CDF:
    # the label is the number of thresholds C_j <= u).
    u = d["labels"]
    label = m.UInt32(0)
    for c in init_cdf:
        label = label + dr.select(u[0] >= float(c), 1, 0)
    labels = [m.UInt32(label)]
    for s in range(1, N_STAGES):
        prev = labels[-1]
        nxt = m.UInt32(0)
        for j in range(N_LABELS - 1):
            c = dr.gather(m.Float, trans_cdf, prev * (N_LABELS - 1) + j)
            nxt = nxt + dr.select(u[s] >= c, 1, 0)
        labels.append(m.UInt32(nxt))

    # Variants: floor(u * V), clamped (u * V may round up to V in float32).
    variants = [dr.minimum(m.UInt32(x * float(n_variants)), n_variants - 1) for x in d["variants"]]

    # Eq. (4): T ~ Dirichlet(alpha) via Gamma(alpha) = Gamma(alpha + 1) * U^(1/alpha) (log space).
    alpha = float(settings.duration_concentration)
    dd = alpha + 1.0 - 1.0 / 3.0
    cc = 1.0 / math.sqrt(9.0 * dd)
    log_g = []
    for s in range(N_STAGES):
        done = m.Bool(False)
        log_gs = m.Float(math.log(dd))
        for k in range(GAMMA_PROPOSALS):
            z = d["gamma_normals"][s * GAMMA_PROPOSALS + k]
            ua = d["gamma_accept"][s * GAMMA_PROPOSALS + k]
            t = 1.0 + cc * z
            v = t * t * t
            vpos = v > 0.0
            log_v = dr.log(dr.select(vpos, v, 1.0))
            acc = vpos & (dr.log(1.0 - ua) < 0.5 * z * z + dd - dd * v + dd * log_v)
            take = acc & ~done
            log_gs = dr.select(take, math.log(dd) + log_v, log_gs)
            done = done | acc
        log_gs = log_gs + dr.log(1.0 - d["gamma_boost"][s]) * (1.0 / alpha)
        log_g.append(log_gs)
    mx = log_g[0]
    for x in log_g[1:]:
        mx = dr.maximum(mx, x)
    e = [dr.exp(x - mx) for x in log_g]
    tot = e[0] + e[1] + e[2] + e[3] + e[4]
    durations = [m.Float(x / tot) for x in e]

    # P_i ~ U[0, 1).
    phases = [m.Float(x) for x in d["phases"]]
    return labels, variants, durations, phases


def compute_features_dr(seed: int, leaf_ids, settings: FeatureSettings,
                        n_variants: int = 8) -> FeaturesDr:
    """Trajectory features of the given leaves, as backend arrays (no host round trip).

    Args:
        seed: shot seed (0 <= seed < 2**64).
        leaf_ids: backend UInt32 array (or anything it converts from) of leaf ids.
        settings: the shot's :class:`FeatureSettings`.
        n_variants: number V of variants per primitive in the motion dataset (>= 1).

    Returns:
        :class:`FeaturesDr`, evaluated. Each leaf's values depend only on (seed, leaf id, settings, V).
    """
    import drjit as dr

    n_variants = _check_n_variants(n_variants)
    m = backend.current().module
    ids = leaf_ids if isinstance(leaf_ids, m.UInt32) else m.UInt32(leaf_ids)
    if len(ids) == 0:
        return FeaturesDr(ids, [m.UInt32() for _ in range(N_STAGES)], [m.UInt32() for _ in range(N_STAGES)],
                          [m.Float() for _ in range(N_STAGES)], [m.Float() for _ in range(N_STAGES)])
    labels, variants, durations, phases = _map_dr(_draw(seed, ids), settings, n_variants)
    dr.eval(*labels, *variants, *durations, *phases)
    return FeaturesDr(ids, labels, variants, durations, phases)


# ----------------------------------------------------------------------------------------------
# Host form
# ----------------------------------------------------------------------------------------------

@dataclass
class LeafFeatures:
    """Features of N leaves on the host (one row per leaf, one column per stage)."""

    leaf_id: np.ndarray      # (N,) uint32
    labels: np.ndarray       # (N, 5) int32, 0..5 (SD, PT, TC, PF, TH, PS)
    durations: np.ndarray    # (N, 5) float32, fractions of the fall, rows sum to 1
    phases: np.ndarray       # (N, 5) float32, [0, 1)
    variants: np.ndarray     # (N, 5) int32, 0..V-1

    def to_npz(self, path: str | os.PathLike) -> None:
        """Write arrays ``labels``, ``durations``, ``phases``, ``leaf_id``, ``variants`` to ``path``.

        Atomic (:func:`leafpipe.atomic.atomic_output`): written under a temporary name in the same
        folder, then renamed over ``path``; removed if writing fails.
        """
        with atomic_output(path) as tmp:
            with open(tmp, "wb") as f:     # a file object: numpy must not append ".npz" to the name
                np.savez(f, labels=self.labels, durations=self.durations, phases=self.phases,
                         leaf_id=self.leaf_id, variants=self.variants)


def _as_leaf_ids(leaf_ids) -> np.ndarray:
    a = np.asarray(leaf_ids)
    if a.ndim != 1 or not (np.issubdtype(a.dtype, np.integer) or a.size == 0):
        raise InputError(f"features: leaf_ids must be a 1-D integer array (got shape {a.shape}, "
                         f"dtype {a.dtype})")
    if a.size and (a.min() < 0 or a.max() > 0xFFFFFFFF):
        raise InputError("features: leaf_ids must be in 0..2**32-1")
    return np.ascontiguousarray(a, dtype=np.uint32)


def compute_features(seed: int, leaf_ids: np.ndarray, settings: FeatureSettings,
                     n_variants: int = 8) -> LeafFeatures:
    """Trajectory features of the given leaves, on the host (see :func:`compute_features_dr`)."""
    ids = _as_leaf_ids(leaf_ids)
    m = backend.current().module
    return compute_features_dr(seed, m.UInt32(ids), settings, n_variants).to_numpy()
