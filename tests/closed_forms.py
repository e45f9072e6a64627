"""Closed-form references for the equation-of-motion tests (derivations in docs/estimator.md).

Independent of agent/monitor/eom.py: they use only numpy and scipy.special (and, for
``ring_up_time_s``, the simulator's own discharge truth for the mass at a given time).
"""

from __future__ import annotations

import numpy as np
from scipy import special

from drivers.scenarios import Scenario


def exact_sdof(t, m, k, zeta, y0, v0, f0=0.0, omega=0.0):
    """Exact response of m y'' + c y' + k y = f0 sin(omega t), c = 2 zeta sqrt(k m)."""
    c = 2.0 * zeta * np.sqrt(k * m)
    wn = np.sqrt(k / m)
    wd = wn * np.sqrt(1.0 - zeta**2)
    den = (k - m * omega**2) ** 2 + (c * omega) ** 2
    pa = f0 * (k - m * omega**2) / den
    pb = -f0 * c * omega / den
    c1 = y0 - pb
    c2 = (v0 - pa * omega + zeta * wn * c1) / wd
    e = np.exp(-zeta * wn * t)
    cos, sin = np.cos(wd * t), np.sin(wd * t)
    yh = e * (c1 * cos + c2 * sin)
    vh = e * ((-zeta * wn * c1 + wd * c2) * cos + (-zeta * wn * c2 - wd * c1) * sin)
    y = yh + pa * np.sin(omega * t) + pb * np.cos(omega * t)
    v = vh + pa * omega * np.cos(omega * t) - pb * omega * np.sin(omega * t)
    a = (f0 * np.sin(omega * t) - c * v - k * y) / m
    return y, v, a


def exact_linear_mass(t, m0, mu, k, y0, v0, form):
    """Undamped free vibration with M(t) = m0 - mu t (mu > 0 while discharging).

    With s = M(t), d/dt = -mu d/ds and lam = k / mu^2:
      thesis    s y_ss + lam y = 0     -> y = sqrt(s) [A J1(x) + B Y1(x)]
                                          y_s = sqrt(lam) [A J0(x) + B Y0(x)]
      momentum  (s y_s)_s + lam y = 0  -> y = A J0(x) + B Y0(x)
                                          y_s = -sqrt(lam / s) [A J1(x) + B Y1(x)]
    with x = 2 sqrt(lam s).  Velocity y' = -mu y_s.
    """
    lam = k / mu**2

    def basis(s):
        x = 2.0 * np.sqrt(lam * s)
        if form == "thesis":
            ya, yb = np.sqrt(s) * special.j1(x), np.sqrt(s) * special.y1(x)
            dya, dyb = np.sqrt(lam) * special.j0(x), np.sqrt(lam) * special.y0(x)
        else:
            ya, yb = special.j0(x), special.y0(x)
            dya, dyb = -np.sqrt(lam / s) * special.j1(x), -np.sqrt(lam / s) * special.y1(x)
        return ya, yb, dya, dyb

    ya0, yb0, dya0, dyb0 = basis(m0)
    # y(0) = y0, y'(0) = -mu y_s(0) = v0
    mat = np.array([[ya0, yb0], [dya0, dyb0]])
    a_coef, b_coef = np.linalg.solve(mat, [y0, -v0 / mu])
    s = m0 - mu * t
    ya, yb, dya, dyb = basis(s)
    y = a_coef * ya + b_coef * yb
    v = -mu * (a_coef * dya + b_coef * dyb)
    return y, v


def ring_up_time_s(scenario: Scenario, seed: int, t_s: float, mode: str = "x") -> float:
    """1 / (zeta omega) of a global mode (``"x"`` the lateral sway, ``"z"`` vertical, ``"rz"``
    torsion) at ``t_s`` of ``scenario``'s discharge (s).

    A lightly damped mode driven at its own frequency grows as 1 - exp(-zeta omega t) (Chopra
    3.2; thesis 6.2 with the forcing at resonance): this is the time it takes to reach 63 % of its
    final amplitude. A lock-in that an elastic frame survives is seen within it, not within a
    fixed second. The mass is the bin's at ``t_s`` (the simulator's own discharge truth)."""
    from drivers.discharge import simulate_discharge

    rate_hz = 100.0
    r = simulate_discharge(scenario, seed=seed, duration_s=t_s + 0.1, rate_hz=rate_hz)
    st = scenario.structure
    m_kg = st.stationary_mass_kg + r["ore_mass"][int(round(t_s * rate_hz))]
    omega = np.sqrt(st.lateral_ratio_x * st.k_vertical_n_m / m_kg)
    if mode == "z":
        return float(1.0 / (st.zeta * np.sqrt(st.k_vertical_n_m / m_kg)))
    if mode == "rz":
        omega *= st.torsion_freq_ratio  # drivers.scenarios.Structure: f_rz = ratio x f_x
    zeta = st.zeta if st.lateral_zeta is None else st.lateral_zeta
    return float(1.0 / (zeta * omega))
