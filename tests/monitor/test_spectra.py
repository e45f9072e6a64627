"""Marginal spectrum, Eq 5-1 fit (thesis 5.3, Table 5-2) and the SDOF response spectrum.

The response spectrum is checked against closed-form SDOF solutions (ramp: exact for the
piecewise-linear Nigam-Jennings recurrence; harmonic: Chopra's forced-vibration solution) and
against scipy.signal.lsim and a fine RK4 integration on a synthetic accelerogram. There is no
recorded accelerogram (El Centro etc.) in this offline workspace, so no published spectrum values
are used.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from agent.monitor.hht import hilbert_spectrum
from agent.monitor.spectra import (
    SpectrumInputError,
    _sdof_coefficients,
    _sdof_peaks,
    fit_sqrs,
    marginal_spectrum,
    response_spectrum,
    sqrs_model,
)

# Table 5-2, 400 mm opening, accelerometer SN44328
K_TABLE = (28.5064, -14.177, 1.4531, -0.21414)
F81 = np.linspace(0.0, 8.0, 81)  # 81 points (DFE = 77); the thesis does not print its grid


# ---- marginal spectrum ----------------------------------------------------------------------


def test_marginal_spectrum_of_tones() -> None:
    fs = 512.0
    t = np.arange(8192) / fs
    imfs = np.vstack([0.7 * np.cos(2 * np.pi * 40 * t), 0.2 * np.cos(2 * np.pi * 5 * t)])
    edges = np.arange(0.0, 64.5, 0.5)
    ms = marginal_spectrum(imfs, fs, freq_edges_hz=edges, normalize="mean")
    near40 = np.abs(ms.freq_hz - 40) < 1.0
    near5 = np.abs(ms.freq_hz - 5) < 1.0
    # time-averaged amplitude: all of each tone's amplitude in its bins
    assert ms.h[near40].sum() == pytest.approx(0.7, rel=0.01)
    assert ms.h[near5].sum() == pytest.approx(0.2, rel=0.01)
    assert ms.h[~(near40 | near5)].sum() < 0.01
    # Eq 3-183 as written integrates over time: T times the mean
    mi = marginal_spectrum(imfs, fs, freq_edges_hz=edges)
    assert np.allclose(mi.h, ms.h * t.size / fs)
    # same marginal from a time-binned Hilbert spectrum
    hs = hilbert_spectrum(imfs, fs, freq_edges_hz=edges, time_bin_s=0.3)
    assert np.allclose(marginal_spectrum(hs).h, mi.h, rtol=1e-9, atol=1e-12)
    e = marginal_spectrum(imfs, fs, freq_edges_hz=edges, weight="energy", normalize="mean")
    assert e.h[near40].sum() == pytest.approx(0.49, rel=0.02)


# ---- fit of Eq 5-1 --------------------------------------------------------------------------


def test_fit_sqrs_recovers_table_5_2_row_without_noise() -> None:
    y = sqrs_model(F81, *K_TABLE)
    fit = fit_sqrs(F81, y)
    assert np.allclose(fit.k, K_TABLE, rtol=1e-5)
    assert fit.dfe == 77
    assert fit.sse < 1e-12 and fit.rsquare == pytest.approx(1.0)


def test_fit_sqrs_recovers_known_factors_from_noisy_samples() -> None:
    rng = np.random.default_rng(44328)
    truth = sqrs_model(F81, *K_TABLE)
    ks = []
    for _ in range(20):
        y = truth * (1 + 0.02 * rng.standard_normal(F81.size))  # 2 % scatter
        ks.append(fit_sqrs(F81, y).k)
    ks = np.array(ks)
    med = np.median(ks, axis=0)
    assert np.allclose(med, K_TABLE, rtol=0.05), med
    assert np.all(np.abs(ks[:, 1] - K_TABLE[1]) / abs(K_TABLE[1]) < 0.2)


def test_fit_sqrs_statistics_follow_table_definitions() -> None:
    rng = np.random.default_rng(1)
    y = sqrs_model(F81, *K_TABLE) + 0.18803 * rng.standard_normal(F81.size)  # Table RMSE
    fit = fit_sqrs(F81, y)
    resid = y - fit(F81)
    sse = float(np.sum(resid**2))
    assert fit.sse == pytest.approx(sse, rel=1e-9)
    sst = float(np.sum((y - y.mean()) ** 2))
    assert fit.rsquare == pytest.approx(1 - sse / sst, rel=1e-12)
    assert fit.adjrsquare == pytest.approx(1 - (1 - fit.rsquare) * 80 / 77, rel=1e-12)
    assert fit.rmse == pytest.approx(np.sqrt(sse / 77), rel=1e-12)
    # the fitted RMSE estimates the noise level (chi-square, 77 dof: +-25 % is ~3 sigma)
    assert 0.75 * 0.18803 < fit.rmse < 1.25 * 0.18803
    # no worse than the true parameters (the fit is the least-squares minimum)
    assert fit.sse <= float(np.sum((y - sqrs_model(F81, *K_TABLE)) ** 2)) * (1 + 1e-9)
    # the published row obeys the same definitions
    assert np.sqrt(2.7223 / 77) == pytest.approx(0.18803, rel=1e-4)
    assert 1 - (1 - 0.99694) * 80 / 77 == pytest.approx(0.99682, abs=1e-5)


def test_fit_sqrs_bad_input() -> None:
    with pytest.raises(SpectrumInputError):
        fit_sqrs(F81[:4], F81[:4])
    y = sqrs_model(F81, *K_TABLE)
    y[3] = np.nan
    with pytest.raises(SpectrumInputError, match="finite"):
        fit_sqrs(F81, y)


# ---- SDOF response spectrum -----------------------------------------------------------------


def _ramp_response(t, b, w, z):
    """Closed-form u(t) of u'' + 2 z w u' + w^2 u = -b t from rest."""
    wd = w * np.sqrt(1 - z * z)
    c1 = -2 * z * b / w**3
    c2 = b * (1 - 2 * z * z) / (w * w * wd)
    up = -b / w**2 * (t - 2 * z / w)
    return up + np.exp(-z * w * t) * (c1 * np.cos(wd * t) + c2 * np.sin(wd * t))


def test_response_spectrum_exact_for_ramp_input() -> None:
    dt = 0.01
    t = np.arange(0, 3.0 + dt / 2, dt)
    b = 2.0  # m/s^3
    acc = b * t
    periods = np.array([0.1, 0.3, 1.0, 2.5])
    z = 0.05
    rs = response_spectrum(acc, dt, periods, z, pad_s=0.0)
    for T, sd, psv, psa in zip(periods, rs.sd, rs.psv, rs.psa, strict=True):
        w = 2 * np.pi / T
        u = _ramp_response(t, b, w, z)
        assert sd == pytest.approx(np.max(np.abs(u)), rel=1e-9)
        assert psv == pytest.approx(w * sd, rel=1e-12)
        assert psa == pytest.approx(w * w * sd, rel=1e-12)


def test_response_spectrum_harmonic_closed_form() -> None:
    # u'' + 2 z w u' + w^2 u = -A sin(W t) from rest (Chopra 2012, Eq 3.2.2 - 3.2.4)
    A, W, z = 1.5, 2 * np.pi * 2.0, 0.02
    dt = 0.0005
    t = np.arange(0, 20.0, dt)
    acc = A * np.sin(W * t)
    periods = np.array([0.2, 0.5, 1.3])
    rs = response_spectrum(acc, dt, periods, z, pad_s=0.0)
    for T, sd in zip(periods, rs.sd, strict=True):
        w = 2 * np.pi / T
        wd = w * np.sqrt(1 - z * z)
        r = W / w
        p0 = -A
        den = (1 - r * r) ** 2 + (2 * z * r) ** 2
        C = p0 / w**2 * (1 - r * r) / den
        D = p0 / w**2 * (-2 * z * r) / den
        Bc = -D
        Ac = (Bc * z * w - C * W) / wd
        u = np.exp(-z * w * t) * (Ac * np.sin(wd * t) + Bc * np.cos(wd * t))
        u += C * np.sin(W * t) + D * np.cos(W * t)
        assert sd == pytest.approx(np.max(np.abs(u)), rel=2e-4)


def _synthetic_accelerogram(dt: float, dur: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(0, dur, dt)
    env = (t / 2.0) ** 2 * np.exp(-t / 2.0)
    b, a = scipy.signal.butter(2, [0.3, 15.0], btype="band", fs=1 / dt)
    return 2.0 * env * scipy.signal.lfilter(b, a, rng.standard_normal(t.size))


def test_response_spectrum_matches_lsim_and_rk4() -> None:
    dt = 0.01
    acc = _synthetic_accelerogram(dt, 20.0, 7)
    periods = np.array([0.05, 0.2, 0.5, 1.0, 3.0])
    z = 0.05
    rs = response_spectrum(acc, dt, periods, z, pad_s=0.0)
    t = np.arange(acc.size + 1) * dt
    a_in = np.concatenate([[0.0], acc])
    for T, sd, sa in zip(periods, rs.sd, rs.sa, strict=True):
        w = 2 * np.pi / T
        sys = (
            np.array([[0, 1], [-(w**2), -2 * z * w]]),
            np.array([[0], [-1]]),
            np.eye(2),
            np.zeros((2, 1)),
        )
        _, y, _ = scipy.signal.lsim(sys, a_in, t, interp=True)
        assert sd == pytest.approx(np.max(np.abs(y[:, 0])), rel=1e-6)
        absacc = -(w**2 * y[:, 0] + 2 * z * w * y[:, 1])
        assert sa == pytest.approx(np.max(np.abs(absacc)), rel=1e-6)
    # independent fine RK4 (20 substeps per sample, input linearly interpolated)
    T = 0.5
    w = 2 * np.pi / T
    sub = 20
    h = dt / sub
    ti = np.arange((a_in.size - 1) * sub + 1) * h
    ai = np.interp(ti, t, a_in)
    ah = np.interp(ti[:-1] + h / 2, t, a_in)

    def f(u, v, a):
        return v, -a - 2 * z * w * v - w * w * u

    u = v = 0.0
    umax = 0.0
    for i in range(ti.size - 1):
        k1 = f(u, v, ai[i])
        k2 = f(u + h / 2 * k1[0], v + h / 2 * k1[1], ah[i])
        k3 = f(u + h / 2 * k2[0], v + h / 2 * k2[1], ah[i])
        k4 = f(u + h * k3[0], v + h * k3[1], ai[i + 1])
        u += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        if (i + 1) % sub == 0:
            umax = max(umax, abs(u))
    assert rs.sd[periods == T][0] == pytest.approx(umax, rel=1e-6)


def _expm_coefficients(omega: float, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference: the step matrices from one 4 x 4 block matrix exponential (Van Loan 1978),
    what response_spectrum used before its closed form."""
    M = np.zeros((4, 4))
    M[:2, :2] = np.array([[0.0, 1.0], [-(omega**2), -2.0 * zeta * omega]]) * dt
    M[:2, 2] = np.array([0.0, -1.0]) * dt
    M[2, 3] = 1.0
    E = scipy.linalg.expm(M)
    return E[:2, :2], np.column_stack([E[:2, 2] - E[:2, 3], E[:2, 3]])


@pytest.mark.parametrize("dt", [1 / 2048, 1 / 200, 0.02])
@pytest.mark.parametrize("zeta", [0.0, 0.02, 0.05, 0.3, 0.9])
def test_closed_form_step_coefficients_equal_the_matrix_exponential(dt, zeta) -> None:
    # the analyze grid (0.2-50 Hz) and beyond: omega dt from 6e-4 (Taylor branch) to 60
    omega = 2 * np.pi * np.geomspace(0.05, 500.0, 40)
    A, B = _sdof_coefficients(omega, zeta, dt)
    for i, w in enumerate(omega):
        Ae, Be = _expm_coefficients(float(w), zeta, dt)
        # entries near zero (sin(omega dt) ~ 0) are compared on their natural scale:
        # displacement ~ 1/omega of velocity; B's rows ~ min(dt, 1/omega)^2 and min(dt, 1/omega)
        h = min(dt, 1.0 / w)
        scale_a = np.array([[1.0, 1.0 / w], [w, 1.0]])
        scale_b = np.array([[h * h, h * h], [h, h]])
        assert np.all(np.abs(A[i] - Ae) <= 1e-10 * np.abs(Ae) + 1e-13 * scale_a), (w, A[i], Ae)
        assert np.all(np.abs(B[i] - Be) <= 1e-10 * np.abs(Be) + 1e-13 * scale_b), (w, B[i], Be)


def test_response_spectrum_equals_the_expm_recurrence_on_an_accelerogram() -> None:
    dt = 1 / 2048
    acc = _synthetic_accelerogram(dt, 12.0, 11)
    periods = 1 / np.geomspace(0.2, 50.0, 60)
    for zeta in (0.02, 0.05):
        rs = response_spectrum(acc, dt, periods, zeta)
        # the same recurrence with the expm coefficients, run by the same kernel
        omega = 2 * np.pi / periods
        A = np.empty((periods.size, 2, 2))
        B = np.empty((periods.size, 2, 2))
        for i, w in enumerate(omega):
            A[i], B[i] = _expm_coefficients(float(w), zeta, dt)
        n_pad = int(np.ceil(periods.max() / dt)) + 1
        x = np.concatenate([[0.0], acc, np.zeros(n_pad)])
        peaks = np.zeros((periods.size, 3))
        _sdof_peaks(x, A, B, omega, zeta, peaks)
        np.testing.assert_allclose(rs.sd, peaks[:, 0], rtol=1e-10)
        np.testing.assert_allclose(rs.sv, peaks[:, 1], rtol=1e-10)
        np.testing.assert_allclose(rs.sa, peaks[:, 2], rtol=1e-10)


def test_response_spectrum_limits() -> None:
    dt = 0.005
    acc = _synthetic_accelerogram(dt, 15.0, 3)
    pga = np.max(np.abs(acc))
    rs = response_spectrum(acc, dt, np.array([0.0, 0.01]), 0.05)
    assert rs.psa[0] == pga and rs.sd[0] == 0.0
    assert rs.psa[1] == pytest.approx(pga, rel=0.02)  # rigid oscillator follows the ground
    # very flexible oscillator (T >> record): relative displacement = -ground displacement
    vg = np.cumsum(np.concatenate([[0.0], (acc[1:] + acc[:-1]) / 2])) * dt
    dg = np.cumsum(np.concatenate([[0.0], (vg[1:] + vg[:-1]) / 2])) * dt
    flex = response_spectrum(acc, dt, np.array([2000.0]), 0.05, pad_s=0.0)
    assert flex.sd[0] == pytest.approx(np.max(np.abs(dg)), rel=0.02)
    # padding catches a peak after the record: zero padding never lowers the peak
    rs0 = response_spectrum(acc, dt, np.array([2.0, 5.0]), 0.05, pad_s=0.0)
    rs1 = response_spectrum(acc, dt, np.array([2.0, 5.0]), 0.05)
    assert np.all(rs1.sd >= rs0.sd)


def test_response_spectrum_bad_input() -> None:
    with pytest.raises(SpectrumInputError):
        response_spectrum(np.zeros(10), -0.01, np.array([1.0]))
    with pytest.raises(SpectrumInputError):
        response_spectrum(np.zeros(10), 0.01, np.array([1.0]), damping_ratio=1.5)
    with pytest.raises(ValueError, match="non-finite"):
        response_spectrum(np.array([0.0, np.nan, 1.0]), 0.01, np.array([1.0]))
