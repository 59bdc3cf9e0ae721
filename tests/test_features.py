"""Tests of leafpipe.motion.features: invariants, statistics against Table 1, the numpy reference, goldens.

Statistical tests use a family-wise significance level ALPHA = 1e-3, Bonferroni-split across the
hypotheses of each test; they pass when every p-value exceeds its share. Seeds are fixed, so each
test is deterministic; a wrong mapping (e.g. an un-normalised or transposed table) fails them.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from pydantic import ValidationError
from scipy import stats

from leafpipe import backend
from leafpipe.errors import InputError

ALPHA = 1e-3
SEED = 1234


@pytest.fixture(scope="module")
def F():
    from leafpipe.motion import features
    return features


def _reference(F, seed, ids, settings, n_variants=8):
    """tests/features_reference.py (its own Table 1 and thresholds) on the code's draws."""
    from features_reference import features_reference

    return features_reference(F.draw_numpy(seed, ids), settings.duration_concentration,
                              settings.initial_label_probs, n_variants)


# --------------------------------------------------------------------------------------- constants

# Table 1 of Li et al. 2015 as printed (row = current primitive SD, PT, TC, PF, TH, PS; column = next),
# typed in here from the paper, independently of the code's copy.
TABLE1_AS_PRINTED = np.array([
    [0.1538, 0.3462, 0.0385, 0.0385, 0.3077, 0.1154],
    [0.0, 0.3261, 0.0217, 0.0870, 0.3043, 0.2609],
    [0.0, 0.0, 0.4444, 0.0833, 0.2500, 0.2222],
    [0.0, 0.0, 0.0, 0.6957, 0.0870, 0.2174],
    [0.0, 0.0, 0.0, 0.0, 0.9231, 0.0769],
    [0.0, 0.0, 0.0, 0.0, 0.0, 1.0000],
])


def test_transition_is_table1(F):
    t = F.TRANSITION
    assert t.shape == (6, 6) and t.dtype == np.float64
    assert np.array_equal(t, TABLE1_AS_PRINTED)              # every row, every digit
    assert np.all(np.tril(t, -1) == 0.0)                   # upper triangular: labels never decrease
    np.testing.assert_allclose(t.sum(axis=1), 1.0, atol=1.5e-4)
    assert abs(t[0].sum() - 1.0001) < 1e-12                 # the paper's rounding, kept as printed
    np.testing.assert_allclose(F.TRANSITION_NORMALISED.sum(axis=1), 1.0, rtol=0, atol=1e-12)


# -------------------------------------------------------------------------------------- invariants

@pytest.mark.parametrize("alpha", [1.0, 0.3, 5.0])
def test_invariants(backend_name, F, alpha):
    st = F.FeatureSettings(duration_concentration=alpha)
    ids = np.arange(20_000, dtype=np.uint32)
    f = F.compute_features(SEED, ids, st, n_variants=8)
    n = len(ids)
    assert f.leaf_id.dtype == np.uint32 and np.array_equal(f.leaf_id, ids)
    assert f.labels.shape == (n, 5) and f.labels.dtype == np.int32
    assert f.variants.shape == (n, 5) and f.variants.dtype == np.int32
    assert f.durations.shape == (n, 5) and f.durations.dtype == np.float32
    assert f.phases.shape == (n, 5) and f.phases.dtype == np.float32
    assert f.labels.min() >= 0 and f.labels.max() <= 5
    assert np.all(np.diff(f.labels, axis=1) >= 0)
    assert f.variants.min() >= 0 and f.variants.max() <= 7
    assert np.all(np.isfinite(f.durations)) and f.durations.min() >= 0.0
    np.testing.assert_allclose(f.durations.sum(axis=1, dtype=np.float64), 1.0, rtol=0, atol=1e-6)
    assert f.phases.min() >= 0.0 and f.phases.max() < 1.0


def test_empty_leaf_ids(F):
    f = F.compute_features(SEED, np.zeros(0, dtype=np.uint32), F.FeatureSettings())
    assert f.labels.shape == (0, 5) and f.durations.shape == (0, 5) and f.leaf_id.shape == (0,)


# ----------------------------------------------------------------------------------------- Markov

def _row_pvalues(labels, table):
    """Per-row chi-square p-values of the observed i->j transitions against ``table`` (rows 0..4)."""
    prev, nxt = labels[:, :-1].ravel(), labels[:, 1:].ravel()
    counts = np.zeros((6, 6), dtype=np.int64)
    np.add.at(counts, (prev, nxt), 1)
    pvals = []
    for i in range(5):
        nz = table[i] > 0
        n_i = counts[i].sum()
        assert n_i > 1000, f"row {i}: too few visits ({n_i}) for a chi-square test"
        assert counts[i][~nz].sum() == 0, f"row {i}: transition into a zero-probability cell"
        exp = n_i * table[i][nz] / table[i][nz].sum()
        pvals.append(stats.chisquare(counts[i][nz], exp, ddof=0).pvalue)   # df = nonzero cells - 1
    return counts, pvals


@pytest.fixture(scope="module")
def big(F):
    return F.compute_features(SEED, np.arange(200_000, dtype=np.uint32), F.FeatureSettings())


def test_transition_frequencies_match_table1(backend_name, F, big):
    counts, pvals = _row_pvalues(big.labels, TABLE1_AS_PRINTED)    # the paper's table, not the code's
    # PS (row 5) is absorbing: checked exactly instead of by chi-square (df would be 0).
    assert counts[5].sum() > 1000 and counts[5, 5] == counts[5].sum()
    # Initial labels against the settings (df = 5); 6 hypotheses share ALPHA.
    probs = np.asarray(F.FeatureSettings().initial_label_probs)
    obs0 = np.bincount(big.labels[:, 0], minlength=6)
    p0 = stats.chisquare(obs0, probs * len(big.labels)).pvalue
    share = ALPHA / 6
    assert min(pvals) > share, f"Table 1 rows p-values {pvals} (need > {share})"
    assert p0 > share, f"initial labels {obs0.tolist()} p = {p0}"


def test_chi_square_has_power(F, big):
    """The same counts reject a table with two cells of row SD swapped (0.3462 <-> 0.3077)."""
    wrong = F.TRANSITION.copy()
    wrong[0, [1, 4]] = wrong[0, [4, 1]]
    _, pvals = _row_pvalues(big.labels, wrong)
    assert pvals[0] < ALPHA / 6


def test_initial_label_setting(backend_name, F):
    st = F.FeatureSettings(initial_label_probs=(0.0, 0.0, 0.25, 0.75, 0.0, 0.0))
    f = F.compute_features(7, np.arange(40_000, dtype=np.uint32), st)
    obs = np.bincount(f.labels[:, 0], minlength=6)
    assert obs[[0, 1, 4, 5]].sum() == 0
    p = stats.chisquare(obs[2:4], np.array([0.25, 0.75]) * obs.sum()).pvalue
    assert p > ALPHA, f"initial labels {obs.tolist()} p = {p}"


# ------------------------------------------------------------------------ durations, phases, variants

def test_durations_dirichlet_marginals(backend_name, F):
    """Under Dirichlet(alpha, ..., alpha) on 5 stages each T_i ~ Beta(alpha, 4 alpha) (KS test)."""
    alphas, tests = (1.0, 0.3, 5.0), []
    for a in alphas:
        f = F.compute_features(99, np.arange(50_000, dtype=np.uint32),
                               F.FeatureSettings(duration_concentration=a))
        for stage in (0, 4):
            p = stats.kstest(f.durations[:, stage], stats.beta(a, 4 * a).cdf).pvalue
            tests.append((a, stage, p))
    share = ALPHA / len(tests)
    assert all(p > share for _, _, p in tests), tests
    # Power: with alpha = 1 the marginal is clearly not Beta(2, 8).
    f = F.compute_features(99, np.arange(50_000, dtype=np.uint32), F.FeatureSettings())
    assert stats.kstest(f.durations[:, 0], stats.beta(2.0, 8.0).cdf).pvalue < share


def test_phases_and_variants_uniform(F, big):
    p_phase = stats.kstest(big.phases.ravel()[:200_000], "uniform").pvalue
    obs = np.bincount(big.variants.ravel(), minlength=8)
    p_var = stats.chisquare(obs).pvalue                      # uniform on 0..7, df = 7
    assert p_phase > ALPHA / 2 and p_var > ALPHA / 2, (p_phase, obs.tolist(), p_var)


# -------------------------------------------------------------------------------- numpy reference

@pytest.mark.parametrize("alpha,n_variants,probs", [
    (1.0, 8, None),
    (0.3, 3, (0.5, 0.1, 0.1, 0.1, 0.1, 0.1)),
    (5.0, 1, (0.0, 0.0, 0.0, 0.0, 0.0, 1.0)),
])
def test_drjit_matches_numpy_reference(backend_name, F, alpha, n_variants, probs):
    kw = {"duration_concentration": alpha}
    if probs is not None:
        kw["initial_label_probs"] = probs
    st = F.FeatureSettings(**kw)
    ids = np.arange(3, 30_003, dtype=np.uint32)
    f = F.compute_features(SEED, ids, st, n_variants=n_variants)
    r = _reference(F, SEED, ids, st, n_variants)
    np.testing.assert_array_equal(f.labels, r["labels"])
    np.testing.assert_array_equal(f.variants, r["variants"])
    np.testing.assert_array_equal(f.phases, r["phases"])
    np.testing.assert_allclose(f.durations, r["durations"], rtol=0, atol=1e-6)


def test_features_dr_form(backend_name, F):
    m = backend.current().module
    st = F.FeatureSettings()
    fd = F.compute_features_dr(SEED, m.UInt32(np.arange(64, dtype=np.uint32)), st)
    assert fd.size == 64 and len(fd.labels) == len(fd.variants) == len(fd.durations) == len(fd.phases) == 5
    assert isinstance(fd.labels[0], m.UInt32) and isinstance(fd.durations[0], m.Float)
    h, f = fd.to_numpy(), F.compute_features(SEED, np.arange(64), st)
    for name in ("leaf_id", "labels", "variants", "durations", "phases"):
        np.testing.assert_array_equal(getattr(h, name), getattr(f, name))


# ------------------------------------------------------------------------------------ determinism

# Regression lock, not a correctness check: these values were produced by this implementation and
# pin the random-stream layout (which counter of which stream feeds which feature of which leaf),
# so that shots keep their leaves across releases. Correctness is tested above, against Table 1,
# the Dirichlet/uniform laws and the numpy reference. Change them only together with a deliberate,
# announced change of the stream layout.
GOLDEN_LABELS = [[1, 5, 5, 5, 5], [0, 1, 1, 4, 4], [0, 4, 4, 4, 4], [1, 1, 4, 4, 5]]
GOLDEN_VARIANTS = [[5, 3, 2, 1, 6], [5, 5, 4, 2, 5], [7, 3, 0, 1, 3], [0, 2, 6, 2, 4]]
GOLDEN_DURATIONS = [[0.04397827, 0.31509528, 0.18172416, 0.34780398, 0.11139838],
                    [0.25612035, 0.05601664, 0.4351109, 0.04217557, 0.21057662],
                    [0.269051, 0.01087313, 0.05426747, 0.19452204, 0.47128633],
                    [0.20540784, 0.58446777, 0.15958773, 0.03428183, 0.01625489]]
GOLDEN_PHASES = [[0.29727113, 0.6889745, 0.5066515, 0.86198044, 0.08205211],
                 [0.27368033, 0.78487635, 0.82487047, 0.5231757, 0.28439236],
                 [0.18983984, 0.39262664, 0.7926824, 0.40748465, 0.19201255],
                 [0.7500124, 0.20177484, 0.8231751, 0.47286034, 0.6834804]]


def test_golden_values(backend_name, F):
    """Regression lock on the stream layout: seed 1234, leaves 0..3, the first label's law of the
    recording (6:5:4:3:2:1; the default changed since, the layout did not), V = 8 (values recorded
    from this implementation, not derived independently)."""
    st = F.FeatureSettings(initial_label_probs=tuple(k / 21.0 for k in (6, 5, 4, 3, 2, 1)))
    f = F.compute_features(1234, np.arange(4, dtype=np.uint32), st, n_variants=8)
    np.testing.assert_array_equal(f.labels, GOLDEN_LABELS)
    np.testing.assert_array_equal(f.variants, GOLDEN_VARIANTS)
    np.testing.assert_allclose(f.durations, GOLDEN_DURATIONS, rtol=0, atol=1e-6)
    np.testing.assert_allclose(f.phases, GOLDEN_PHASES, rtol=0, atol=1e-7)


def _row(f, i):
    return (f.labels[i], f.variants[i], f.durations[i], f.phases[i])


def test_leaf_count_independence(backend_name, F):
    st = F.FeatureSettings()
    small = F.compute_features(SEED, np.arange(100, dtype=np.uint32), st)
    huge = F.compute_features(SEED, np.arange(1_000_000, dtype=np.uint32), st)
    odd = F.compute_features(SEED, np.array([4_000_000_000, 17, 5], dtype=np.uint32), st)
    for a, b in ((_row(small, 17), _row(huge, 17)), (_row(small, 17), _row(odd, 1))):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)


def test_different_seeds_differ(backend_name, F):
    st = F.FeatureSettings()
    ids = np.arange(1000, dtype=np.uint32)
    a, b = F.compute_features(1, ids, st), F.compute_features(2, ids, st)
    assert np.mean(np.all(a.labels == b.labels, axis=1)) < 0.5
    assert np.mean(a.phases == b.phases) < 0.01
    assert np.mean(a.durations == b.durations) < 0.01
    assert np.mean(a.variants == b.variants) < 0.2


def test_streams_are_independent_of_other_settings(backend_name, F):
    """Changing the duration concentration moves only durations; the initial law moves only labels."""
    ids = np.arange(2000, dtype=np.uint32)
    base = F.compute_features(SEED, ids, F.FeatureSettings())
    conc = F.compute_features(SEED, ids, F.FeatureSettings(duration_concentration=3.0))
    init = F.compute_features(SEED, ids, F.FeatureSettings(initial_label_probs=(0, 0, 0, 0, 1, 0)))
    np.testing.assert_array_equal(base.labels, conc.labels)
    np.testing.assert_array_equal(base.phases, conc.phases)
    assert not np.array_equal(base.durations, conc.durations)
    np.testing.assert_array_equal(base.durations, init.durations)
    np.testing.assert_array_equal(base.variants, init.variants)
    assert np.all(init.labels[:, 0] == 4)


# ------------------------------------------------------------------------------ settings and I/O

@pytest.mark.parametrize("kw", [
    {"initial_label_probs": (0.2, 0.2, 0.2, 0.2, 0.2, 0.2)},            # sums to 1.2
    {"initial_label_probs": (1.1, -0.1, 0.0, 0.0, 0.0, 0.0)},           # negative
    {"initial_label_probs": (0.5, 0.5)},                                # wrong length
    {"initial_label_probs": (float("nan"), 1, 0, 0, 0, 0)},
    {"duration_concentration": 0.0},
    {"duration_concentration": -1.0},
    {"duration_concentration": float("inf")},
    {"duration_concentraton": 1.0},                                     # unknown key
])
def test_settings_validation(F, kw):
    with pytest.raises(ValidationError):
        F.FeatureSettings(**kw)


def test_settings_defaults_and_descriptions(F):
    st = F.FeatureSettings()
    assert abs(sum(st.initial_label_probs) - 1.0) < 1e-12
    sd, pt, tc, pf, th, ps = st.initial_label_probs
    assert pt + tc + pf >= 0.75 and sd + th <= 0.2          # flutter, chaos and tumbling lead (still-air falls)
    F.FeatureSettings(initial_label_probs=(0.5, 0.5 + 5e-7, 0, 0, 0, 0))  # within 1e-6: accepted
    for name, field in F.FeatureSettings.model_fields.items():
        assert field.description, name


@pytest.mark.parametrize("bad", [0, -1, 2.5, True])
def test_bad_n_variants(F, bad):
    with pytest.raises(InputError):
        F.compute_features(SEED, np.arange(4), F.FeatureSettings(), n_variants=bad)


def test_to_npz_roundtrip(backend_name, F, tmp_path):
    f = F.compute_features(SEED, np.arange(10, dtype=np.uint32), F.FeatureSettings())
    path = tmp_path / "features.npz"
    path.write_bytes(b"stale")
    f.to_npz(path)
    assert os.listdir(tmp_path) == ["features.npz"]           # temp file renamed, nothing left
    with np.load(path) as z:
        assert sorted(z.files) == ["durations", "labels", "leaf_id", "phases", "variants"]
        for name in ("labels", "durations", "phases", "variants"):
            np.testing.assert_array_equal(z[name], getattr(f, name))
            assert z[name].dtype == getattr(f, name).dtype
        np.testing.assert_array_equal(z["leaf_id"], f.leaf_id)
