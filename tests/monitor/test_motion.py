"""Drift-free integration and AC-coupling correction (agent/monitor/motion.py) on synthetic signals.

The measured channel is made by passing an exactly known acceleration through first-order
high-passes (independent discretisation: scipy.signal.lsim of the analogue s / (s + w_c)), so the
references are the analytic displacement and velocity of the sinusoids.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from agent.monitor import motion

FS = 2048.0
CORNERS = (0.5, 0.06)  # NI-9234 AC coupling, PCB 393B04 discharge (DOMAIN.md)
FREQS = np.array([0.7, 2.0, 8.0, 20.0])
AMPS_M = np.array([2e-4, 5e-5, 1e-5, 2e-6])


def _truth(t):
    w = 2 * np.pi * FREQS
    y = np.sum(AMPS_M[:, None] * np.sin(w[:, None] * t), axis=0)
    v = np.sum((AMPS_M * w)[:, None] * np.cos(w[:, None] * t), axis=0)
    a = np.sum((-AMPS_M * w**2)[:, None] * np.sin(w[:, None] * t), axis=0)
    return y, v, a


def _instrument(a, t):
    out = a
    for c in CORNERS:
        wc = 2 * np.pi * c
        _, out, _ = signal.lsim(([1.0, 0.0], [1.0, wc]), out, t)
    return out


def _single_tone_gain(x, t, f):
    """Complex amplitude of x at frequency f by least squares on sin/cos."""
    w = 2 * np.pi * f
    basis = np.column_stack([np.sin(w * t), np.cos(w * t)])
    coef, *_ = np.linalg.lstsq(basis, x, rcond=None)
    return coef[0] + 1j * coef[1]


@pytest.fixture(scope="module")
def record():
    t = np.arange(0.0, 60.0, 1 / FS)
    y, v, a = _truth(t)
    # zero initial state in lsim = sensor switched on at t = 0 with a at rest: fine after the
    # settling we skip below
    am = _instrument(a, t)
    return t, y, v, a, am


def test_band_gain_near_one_inside_band_and_filter_follows_it(record):
    t, y, v, a, am = record
    band = motion.BandDesign(band_lo_hz=0.1, band_hi_hz=60.0)
    mot = motion.integrate_motion(am, FS, CORNERS, band)
    late = t > 30.0
    for f, amp in zip(FREQS, AMPS_M, strict=True):
        g_pred = motion.band_gain(np.array([f]), "disp", CORNERS, band)[0]
        g_meas = _single_tone_gain(mot.disp_m[late], t[late], f) / (amp * 1.0)
        assert abs(g_meas - g_pred) < 0.01, (f, g_meas, g_pred)
        gv = _single_tone_gain(mot.vel_m_s[late], t[late], f) / (1j * amp * 2 * np.pi * f)
        gv_pred = motion.band_gain(np.array([f]), "vel", CORNERS, band)[0]
        assert abs(gv - gv_pred) < 0.01
    # inside the quake band the corrected chain is within 3 % in amplitude
    g = motion.band_gain(np.array([0.7, 2.0, 8.0]), "disp", CORNERS, band)
    assert np.all(np.abs(np.abs(g) - 1.0) < 0.03)


def test_correction_beats_uncorrected_at_low_frequency():
    band = motion.BandDesign(band_lo_hz=0.1, band_hi_hz=60.0)
    f = np.array([0.3, 0.5, 1.0])
    corr = motion.band_gain(f, "acc", CORNERS, band)
    raw = motion.band_gain(f, "acc", CORNERS, band, correct_instrument=False)
    assert np.all(np.abs(np.abs(corr) - 1) < 0.05)
    # uncorrected: the 0.5 Hz AC coupling alone costs ~29 % at 0.5 Hz
    assert np.abs(raw[1]) < 0.75


def test_displacement_matches_truth_in_band(record):
    """With the phase of the low-pass accounted for, displacement error < 2 % of its RMS."""
    t, y, v, a, am = record
    band = motion.BandDesign(band_lo_hz=0.1, band_hi_hz=60.0)
    mot = motion.integrate_motion(am, FS, CORNERS, band)
    late = t > 30.0
    # reference: each true tone times the predicted chain gain (independent of the IIR run)
    w = 2 * np.pi * FREQS
    g = motion.band_gain(FREQS, "disp", CORNERS, band)
    ref = np.sum(
        (AMPS_M * np.abs(g))[:, None] * np.sin(w[:, None] * t + np.angle(g)[:, None]), axis=0
    )
    err = np.sqrt(np.mean((mot.disp_m[late] - ref[late]) ** 2)) / np.sqrt(np.mean(y[late] ** 2))
    assert err < 0.02


def test_drift_free_with_offset():
    """A DC offset after the AC coupling (ADC offset) leaves no drift in velocity/displacement;
    broadband sensor noise (3e-5 m/s^2 RMS, DOMAIN.md) stays a bounded micrometre wander."""
    t = np.arange(0.0, 120.0, 1 / FS)
    band = motion.BandDesign(band_lo_hz=0.2)
    late = t > 90
    mot = motion.integrate_motion(np.full(t.size, 0.01), FS, CORNERS, band)
    # a naive double integral would reach 0.5 * 0.01 * 120^2 = 72 m
    assert np.max(np.abs(mot.disp_m[late])) < 1e-9
    assert np.max(np.abs(mot.vel_m_s[late])) < 1e-8
    noise = np.random.default_rng(0).normal(0, 3e-5, t.size)
    mot = motion.integrate_motion(0.01 + noise, FS, CORNERS, band)
    assert np.max(np.abs(mot.disp_m[late])) < 5e-6
    assert np.max(np.abs(mot.vel_m_s[late])) < 2e-5


def test_streaming_equals_batch_and_2d_blocks(record):
    t, y, v, a, am = record
    n = 20000
    x = np.column_stack([am[:n], 0.5 * am[:n]])
    batch = motion.integrate_motion(x, FS, CORNERS)
    integ = motion.MotionIntegrator(FS, CORNERS)
    parts = [integ.update(x[i : i + 1234]) for i in range(0, n, 1234)]
    disp = np.concatenate([p.disp_m for p in parts])
    np.testing.assert_allclose(disp, batch.disp_m, rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(batch.disp_m[:, 1], 0.5 * batch.disp_m[:, 0], rtol=1e-12)


def test_force_band_matches_acc_band_when_no_instrument():
    """The force filter equals the acceleration filter of a DC-coupled channel (same B(s))."""
    f = np.array([0.3, 3.0, 30.0])
    np.testing.assert_allclose(motion.band_gain(f, "force"), motion.band_gain(f, "acc"), rtol=1e-12)


def test_bad_design_rejected():
    with pytest.raises(motion.MotionConfigError):
        motion.design_sos("disp", 100.0, (0.5,), motion.BandDesign(band_hi_hz=60.0))
    with pytest.raises(motion.MotionConfigError):
        motion.design_sos("disp", 2048.0, (-1.0,))
    with pytest.raises(motion.MotionConfigError):
        motion.design_sos("acc", 2048.0, (), motion.BandDesign(band_lo_hz=5.0, band_hi_hz=1.0))
