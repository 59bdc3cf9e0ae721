"""Tests of the primitive-motion dataset (Li et al. 2015, Eqs. 1-3) against closed forms."""

from __future__ import annotations

import hashlib
import re
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from conftest import ROOT
from leafpipe.motion import dataset as D
from leafpipe.errors import DatasetError

IDX = {name: i for i, name in enumerate(D.PRIMITIVES)}
COMMITTED = ROOT / "dataset" / "motion_dataset.npz"      # the file in git, described by dataset/README.md


@pytest.fixture(scope="module")
def ds() -> D.MotionDataset:
    return D.build_dataset()


@pytest.fixture(scope="module")
def specs():
    return D.record_specs(D.DatasetParams())


def _t(ds):
    return np.arange(ds.samples.shape[2]) / ds.rate_hz


def _integrate(v, dt):
    """Periodic-record position from velocity samples (trapezoid), starting at 0."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])


def test_layout(ds):
    p = ds.params
    assert D.PRIMITIVES == ("SD", "PT", "TC", "PF", "TH", "PS")
    assert ds.samples.dtype == np.float32
    assert ds.samples.shape == (6, p.variants, p.samples_per_record, 4)
    assert ds.record_duration_s == pytest.approx(p.record_s, rel=0, abs=1e-12)
    assert ds.version == D.FORMAT_VERSION == 1
    assert np.isfinite(ds.samples).all()
    # Planar primitives lie in x-y.
    for name in ("PT", "TC", "PF"):
        assert np.all(ds.samples[IDX[name], :, :, 2] == 0.0)


def test_mean_descent_equals_u_and_physical_range(ds):
    descent = -ds.samples[..., 1].astype(np.float64).mean(axis=2)      # whole periods
    np.testing.assert_allclose(descent, ds.mean_descent, rtol=1e-4, atol=0)
    assert descent.min() >= 0.3 and descent.max() <= 2.0


def test_dominant_frequency_in_range(ds):
    """PF/PT/PS: FFT peak of v_x (TC, chaotic, has no single peak; TH: see the rose test)."""
    t_rec = ds.record_duration_s
    for name in ("PF", "PT", "PS"):
        for v in range(ds.samples.shape[1]):
            vx = ds.samples[IDX[name], v, :, 0].astype(np.float64)
            spec = np.abs(np.fft.rfft(vx - vx.mean()))
            f_peak = np.argmax(spec) / t_rec
            assert 0.6 <= f_peak <= 3.0, (name, v, f_peak)      # physical rates (TH/PS near 1 Hz)
            if name in ("PF", "PS"):    # exactly Omega / 2 pi
                assert f_peak == pytest.approx(ds.frequency_hz[IDX[name], v], abs=1e-9)
    assert np.all(np.isnan(ds.frequency_hz[IDX["SD"]]))
    finite = ds.frequency_hz[1:]
    assert finite.min() >= 0.6 and finite.max() <= 3.0


def test_pf_lateral_amplitude_and_alternation(ds, specs):
    """x from integrated v_x matches Eq. (1) per segment plus the glide G t: swing 2 A_x / Omega,
    alternating sides; the mean sideways velocity is the glide (Eq. (1)'s swings cancel)."""
    dt = 1.0 / ds.rate_hz
    t = _t(ds)
    for v, spec in enumerate(specs[IDX["PF"]]):
        vx = ds.samples[IDX["PF"], v, :, 0].astype(np.float64)
        # each segment's mean v_x is s_j (2/pi) A_x,j (similar, not equal, A_x: nearly cancelling)
        swings = (spec.seg_dir * spec.seg_ax * spec.seg_duration_s).sum() * (2 / np.pi) / spec.record_s
        assert vx.mean() == pytest.approx(spec.glide_mps + swings, abs=1e-4)
        assert abs(swings) < 0.1 * spec.glide_mps
        assert 0.2 * spec.descent_mps <= spec.glide_mps <= 0.8 * spec.descent_mps
        x = _integrate(vx - spec.glide_mps, dt)
        omega = np.pi / spec.seg_duration_s
        assert np.allclose(omega, 2 * np.pi * spec.frequency_hz, rtol=1e-12)
        # Closed form of Eq. (1): x = x_j + s_j (A_x/Omega)(1 - cos(Omega tau)) in segment j.
        j = np.searchsorted(spec.seg_start_s, t, side="right") - 1
        tau = t - spec.seg_start_s[j]
        x0 = np.concatenate([[0.0], np.cumsum(2 * spec.seg_dir * spec.seg_ax / omega)])[j]
        x_ref = x0 + spec.seg_dir[j] * spec.seg_ax[j] / omega[j] * (1 - np.cos(omega[j] * tau))
        half_swing = spec.seg_ax.mean() / omega[0]
        # Trapezoid error ~ (Omega dt)^2 / 12 <= 2.5e-3 of the swing at 2.75 Hz, 120 Hz.
        assert np.max(np.abs(x - x_ref)) < 1e-2 * half_swing     # 1 %: the 5 Hz band limit rounds the joints
        # Peak-to-peak / 2 of x over each swing = A_x / Omega (the nearest sample to a flat turning
        # point misses it by <= (Omega dt)^2 / 2 < 1.1e-2 of the swing at 2.75 Hz, 120 Hz).
        ends = np.append(spec.seg_start_s, ds.record_duration_s)
        for k in range(len(spec.seg_ax) - 1):
            inside = (t >= ends[k]) & (t <= ends[k + 1])
            swing = (x[inside].max() - x[inside].min()) / 2
            assert swing == pytest.approx(spec.seg_ax[k] / omega[k], rel=2.5e-2)
        assert np.all(spec.seg_dir[1:] == -spec.seg_dir[:-1])             # opposite directions


def test_pt_same_direction_and_tumbling(ds, specs):
    for v, spec in enumerate(specs[IDX["PT"]]):
        assert np.all(spec.seg_dir == 1.0)
        vx = ds.samples[IDX["PT"], v, :, 0]
        assert vx.min() >= -1e-6                                            # glides to one side
        w_mean = ds.samples[IDX["PT"], v, :, 3].astype(np.float64).mean()
        assert w_mean == pytest.approx(2 * np.pi * spec.frequency_hz, rel=1e-3)   # f rev/s
    for name in ("PF", "TC", "SD", "TH", "PS"):     # rocking, no net rotation
        w = ds.samples[IDX[name], :, :, 3].astype(np.float64)
        assert np.max(np.abs(w.mean(axis=1))) <= 1e-4 * np.abs(w).max() + 1e-6, name


def _segment_path_lengths(ds, label, variant, starts, glide=0.0):
    """Path lengths [m] of the x-y trajectory between consecutive ``starts`` (and the record end),
    measured from the samples less the glide ``glide`` (m/s along x): positions by trapezoid
    integration of the sampled velocity, the polyline through them cut at the segment ends (linear
    interpolation), sum of |dp|."""
    vel = ds.samples[IDX[label], variant, :, :2].astype(np.float64)
    vel[:, 0] -= glide
    vel = np.concatenate([vel, vel[:1]])                              # the record loops
    t = np.arange(len(vel)) / ds.rate_hz
    pos = np.stack([_integrate(vel[:, k], 1.0 / ds.rate_hz) for k in range(2)], 1)
    ends = np.append(starts, ds.record_duration_s)
    out = []
    for a, b in zip(ends[:-1], ends[1:], strict=True):
        tt = np.concatenate([[a], t[(t > a) & (t < b)], [b]])
        p = np.stack([np.interp(tt, t, pos[:, k]) for k in range(2)], 1)
        out.append(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    return np.array(out)


def test_similar_segment_lengths(ds, specs):
    """PF and PT chain segments of similar path length: each is within ``similar_length_tol`` of
    the base segment, so the spread is at most 2 tol / (1 - tol) of the longest. Lengths are
    measured on the sampled trajectory; the measurement (trapezoid positions, chords for arcs,
    120 Hz) is within 0.25 % of the closed-form arc length here, allowed for by the 1 % slack."""
    tol = D.DatasetParams().similar_length_tol
    bound = 2 * tol / (1 - tol) + 0.01
    spread = {}
    for name in ("PF", "PT", "TC"):
        for v, spec in enumerate(specs[IDX[name]]):
            length = _segment_path_lengths(ds, name, v, spec.seg_start_s, spec.glide_mps)   # Eq. (1)'s own
            # A segment runs at about the descent speed U (|v_y| averages U, |v_x| adds to it).
            assert np.all(length >= spec.descent_mps * spec.seg_duration_s * (1 - 1e-3)), (name, v)
            spread[name, v] = (length.max() - length.min()) / length.max()
    for (name, v), s in spread.items():
        if name != "TC":
            assert s <= bound, (name, v, s, bound)
    # Power: TC selects segments at random, and its spreads are far beyond the bound.
    assert min(s for (name, _), s in spread.items() if name == "TC") > 2 * bound


def test_ps_radius_and_pitch(ds, specs):
    dt = 1.0 / ds.rate_hz
    for v, spec in enumerate(specs[IDX["PS"]]):
        vel = ds.samples[IDX["PS"], v].astype(np.float64)
        x = spec.radius_m + _integrate(vel[:, 0], dt)                     # x(0) = A_e, z(0) = 0
        z = _integrate(vel[:, 2], dt)
        r = np.hypot(x, z)
        assert np.max(np.abs(r - spec.radius_m)) <= spec.radius_m * (spec.eccentricity + 2e-3)
        pitch = 2 * np.pi * spec.descent_mps / spec.omega_rad_s
        drop_per_turn = -vel[:, 1].mean() / spec.frequency_hz
        assert drop_per_turn == pytest.approx(pitch, rel=1e-5)


def test_th_radius_spans_rose(ds, specs):
    dt = 1.0 / ds.rate_hz
    for v, spec in enumerate(specs[IDX["TH"]]):
        assert spec.k == 2 and spec.eccentricity >= 0.8
        vel = ds.samples[IDX["TH"], v].astype(np.float64)
        x = spec.radius_m + _integrate(vel[:, 0], dt)
        z = _integrate(vel[:, 2], dt)
        r = np.hypot(x, z)
        a, e = spec.radius_m, spec.eccentricity
        r_ref = a * (1 + e * np.sin(spec.k * spec.omega_rad_s * _t(ds)))     # Eq. (2)
        # Trapezoid error ~ ((k+1) Omega dt)^2 / 12 ~ 1e-2 of the radius at 1.5 Hz, 120 Hz.
        assert np.max(np.abs(r - r_ref)) < 2e-2 * a
        assert r.max() <= a * (1 + e) * 1.01 and r.max() >= a * (1 + e) * 0.98
        assert r.min() >= a * (1 - e) - 1e-2 * a and r.min() <= a * (1 - e) + 3e-2 * a
        turns = np.unwrap(np.arctan2(z, x))
        assert (turns[-1] - turns[0]) / (2 * np.pi) == pytest.approx(
            spec.frequency_hz * ds.record_duration_s, abs=0.05)


def test_sd_slight_disturbance(ds):
    sd = ds.samples[IDX["SD"]].astype(np.float64)
    u = ds.mean_descent[IDX["SD"]][:, None]
    rms = np.sqrt(((sd[..., 1] + u) ** 2).mean(axis=1))
    np.testing.assert_allclose(rms, ds.params.sd_disturbance * u[:, 0], rtol=1e-3)
    assert np.all(sd[..., 1] < 0)                                           # always descending


def test_seamless_loop(ds):
    """The wrap step (last -> first sample) is no larger than the largest interior step."""
    data = ds.samples.astype(np.float64)
    step = np.abs(np.diff(data, axis=2)).max(axis=2)                        # (6, V, 4)
    wrap = np.abs(data[:, :, 0] - data[:, :, -1])
    assert np.all(wrap <= 1.01 * step + 1e-6)
    # Second difference across the wrap is also like the interior (no kink in w).
    w = data[..., 3]
    d2 = np.abs(np.diff(w, n=2, axis=2)).max(axis=2)
    d2_wrap = np.abs(w[:, :, 1] - 2 * w[:, :, 0] + w[:, :, -1])
    assert np.all(d2_wrap <= 1.01 * d2 + 1e-5)


def _drive(t):
    """An analytic PF-like drive of Eq. (3): V(t), alpha(t)."""
    om = 2 * np.pi * 2.0
    vx, vy = 0.6 * np.sin(om * t), -0.5 - 0.25 * np.sin(2 * om * t)
    return np.hypot(vx, vy), np.arctan2(vy, vx) + np.pi / 2


def test_angular_integrator_against_fine_reference():
    p = D.DatasetParams()
    coef, k_a = p.torque_coef, p.k_a_per_s
    dt, n = 1.0 / (p.rate_hz * p.ode_substeps), 2 * 960 * p.ode_substeps // 8   # 2 s
    half = np.arange(2 * n + 1) * dt / 2
    speed, alpha = _drive(half)
    theta, w = D.integrate_angular(speed, alpha, dt, -alpha[0], 0.0, k_a=k_a, torque_coef=coef)

    def rhs(t, y):
        s, a = _drive(t)
        return D.angular_rhs(y[0], y[1], s, a, k_a, coef)

    t_out = np.arange(n + 1) * dt
    ref = solve_ivp(rhs, (0, t_out[-1]), [-alpha[0], 0.0], method="DOP853", t_eval=t_out,
                    rtol=1e-11, atol=1e-11)
    assert ref.success
    assert np.max(np.abs(theta - ref.y[0])) < 1e-4                          # rad
    assert np.max(np.abs(w - ref.y[1])) < 1e-2                              # rad/s
    # RK4 with a 16x smaller step agrees too.
    fine = np.arange(32 * n + 1) * dt / 32
    s16, a16 = _drive(fine)
    th16, w16 = D.integrate_angular(s16, a16, dt / 16, -alpha[0], 0.0, k_a=k_a, torque_coef=coef)
    assert np.max(np.abs(theta - th16[::16])) < 1e-4
    assert np.max(np.abs(w - w16[::16])) < 1e-2


def test_angular_rhs_closed_form():
    dth, dw = D.angular_rhs(0.3, 2.0, 1.5, 0.2, 4.0, 100.0)
    assert dth == 2.0
    assert dw == pytest.approx(-8.0 - 100.0 * 2.25 * np.cos(0.5) * np.sin(0.5), rel=1e-14)


def test_sample_interpolation(ds):
    s = ds.samples.shape[2]
    out = D.sample(ds, [1, "PF", 5], [0, 3, 7], [0.0, 2.5 / s, -0.5 / s])
    assert out.shape == (3, 4)
    np.testing.assert_array_equal(out[0], ds.samples[1, 0, 0])
    exp1 = 0.5 * (ds.samples[3, 3, 2].astype(np.float64) + ds.samples[3, 3, 3])
    np.testing.assert_allclose(out[1], exp1, rtol=0, atol=1e-12)
    exp2 = 0.5 * (ds.samples[5, 7, -1].astype(np.float64) + ds.samples[5, 7, 0])  # wraps
    np.testing.assert_allclose(out[2], exp2, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(D.sample(ds, 2, 1, [1.25, -3.5]), D.sample(ds, 2, 1, [0.25, 0.5]))


def test_round_trip_and_committed_file(ds, tmp_path):
    path = D.save_dataset(ds, tmp_path / "m.npz")
    back = D.load_dataset(path)
    np.testing.assert_array_equal(back.samples, ds.samples)
    np.testing.assert_array_equal(back.mean_descent, ds.mean_descent)
    np.testing.assert_array_equal(back.frequency_hz, ds.frequency_hz)
    assert back.params == ds.params and back.rate_hz == ds.rate_hz and back.version == 1
    assert not [p for p in tmp_path.iterdir() if p.name != "m.npz"]         # no temp left over
    # Run from the checkout, the shipped dataset is the committed dataset/ file.
    assert D.DEFAULT_PATH.resolve() == COMMITTED.resolve()
    # build_command reproduces the committed file bit-for-bit.
    out = D.build_command(tmp_path / "rebuilt")
    assert out.read_bytes() == COMMITTED.read_bytes()
    assert COMMITTED.stat().st_size < 2_000_000
    assert D.load_dataset().samples.shape == ds.samples.shape


def _members(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_corrupt_files_raise_dataset_error(tmp_path):
    good = tmp_path / "good.npz"
    shutil.copy(D.DEFAULT_PATH, good)

    def expect(path, match):
        with pytest.raises(DatasetError, match=match) as info:
            D.load_dataset(path)
        assert str(path) in str(info.value) and "\n" not in str(info.value)

    expect(tmp_path / "missing.npz", "not found")
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(good.read_bytes()[:5000])
    expect(trunc, "not a valid")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file at all")
    expect(junk, "not a valid")

    m = _members(good)
    tampered = dict(m, samples=m["samples"].copy())
    tampered["samples"][2, 1, 10, 0] += 0.5
    D._write_npz(tmp_path / "tampered.npz", tampered)
    expect(tmp_path / "tampered.npz", "checksum mismatch")

    D._write_npz(tmp_path / "v2.npz", dict(m, version=np.array(2)))
    expect(tmp_path / "v2.npz", r"format version 2 \(supported: 1\)")
    D._write_npz(tmp_path / "nov.npz", {k: a for k, a in m.items() if k != "version"})
    expect(tmp_path / "nov.npz", r"no format version \(supported: 1\)")

    bad = m["samples"][:5]
    D._write_npz(tmp_path / "shape.npz", dict(m, samples=bad, sha256=np.array(D._checksum(bad))))
    expect(tmp_path / "shape.npz", "shape")
    assert zipfile.is_zipfile(good)


def test_deterministic_and_seeded():
    small = D.DatasetParams(variants=2, record_s=2.0, warmup_records=1, ode_substeps=2, th_frequency_hz=(0.5, 1.0))
    a, b = D.build_dataset(small), D.build_dataset(small)
    np.testing.assert_array_equal(a.samples, b.samples)
    c = D.build_dataset(small.model_copy(update={"seed": small.seed + 1}))
    assert not np.array_equal(a.samples, c.samples)


@pytest.mark.slow
def test_cli_build_reproduces_shipped_file(tmp_path):
    """`leafpipe dataset build` (the user's command) rebuilds the shipped file bit for bit."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "leafpipe", "dataset", "build", "--out", str(tmp_path / "dataset")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    built = (tmp_path / "dataset" / "motion_dataset.npz").read_bytes()
    assert built == COMMITTED.read_bytes()
    info = subprocess.run([sys.executable, "-m", "leafpipe", "dataset", "info", str(tmp_path / "dataset" / "motion_dataset.npz")],
                          capture_output=True, text=True, timeout=120)
    assert info.returncode == 0 and '"primitives": [' in info.stdout
    bad = tmp_path / "bad.npz"
    bad.write_bytes(built[:1000])
    info = subprocess.run([sys.executable, "-m", "leafpipe", "dataset", "info", str(bad)], capture_output=True, text=True)
    assert info.returncode == 2 and str(bad) in info.stderr and "Traceback" not in info.stderr


def test_dataset_card_matches_file():
    """dataset/README.md states the committed file's sha256, size, samples checksum and command."""
    card = (ROOT / "dataset" / "README.md").read_text(encoding="utf-8")
    data = COMMITTED.read_bytes()
    file_sha = re.search(r"sha256 \(file\) \| `([0-9a-f]{64})`", card)
    assert file_sha and file_sha.group(1) == hashlib.sha256(data).hexdigest()
    samples_sha = re.search(r"sha256 \(member `samples`.*?\| `([0-9a-f]{64})`", card)
    with np.load(COMMITTED, allow_pickle=False) as z:
        assert samples_sha and samples_sha.group(1) == str(z["sha256"])
        assert z["samples"].shape == (6, 8, 960, 4) and float(z["rate_hz"]) == 120.0
        assert f"{z['samples'].shape}" in card and "120 Hz" in card
    assert f"({len(data):,} bytes" in card
    assert "leafpipe dataset build --out dataset/" in card
    assert all(f"**{name}**" in card for name in D.PRIMITIVES)


def test_non_positive_descent_is_refused(tmp_path):
    """mean_descent divides each leaf's fall time: a zero (not covered by the samples' checksum)
    is refused at load with one line naming the file."""
    data = dict(np.load(D.DEFAULT_PATH))
    data["mean_descent"] = data["mean_descent"].copy()
    data["mean_descent"][2, 0] = 0.0
    bad = tmp_path / "bad.npz"
    np.savez(bad, **data)
    with pytest.raises(DatasetError, match="mean_descent must be > 0") as info:
        D.load_dataset(bad)
    assert str(bad) in str(info.value) and "\n" not in str(info.value)
