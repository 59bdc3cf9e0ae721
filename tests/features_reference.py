"""An independent numpy reference of the draws -> features mapping of leafpipe.motion.features.

It takes the uniforms and normals the code draws (``features.draw_numpy``: the random input, whose
stream layout the golden values pin) and maps them to features from the documented rules alone
(the module docstring of leafpipe/motion/features.py and Li et al. 2015, Sec. 4.2): its own Table 1,
typed in here from the paper, its own inverse-CDF thresholds, its own Marsaglia-Tsang Gamma and
Dirichlet. It shares no function or constant with the code under test.
"""

from __future__ import annotations

import math

import numpy as np

STAGES, LABELS, PROPOSALS = 5, 6, 6

# Table 1 of Li et al. 2015, "Motion state transition probabilities", typed in from the paper
# (row = current primitive L1..L6 = SD, PT, TC, PF, TH, PS; column = next).
TABLE1 = np.array([
    [0.1538, 0.3462, 0.0385, 0.0385, 0.3077, 0.1154],
    [0.0, 0.3261, 0.0217, 0.0870, 0.3043, 0.2609],
    [0.0, 0.0, 0.4444, 0.0833, 0.2500, 0.2222],
    [0.0, 0.0, 0.0, 0.6957, 0.0870, 0.2174],
    [0.0, 0.0, 0.0, 0.0, 0.9231, 0.0769],
    [0.0, 0.0, 0.0, 0.0, 0.0, 1.0000],
])


def cdf_thresholds(probs) -> np.ndarray:
    """Float32 inverse-CDF thresholds C_0..C_4 of a 6-way law given by (unnormalised) weights: the
    label drawn from u is the number of thresholds <= u."""
    p = np.asarray(probs, np.float64)
    p = p / p.sum()
    out, acc = [], 0.0
    for k in range(LABELS - 1):
        acc += p[k]
        out.append(acc)
    return np.asarray(out, np.float32)


TRANSITION_THRESHOLDS = np.stack([cdf_thresholds(row) for row in TABLE1])   # (6, 5): rows renormalised


def _labels(u: np.ndarray, initial_probs) -> np.ndarray:
    """L_1 from the initial law, L_{k+1} from row L_k of Table 1, by inverse CDF."""
    out = np.zeros((u.shape[1], STAGES), np.int32)
    out[:, 0] = np.count_nonzero(u[0][:, None] >= cdf_thresholds(initial_probs)[None, :], axis=1)
    for s in range(1, STAGES):
        out[:, s] = np.count_nonzero(u[s][:, None] >= TRANSITION_THRESHOLDS[out[:, s - 1]], axis=1)
    return out


def _log_gamma_draws(normals: np.ndarray, accept: np.ndarray, boost: np.ndarray, alpha: float) -> np.ndarray:
    """log Gamma(alpha) per stage (5, N): Marsaglia & Tsang at shape alpha + 1 (first accepted of
    PROPOSALS proposals, else log d), times U^(1/alpha) (the boost), in float32 as the code runs."""
    f32 = np.float32
    d = alpha + 1.0 - 1.0 / 3.0
    c = 1.0 / math.sqrt(9.0 * d)
    out = np.empty((STAGES, normals.shape[1]), f32)
    for s in range(STAGES):
        z = normals[s * PROPOSALS:(s + 1) * PROPOSALS]
        ua = accept[s * PROPOSALS:(s + 1) * PROPOSALS]
        v = (f32(1.0) + f32(c) * z) ** 3
        ok = v > 0
        log_v = np.log(np.where(ok, v, f32(1.0)))
        acc = ok & (np.log(f32(1.0) - ua) < f32(0.5) * z * z + f32(d) - f32(d) * v + f32(d) * log_v)
        first = np.argmax(acc, axis=0)                       # the first accepted proposal
        any_acc = acc.any(axis=0)
        chosen = log_v[first, np.arange(z.shape[1])]
        lg = np.where(any_acc, f32(math.log(d)) + chosen, f32(math.log(d)))
        out[s] = lg + np.log(f32(1.0) - boost[s]) * f32(1.0 / alpha)
    return out


def features_reference(draws: dict, alpha: float = 1.0, initial_probs=(6, 5, 4, 3, 2, 1),
                       n_variants: int = 8) -> dict[str, np.ndarray]:
    """Features (labels, variants (N, 5) int32; durations, phases (N, 5) float32) of the draws.

    Args:
        draws: ``features.draw_numpy(seed, ids)``: labels, variants, phases, gamma_boost (5, N)
            uniforms, gamma_normals / gamma_accept (30, N), proposal-major per stage.
        alpha: the Dirichlet concentration (``features.duration_concentration``).
        initial_probs: the law of L_1 (``features.initial_label_probs``; default 6:5:4:3:2:1).
        n_variants: V of the dataset.
    """
    f32 = np.float32
    labels = _labels(np.asarray(draws["labels"], f32), initial_probs)
    vu = np.asarray(draws["variants"], f32)
    variants = np.minimum(np.floor(vu * f32(n_variants)), n_variants - 1).T.astype(np.int32)
    lg = _log_gamma_draws(np.asarray(draws["gamma_normals"], f32), np.asarray(draws["gamma_accept"], f32),
                          np.asarray(draws["gamma_boost"], f32), float(alpha))
    e = np.exp(lg - lg.max(axis=0))                          # Dirichlet: normalised Gammas (softmax)
    durations = (e / e.sum(axis=0)).T.astype(f32)
    phases = np.asarray(draws["phases"], f32).T.copy()
    return {"labels": labels, "variants": variants, "durations": durations, "phases": phases}
