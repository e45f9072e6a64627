"""Time-varying-mass integrator (agent/monitor/eom.py) against closed-form solutions.

References are derived independently of the integrator (docs/estimator.md, "Closed forms"):
* constant mass, viscous damping, harmonic force: the exact damped SDOF solution
  (Chopra, Dynamics of Structures, 3.2);
* undamped, linearly decreasing mass ``M = M0 - mu t``: Bessel functions in ``s = M(t)``,
  ``y = sqrt(s) [A J1(x) + B Y1(x)]`` (thesis form) and ``y = A J0(x) + B Y0(x)`` (momentum
  form), ``x = 2 sqrt(k s) / mu`` (Abramowitz & Stegun 9.1.53).
"""

from __future__ import annotations

import numpy as np
import pytest

from agent.monitor import eom
from tests.closed_forms import exact_linear_mass, exact_sdof

# Model-bin values (Table 6-2 and DOMAIN.md): 175 kg stationary + 2.5 t ore, k = 4.55e6 N/m.
K_MODEL = 4.55e6
M_FULL = 2675.0


def _rel_max_err(num, ref):
    return float(np.max(np.abs(num - ref)) / np.max(np.abs(ref)))


@pytest.mark.parametrize("form", ["thesis", "momentum"])
def test_closed_form_bessel_satisfies_ode(form):
    """The Bessel reference itself solves the ODE (central differences, independent of eom)."""
    m0, mu, k = M_FULL, 100.0, K_MODEL
    t = np.linspace(0.0, 24.0, 2001)
    h = 1e-4
    y, _ = exact_linear_mass(t, m0, mu, k, 1e-3, 0.02, form)
    yp, _ = exact_linear_mass(t + h, m0, mu, k, 1e-3, 0.02, form)
    ym, _ = exact_linear_mass(t - h, m0, mu, k, 1e-3, 0.02, form)
    ydd = (yp - 2 * y + ym) / h**2
    yd = (yp - ym) / (2 * h)
    m = m0 - mu * t
    if form == "thesis":
        res = m * ydd + k * y
    else:  # d/dt(M y') = M y'' + M' y'
        res = m * ydd - mu * yd + k * y
    assert np.max(np.abs(res)) / np.max(np.abs(k * y)) < 1e-4
    # and the velocity formula is the derivative of the displacement formula
    h = 1e-5
    yp, _ = exact_linear_mass(t + h, m0, mu, k, 1e-3, 0.02, form)
    ym, _ = exact_linear_mass(t - h, m0, mu, k, 1e-3, 0.02, form)
    _, v = exact_linear_mass(t, m0, mu, k, 1e-3, 0.02, form)
    assert _rel_max_err((yp - ym) / (2 * h), v) < 2e-6


@pytest.mark.parametrize("scheme", ["newmark", "generalized-alpha"])
def test_constant_mass_damped_sdof_exact(scheme):
    m, k, zeta = M_FULL, K_MODEL, 0.02
    t = np.arange(0.0, 3.0, 1.0 / 2400.0)
    omega = 2 * np.pi * 4.0
    f0 = 2000.0
    r = eom.integrate_eom(
        t, m, f0 * np.sin(omega * t), k, zeta, y0_m=1e-4, v0_m_s=-5e-3, scheme=scheme
    )
    y, v, a = exact_sdof(t, m, k, zeta, 1e-4, -5e-3, f0, omega)
    assert _rel_max_err(r.displacement_m, y) < 2e-3
    assert _rel_max_err(r.velocity_m_s, v) < 2e-3
    assert _rel_max_err(r.acceleration_m_s2, a) < 3e-3
    # momentum form is identical when the mass is constant
    r2 = eom.integrate_eom(
        t, m, f0 * np.sin(omega * t), k, zeta, y0_m=1e-4, v0_m_s=-5e-3, form="momentum",
        scheme=scheme,
    )  # fmt: skip
    np.testing.assert_allclose(r2.displacement_m, r.displacement_m, rtol=0, atol=1e-15)


def test_free_decay_rate_matches_damping_ratio():
    """Logarithmic decrement of the free response equals 2 pi zeta / sqrt(1 - zeta^2)."""
    m, k, zeta = 175.0, K_MODEL, 0.05
    fs = 20000.0
    t = np.arange(0.0, 0.5, 1 / fs)
    r = eom.integrate_eom(t, m, 0.0, k, zeta, y0_m=1e-3)
    y = r.displacement_m
    peaks = np.flatnonzero((y[1:-1] > y[:-2]) & (y[1:-1] >= y[2:])) + 1
    dec = np.log(y[peaks[0]] / y[peaks[5]]) / 5
    assert dec == pytest.approx(2 * np.pi * zeta / np.sqrt(1 - zeta**2), rel=2e-3)


@pytest.mark.parametrize("form", ["thesis", "momentum"])
@pytest.mark.parametrize("scheme", ["newmark", "generalized-alpha"])
def test_linear_mass_bessel_second_order(form, scheme):
    """Error ratio ~4 per halving of dt against the Bessel solution (both forms, both schemes)."""
    m0, mu, k = M_FULL, 400.0, K_MODEL  # 2675 kg -> 675 kg in 5 s, f_n 6.6 -> 13 Hz
    y0, v0 = 1e-3, 0.05
    errs_y, errs_v = [], []
    for fs in (1000.0, 2000.0, 4000.0, 8000.0):
        t = np.arange(0.0, 5.0 + 0.5 / fs, 1.0 / fs)
        m = m0 - mu * t
        r = eom.integrate_eom(
            t, m, 0.0, k, 0.0, y0_m=y0, v0_m_s=v0, form=form, scheme=scheme,
            mass_rate_kg_s=np.full(t.size, -mu),
        )  # fmt: skip
        y, v = exact_linear_mass(t, m0, mu, k, y0, v0, form)
        errs_y.append(_rel_max_err(r.displacement_m, y))
        errs_v.append(_rel_max_err(r.velocity_m_s, v))
    ratios_y = np.array(errs_y[:-1]) / np.array(errs_y[1:])
    ratios_v = np.array(errs_v[:-1]) / np.array(errs_v[1:])
    assert np.all((ratios_y > 3.6) & (ratios_y < 4.4)), (errs_y, ratios_y)
    assert np.all((ratios_v > 3.6) & (ratios_v < 4.4)), (errs_v, ratios_v)
    assert errs_y[-1] < 2e-3


def test_momentum_form_grows_while_mass_falls():
    """d/dt(M y') + k y = 0 with falling M: amplitude grows relative to the thesis form,
    as the closed forms say (J0 envelope ~ s^-1/4 vs sqrt(s) J1 envelope ~ s^+1/4)."""
    m0, mu, k = M_FULL, 100.0, K_MODEL
    t = np.arange(0.0, 24.0, 1 / 4800)
    m = m0 - mu * t
    rt = eom.integrate_eom(t, m, 0.0, k, 0.0, y0_m=1e-3, form="thesis")
    rm = eom.integrate_eom(t, m, 0.0, k, 0.0, y0_m=1e-3, form="momentum")
    late = (t > 22.0) & (t < 22.2)  # a few periods (f_n ~ 15 Hz) around s = M(22.1 s)
    amp_t = np.max(np.abs(rt.displacement_m[late]))
    amp_m = np.max(np.abs(rm.displacement_m[late]))
    s_ratio = (m0 - mu * 22.1) / m0
    assert amp_t / 1e-3 == pytest.approx(s_ratio**0.25, rel=0.03)
    assert amp_m / 1e-3 == pytest.approx(s_ratio**-0.25, rel=0.03)


def test_generalized_alpha_mass_at_alpha_m_loses_order():
    """Sampling M at t_(n+1-alpha_m) instead of t_(n+1-alpha_f) drops to first order.

    A soft support (f_n 0.7 -> 1.3 Hz) with the mass falling 4x in 5 s makes the O(dt) term of the
    wrong evaluation point dominate the O(dt^2) phase error, so the orders are clean.
    """
    m0, mu, k = M_FULL, 400.0, 4.55e4
    errs_good, errs_bad = [], []
    p = eom.scheme_parameters("generalized-alpha", 0.5)
    for fs in (500.0, 1000.0, 2000.0):
        t = np.arange(0.0, 5.0 + 0.5 / fs, 1.0 / fs)
        m = m0 - mu * t
        y, _ = exact_linear_mass(t, m0, mu, k, 1e-3, 0.0, "thesis")
        kw = dict(y0_m=1e-3, scheme="generalized-alpha", rho_inf=0.5)
        good = eom.integrate_eom(t, m, 0.0, k, 0.0, **kw)
        bad = eom.integrate_eom(t, m, 0.0, k, 0.0, _mass_weight=p.alpha_m, **kw)
        errs_good.append(_rel_max_err(good.displacement_m, y))
        errs_bad.append(_rel_max_err(bad.displacement_m, y))
    r_good = np.array(errs_good[:-1]) / np.array(errs_good[1:])
    r_bad = np.array(errs_bad[:-1]) / np.array(errs_bad[1:])
    assert np.all((r_good > 3.6) & (r_good < 4.4)), r_good
    assert np.all((r_bad > 1.6) & (r_bad < 2.4)), r_bad
    assert errs_bad[-1] > 10 * errs_good[-1]


@pytest.mark.parametrize("form", ["thesis", "momentum"])
@pytest.mark.parametrize("scheme", ["newmark", "generalized-alpha"])
def test_streaming_equals_batch(form, scheme):
    rng = np.random.default_rng(1)
    fs = 2400.0
    t = np.arange(0.0, 4.0, 1 / fs)
    m = 2675.0 - 300.0 * t + 20.0 * np.sin(3 * t)
    mdot = -300.0 + 60.0 * np.cos(3 * t)
    f = rng.normal(0, 300.0, t.size)
    k = K_MODEL * (1 - 0.3 * (t > 2))
    batch = eom.integrate_eom(
        t, m, f, k, 0.02, y0_m=1e-4, form=form, scheme=scheme, mass_rate_kg_s=mdot
    )
    s = eom.StreamingEom(y0_m=1e-4, form=form, scheme=scheme)
    ys = []
    edges = [0, 1, 500, 501, 3000, 7000, t.size]
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        y, v, acc = s.update(t[a:b], m[a:b], f[a:b], k[a:b], 0.02, mass_rate_kg_s=mdot[a:b])
        ys.append(y)
    np.testing.assert_allclose(np.concatenate(ys), batch.displacement_m, rtol=1e-9, atol=1e-15)


def test_variable_step_matches_uniform():
    """Non-uniform nodes: still converges to the exact solution at second order."""
    m, k = 500.0, K_MODEL
    rng = np.random.default_rng(3)
    errs = []
    for n in (4000, 8000, 16000):
        dt = rng.uniform(0.5, 1.5, n)
        t = np.concatenate(([0.0], np.cumsum(dt)))
        t *= 1.0 / t[-1]
        r = eom.integrate_eom(t, m, 0.0, k, 0.02, y0_m=1e-3)
        y, _, _ = exact_sdof(t, m, k, 0.02, 1e-3, 0.0)
        errs.append(_rel_max_err(r.displacement_m, y))
    assert errs[0] / errs[1] > 3.3 and errs[1] / errs[2] > 3.3


def test_what_if_stationary_mass_reduces_response_of_sdof():
    """Thesis 6.7: with a broadband force, 10x stationary mass lowers the acceleration; the
    baseline row comes first and its ratios are 1."""
    rng = np.random.default_rng(0)
    fs = 2400.0
    t = np.arange(0.0, 20.0, 1 / fs)
    ore = np.clip(2500.0 - 100.0 * t, 0, None)
    f = rng.normal(0.0, 500.0, t.size)
    res = eom.what_if(t, ore, f, 175.0, K_MODEL, 0.02, [
        eom.WhatIfVariant("mass x10", scale_mass=10.0),
        eom.WhatIfVariant("stiffness x10", scale_stiffness=10.0),
        eom.WhatIfVariant("damping x5", scale_damping=5.0),
    ])  # fmt: skip
    assert [r.label for r in res][0] == "baseline"
    assert res[0].peak_ratio == 1.0 and res[0].rms_ratio == 1.0
    assert res[1].stationary_mass_kg == 1750.0
    assert res[1].rms_ratio < 0.9
    # white-noise force: RMS acceleration of an SDOF ~ sqrt(pi f_n S / (4 zeta)) / M ... more
    # damping must lower it
    assert res[3].rms_ratio < 1.0


@pytest.mark.parametrize(
    "kwargs, msg",
    [
        (dict(time_s=[0, 1, 1, 2]), "sample 2"),
        (dict(mass_kg=[1, 1, -1, 1]), "sample 2"),
        (dict(force_n=[0, np.nan, 0, 0]), "sample 1"),
        (dict(stiffness_n_m=-1.0), "stiffness"),
    ],
)
def test_bad_input_names_sample(kwargs, msg):
    args = dict(time_s=[0, 1, 2, 3], mass_kg=1.0, force_n=0.0, stiffness_n_m=1.0, damping_ratio=0.0)
    args.update(kwargs)
    with pytest.raises(eom.EomInputError, match=msg):
        eom.integrate_eom(**args)
