"""Motion tests against expectations typed in here, not read from the code:

* the trajectory features against tests/features_reference.py (its own Table 1, typed from the
  paper, and its own thresholds, Gamma and Dirichlet), on the code's draws;
* the primitive-motion dataset measured from its samples alone (no ``record_specs()``) against the
  ranges it documents (dataset/README.md "Drawn parameters", docs/motion-model.md Eqs. (1)-(2):
  the paper's Sec. 4.1 forms with leafpipe's stated ranges) and the closed forms of Eqs. (1)-(2).

Slack on measured amplitudes: every record is band-limited to 5 Hz (its Fourier series truncated),
which rounds the peaks of Eq. (1)'s half-period segments by up to about 1 % (measured 0.8-0.9 %) and
rings a little at TC's random joints (up to 4.2 %); 3 % (5 % for TC) covers it, far below the gap
to a wrong range (e.g. A_y's range where A_x's belongs is a third lower).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from features_reference import TABLE1, cdf_thresholds, features_reference
from leafpipe import backend

IDX = {n: i for i, n in enumerate(("SD", "PT", "TC", "PF", "TH", "PS"))}   # labels L1..L6 (paper order)


# ------------------------------------------------------------------------------------- features
@pytest.fixture(scope="module")
def F():
    backend.init_backend("llvm")
    from leafpipe.motion import features

    return features


def test_reference_thresholds_from_table1_by_hand():
    """The reference's thresholds: Table 1's rows renormalised (rows SD and PF sum to 1.0001 as
    printed, TC to 0.9999), cumulated; worked out by hand for rows SD and PF."""
    sd = np.array([0.1538, 0.5, 0.5385, 0.577, 0.8847]) / 1.0001
    np.testing.assert_allclose(cdf_thresholds(TABLE1[0]), sd, rtol=1e-6)
    np.testing.assert_allclose(cdf_thresholds(TABLE1[3]), np.array([0.0, 0.0, 0.0, 0.6957, 0.7827]) / 1.0001, rtol=1e-6)
    np.testing.assert_allclose(cdf_thresholds((6, 5, 4, 3, 2, 1)), np.cumsum([6, 5, 4, 3, 2])[:5] / 21, rtol=1e-6)


@pytest.mark.parametrize("alpha,probs,n_variants", [(1.0, tuple(np.arange(6, 0, -1) / 21), 8),
                                                     (0.4, (0.5, 0.1, 0.1, 0.1, 0.1, 0.1), 3)])
def test_features_equal_the_independent_reference(F, alpha, probs, n_variants):
    """Every label, variant and phase of 100k leaves equal to the reference's; durations within
    1e-6 (both in float32, exp and log of different libraries)."""
    st = F.FeatureSettings(duration_concentration=alpha, initial_label_probs=probs)
    ids = np.arange(100_000, dtype=np.uint32)
    got = F.compute_features(77, ids, st, n_variants=n_variants)
    ref = features_reference(F.draw_numpy(77, ids), alpha, probs, n_variants)
    assert np.array_equal(got.labels, ref["labels"]), np.argwhere(got.labels != ref["labels"])[:5]
    assert np.array_equal(got.variants, ref["variants"])
    assert np.array_equal(got.phases, ref["phases"])
    np.testing.assert_allclose(got.durations, ref["durations"], rtol=0, atol=1e-6)


# -------------------------------------------------------------------------------------- dataset
# dataset/README.md "Drawn parameters" (the ranges leafpipe documents for the paper's Eqs. (1)-(2)).
# Descents are those of the 80 g/m^2 reference plate; SD, PF, TC and PT add a glide G (a constant v_x).
DESCENT = {"SD": (0.78, 0.92), "PT": (0.78, 0.92), "TC": (0.72, 0.88), "PF": (0.72, 0.86), "TH": (0.72, 0.86),
           "PS": (0.74, 0.88)}
RECORD_S, RATE_HZ = 8.0, 120.0


@pytest.fixture(scope="module")
def samples():
    """(6, V, S, 4) float64 samples of a fresh build (the shipped file is compared with it byte for
    byte in test_dataset.py)."""
    from leafpipe.motion.dataset import build_dataset

    ds = build_dataset()
    assert ds.rate_hz == RATE_HZ and ds.samples.shape[2] == RECORD_S * RATE_HZ
    return ds.samples.astype(np.float64)


def _t(samples):
    return np.arange(samples.shape[2]) / RATE_HZ


def _descent(rec):
    return -rec[:, 1].mean()                       # U: the mean of -v_y over the looping record


def _peak_hz(x):
    """The strongest frequency of a periodic record (Hz, a multiple of 1 / RECORD_S)."""
    spec = np.abs(np.fft.rfft(x - x.mean()))
    return np.argmax(spec) / RECORD_S


def _within(x, lo, hi, slack):
    return lo * (1 - slack) <= x <= hi * (1 + slack)


def test_descent_speeds_in_the_documented_ranges(samples):
    for name, (lo, hi) in DESCENT.items():
        for v in range(samples.shape[1]):
            assert lo <= _descent(samples[IDX[name], v]) <= hi, (name, v)


def _parts(rec, n):
    """The record cut into n equal parts in time (Eq. (1)'s segments when n is the segment count)."""
    t = np.arange(rec.shape[0]) / RATE_HZ
    return [rec[(t >= j * RECORD_S / n) & (t < (j + 1) * RECORD_S / n)] for j in range(n)]


def test_pf_eq1_segments(samples):
    """PF (Eq. (1)) plus a glide: v_x = G - A_x cos(Omega t), v_y = -U + A_y sin(2 Omega t): flutter
    at Omega / 2 pi in 1.25-2.0 Hz, zeros of v_x - G every half period pi / Omega, so the record is
    2 f T half-period segments swinging to alternate sides about the glide, each with A_x / U in
    0.9-1.2 and A_y / U in 0.3-0.6; G / U in 0.2-0.8 (the mean v_x: alternate swings of similar
    length cancel, within 5 %)."""
    for v in range(samples.shape[1]):
        rec = samples[IDX["PF"], v]
        u, f = _descent(rec), _peak_hz(rec[:, 0])
        assert 1.25 <= f <= 2.0, (v, f)
        glide = rec[:, 0].mean()
        assert _within(glide / u, 0.2, 0.8, 0.05), (v, glide / u)
        n = round(2 * f * RECORD_S)
        sides = []
        for part in _parts(rec, n):
            sw = part[:, 0] - glide
            assert _within(np.abs(sw).max() / u, 0.9, 1.2, 0.05), (v, np.abs(sw).max() / u)
            assert _within(np.abs(part[:, 1] + u).max() / u, 0.3, 0.6, 0.03), (v, np.abs(part[:, 1] + u).max() / u)
            sides.append(np.sign(sw.sum()))
        assert all(a == -b for a, b in zip(sides, sides[1:], strict=False)), (v, sides)
        assert np.all(rec[:, 2] == 0.0)                                  # planar


def test_pt_eq1_segments_and_tumbling(samples):
    """PT: Eq. (1) segments all to one side at f = 1-2.5 segments (revolutions) a second, each
    with A_y / U in 0.2-0.6 and A_x / U in 0.6-1.0 (on average over the record: the rectified sine's
    component at f), on a glide G / U in 0.1-0.4; the leaf turns one revolution a segment, so the mean angular velocity is 2 pi f."""
    for v in range(samples.shape[1]):
        rec = samples[IDX["PT"], v]
        u, f = _descent(rec), _peak_hz(rec[:, 0])
        assert 1.0 <= f <= 2.5, (v, f)
        # v_x = G + A sin(pi f tau) in every segment of 1 / f: a rectified sine on the glide, whose
        # mean is G + (2/pi) A and whose component at f is 4 A / (3 pi) (both kept by the 5 Hz band
        # limit, which cuts the higher harmonics and rounds the joints' cusps)
        n = rec.shape[0]
        amp = 2 * np.abs(np.fft.rfft(rec[:, 0]))[round(f * RECORD_S)] / n * 3 * math.pi / 4
        glide = rec[:, 0].mean() - 2 / math.pi * amp
        assert _within(amp / u, 0.6, 1.0, 0.03), (v, amp / u)
        assert _within(glide / u, 0.1, 0.4, 0.05), (v, glide / u)
        assert rec[:, 0].min() > 0.0                                     # glides to one side
        for part in _parts(rec, round(f * RECORD_S)):
            assert _within(np.abs(part[:, 1] + u).max() / u, 0.2, 0.6, 0.03), v
        assert rec[:, 3].mean() == pytest.approx(2 * math.pi * f, rel=1e-3)


def test_tc_amplitudes(samples):
    """TC: random Eq. (1) segments, A_x / U at most 1.2, on a glide G / U of at most 0.8: the
    sideways speed |v_x| stays below 2.0 U (5 % slack: ringing at random joints)."""
    for v in range(samples.shape[1]):
        rec = samples[IDX["TC"], v]
        assert np.abs(rec[:, 0]).max() / _descent(rec) <= 2.0 * 1.05, v


def _helix(rec):
    """Horizontal path of a helix record about its axis (x, z), the rotation frequency f (Hz) and
    the frequency of the radius' oscillation (Hz). Positions are the integrated velocity (trapezoid,
    the loop closed by the wrap step) less their mean: Eq. (2)'s x and z average 0 over whole turns."""
    vel = np.concatenate([rec, rec[:1]])
    p = np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (vel[1:, :3] + vel[:-1, :3]), axis=0) / RATE_HZ])
    x, z = p[:-1, 0] - p[:-1, 0].mean(), p[:-1, 2] - p[:-1, 2].mean()
    ang = np.unwrap(np.arctan2(z, x))
    turns = (ang[-1] - ang[0] + math.remainder(math.atan2(z[0], x[0]) - ang[-1], 2 * math.pi)) / (2 * math.pi)
    r = np.hypot(x, z)
    return r, abs(turns) / RECORD_S, _peak_hz(r)


def test_th_eq2_rose(samples):
    """TH (Eq. (2)): x = A_e cos(Omega t)(1 + E_e sin(k Omega t)), z = A_e sin(Omega t)(...), with
    Omega / 2 pi in 0.6-0.9 Hz, k = 2 (the radius oscillates at twice the rotation), A_e 0.04-0.08 m
    and E_e 0.8-0.95: the radius spans A_e (1 - E_e) .. A_e (1 + E_e). Trapezoid positions at 120 Hz
    are within about 1 % of the radius (((k + 1) Omega dt)^2 / 12), hence 3 % and 0.02 on E_e."""
    for v in range(samples.shape[1]):
        r, f, f_r = _helix(samples[IDX["TH"], v])
        assert 0.6 - 1e-9 <= f <= 0.9 + 1e-9 and f * RECORD_S == pytest.approx(round(f * RECORD_S), abs=1e-3), (v, f)
        assert f_r == pytest.approx(2 * f, abs=1e-9), (v, f, f_r)          # k = 2
        a, e = (r.max() + r.min()) / 2, (r.max() - r.min()) / (r.max() + r.min())
        assert _within(a, 0.04, 0.08, 0.03), (v, a)
        assert 0.8 - 0.02 <= e <= 0.95 + 0.02, (v, e)
        assert samples[IDX["TH"], v][:, 1].std() < 1e-3 * _descent(samples[IDX["TH"], v])   # y = h - U t


def test_ps_eq2_helix(samples):
    """PS (Eq. (2), E_e ~ 0, k = 1): a helix of radius A_e 0.08-0.14 m turning at 0.75-1.25 Hz,
    E_e <= 0.02 (the radius varies by at most 2 %, plus 0.5 % of integration), descending steadily
    (y = h - U t)."""
    for v in range(samples.shape[1]):
        rec = samples[IDX["PS"], v]
        r, f, _ = _helix(rec)
        assert 0.75 - 1e-9 <= f <= 1.25 + 1e-9, (v, f)
        a = (r.max() + r.min()) / 2
        assert _within(a, 0.08, 0.14, 0.01), (v, a)
        assert (r.max() - r.min()) / (r.max() + r.min()) <= 0.02 + 0.005, v
        assert rec[:, 1].std() < 1e-3 * _descent(rec)                    # y = h - U t: pitch U / f a turn


def test_sd_disturbance(samples):
    """SD: uniform descent on a glide G / U in 0.4-0.8 along x, plus a disturbance of RMS 4 % of U
    per component, always descending."""
    for v in range(samples.shape[1]):
        rec = samples[IDX["SD"], v]
        u = _descent(rec)
        rms = np.sqrt(((rec[:, :3] - rec[:, :3].mean(axis=0)) ** 2).mean(axis=0))
        np.testing.assert_allclose(rms / u, 0.04, rtol=2e-3)
        assert _within(rec[:, 0].mean() / u, 0.4, 0.8, 1e-4)
        assert abs(rec[:, 2].mean()) < 1e-6 and rec[:, 1].max() < 0
