"""Equation of silo quaking with a mass that changes at every step.

The vertical global mode of a discharging bin is a single-degree-of-freedom oscillator whose mass,
damping and stiffness all change in time (thesis 6.2, Eq 6-3 to 6-7)::

    thesis form    M(t) y'' + c(t) y' + k(t) y = F(t)
    momentum form  d/dt(M(t) y') + c(t) y' + k(t) y = F(t)
                   = M y'' + (c + M') y' + k y

    M(t) = stationary mass + ore mass remaining,   c(t) = 2 zeta(t) sqrt(k(t) M(t))

Which form applies follows from Meshchersky's equation for a body that sheds mass,
``M v' = F + M' (u - v)`` with ``u`` the absolute velocity of the mass as it leaves: ore that leaves
with the bin's own velocity (``u = v``) gives the thesis form, ore that leaves at rest (``u = 0``)
gives the momentum form, whose ``M' y'`` term is a negative damping while ``M`` falls. The thesis
form is the default; see docs/estimator.md for the reasoning.

The thesis (3.5.3) notes that textbook Newmark assumes constant matrices; the schemes here take
``M``, ``c``, ``k`` and ``F`` afresh at every step:

* ``"newmark"``: Newmark average acceleration (beta = 1/4, gamma = 1/2; Chopra, *Dynamics of
  Structures*, 4th ed., 5.4), equilibrium enforced at ``t_(n+1)`` with the coefficients of
  ``t_(n+1)``. This is the trapezoidal rule on ``(y, y')``, hence A-stable and second-order accurate
  for time-varying coefficients.
* ``"generalized-alpha"``: Chung & Hulbert (1993, J. Appl. Mech. 60, 371-375) with spectral radius
  ``rho_inf`` at infinite step. Equilibrium ``M a_(n+1-am) + C v_(n+1-af) + K y_(n+1-af) = F`` is
  enforced with ``M``, ``C``, ``K`` and ``F`` all taken at ``t_(n+1-af)``: the weighted algorithmic
  acceleration approximates ``y''(t_(n+1-af))`` to second order (Erlicher, Bonaventura & Bursi
  2002, Comput. Mech. 28, 83-104), so sampling ``M`` at ``t_(n+1-am)`` instead loses an order.

All cores are arrays in, arrays out; they know nothing of transport or logging.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from drivers.errors import SiloquakeError

FORMS = ("thesis", "momentum")
SCHEMES = ("newmark", "generalized-alpha")


class EomInputError(SiloquakeError, ValueError):
    """Invalid input to the equation-of-motion integrator (message names the sample)."""


# --------------------------------------------------------------------------------------------
# Numba kernel
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _eom_kernel(
    t: np.ndarray,
    m: np.ndarray,
    c: np.ndarray,
    k: np.ndarray,
    f: np.ndarray,
    y0: float,
    v0: float,
    a0: float,
    alpha_m: float,
    alpha_f: float,
    beta: float,
    gamma: float,
    mass_weight: float,
    y: np.ndarray,
    v: np.ndarray,
    a_eq: np.ndarray,
) -> float:
    """Step ``M a + C v + K y = F`` from node 0 to node N-1.

    ``m, c, k, f`` are node values (N,); between nodes they are interpolated linearly. The
    equilibrium of step n -> n+1 uses ``X(t_(n+1-alpha_f)) = (1-alpha_f) X_(n+1) + alpha_f X_n``
    for C, K, F and ``(1-w) M_(n+1) + w M_n`` with ``w = mass_weight`` for M (``w = alpha_f`` is
    correct; any other value exists only so that a test can show the loss of order).
    ``y, v, a_eq`` (N,) receive displacement, velocity and the acceleration that satisfies the
    equation of motion at each node. Returns the last algorithmic acceleration (stream state).
    """
    n_nodes = t.shape[0]
    y[0] = y0
    v[0] = v0
    a_eq[0] = (f[0] - c[0] * v0 - k[0] * y0) / m[0]
    yn = y0
    vn = v0
    an = a0
    for n in range(n_nodes - 1):
        dt = t[n + 1] - t[n]
        mm = (1.0 - mass_weight) * m[n + 1] + mass_weight * m[n]
        cc = (1.0 - alpha_f) * c[n + 1] + alpha_f * c[n]
        kk = (1.0 - alpha_f) * k[n + 1] + alpha_f * k[n]
        ff = (1.0 - alpha_f) * f[n + 1] + alpha_f * f[n]
        y_pred = yn + dt * vn + dt * dt * (0.5 - beta) * an
        v_pred = vn + dt * (1.0 - gamma) * an
        lhs = (1.0 - alpha_m) * mm + (1.0 - alpha_f) * gamma * dt * cc
        lhs += (1.0 - alpha_f) * beta * dt * dt * kk
        rhs = ff - alpha_m * mm * an
        rhs -= cc * ((1.0 - alpha_f) * v_pred + alpha_f * vn)
        rhs -= kk * ((1.0 - alpha_f) * y_pred + alpha_f * yn)
        a1 = rhs / lhs
        yn = y_pred + beta * dt * dt * a1
        vn = v_pred + gamma * dt * a1
        an = a1
        y[n + 1] = yn
        v[n + 1] = vn
        a_eq[n + 1] = (f[n + 1] - c[n + 1] * vn - k[n + 1] * yn) / m[n + 1]
    return an


# --------------------------------------------------------------------------------------------
# Parameters and validation
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SchemeParameters:
    """Integration constants, Chung & Hulbert (1993) convention (Newmark: alpha_m = alpha_f = 0)."""

    alpha_m: float
    alpha_f: float
    beta: float
    gamma: float


def scheme_parameters(scheme: str = "newmark", rho_inf: float = 0.8) -> SchemeParameters:
    """Constants of the chosen scheme.

    ``"newmark"``: average acceleration, beta = 1/4, gamma = 1/2 (Chopra 5.4; not thesis Eq 3-149
    to 3-154, which are misprinted). ``"generalized-alpha"``: alpha_m = (2 rho - 1)/(rho + 1),
    alpha_f = rho/(rho + 1), gamma = 1/2 - alpha_m + alpha_f, beta = (1 - alpha_m + alpha_f)^2 / 4
    (Chung & Hulbert 1993, Eq 25-26), second order and unconditionally stable for 0 <= rho <= 1.
    """
    if scheme == "newmark":
        return SchemeParameters(0.0, 0.0, 0.25, 0.5)
    if scheme == "generalized-alpha":
        if not (0.0 <= rho_inf <= 1.0):
            raise EomInputError(f"rho_inf must lie in [0, 1], got {rho_inf}")
        am = (2.0 * rho_inf - 1.0) / (rho_inf + 1.0)
        af = rho_inf / (rho_inf + 1.0)
        gamma = 0.5 - am + af
        return SchemeParameters(am, af, 0.25 * (1.0 - am + af) ** 2, gamma)
    raise EomInputError(f"unknown scheme {scheme!r}; choose one of {SCHEMES}")


def _as_node_array(name: str, value: float | np.ndarray, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise EomInputError(f"{name} must be a scalar or have shape ({n},), got {arr.shape}")
    if not np.isfinite(arr).all():
        bad = np.flatnonzero(~np.isfinite(arr))
        raise EomInputError(f"{name} is not finite at sample {bad[0]} (value {arr[bad[0]]})")
    return np.ascontiguousarray(arr)


def _first_bad(mask: np.ndarray) -> int | None:
    if not mask.any():  # the usual case, checked without building the index array
        return None
    return int(np.flatnonzero(mask)[0])


def damping_coefficient(
    damping_ratio: float | np.ndarray,
    stiffness_n_m: float | np.ndarray,
    mass_kg: float | np.ndarray,
) -> np.ndarray:
    """Viscous damping ``c = 2 zeta sqrt(k M)`` in N s/m (thesis Eq 6-5)."""
    return 2.0 * np.asarray(damping_ratio) * np.sqrt(np.asarray(stiffness_n_m) * mass_kg)


def natural_frequency_hz(
    stiffness_n_m: float | np.ndarray, mass_kg: float | np.ndarray
) -> np.ndarray:
    """Undamped natural frequency ``f_n = sqrt(k / M) / (2 pi)`` in Hz."""
    return np.sqrt(np.asarray(stiffness_n_m) / np.asarray(mass_kg)) / (2.0 * np.pi)


@dataclass(frozen=True)
class Response:
    """Response of the time-varying SDOF at the input nodes (all arrays shape (N,))."""

    time_s: np.ndarray
    displacement_m: np.ndarray
    velocity_m_s: np.ndarray
    acceleration_m_s2: np.ndarray
    mass_kg: np.ndarray
    damping_n_s_m: np.ndarray
    stiffness_n_m: np.ndarray

    @property
    def natural_frequency_hz(self) -> np.ndarray:
        return natural_frequency_hz(self.stiffness_n_m, self.mass_kg)


def _validate_common(
    time_s: np.ndarray | Sequence[float],
    mass_kg: float | np.ndarray,
    force_n: float | np.ndarray,
    stiffness_n_m: float | np.ndarray,
    damping_ratio: float | np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    t = np.ascontiguousarray(np.asarray(time_s, dtype=np.float64))
    if t.ndim != 1 or t.size < 1:
        raise EomInputError("time_s must be a non-empty 1-D array")
    n = t.size
    t = _as_node_array("time_s", t, n)
    bad = _first_bad(np.diff(t) <= 0.0)
    if bad is not None:
        raise EomInputError(
            f"time_s must increase strictly: sample {bad + 1} ({t[bad + 1]} s) "
            f"does not follow sample {bad} ({t[bad]} s)"
        )
    m = _as_node_array("mass_kg", mass_kg, n)
    bad = _first_bad(m <= 0.0)
    if bad is not None:
        raise EomInputError(f"mass_kg must be positive: sample {bad} is {m[bad]} kg")
    f = _as_node_array("force_n", force_n, n)
    k = _as_node_array("stiffness_n_m", stiffness_n_m, n)
    bad = _first_bad(k < 0.0)
    if bad is not None:
        raise EomInputError(f"stiffness_n_m must be >= 0: sample {bad} is {k[bad]} N/m")
    z = _as_node_array("damping_ratio", damping_ratio, n)
    bad = _first_bad(z < 0.0)
    if bad is not None:
        raise EomInputError(f"damping_ratio must be >= 0: sample {bad} is {z[bad]}")
    return t, m, f, k, z


def mass_rate(time_s: np.ndarray, mass_kg: np.ndarray) -> np.ndarray:
    """dM/dt in kg/s at the nodes by second-order finite differences (non-uniform steps allowed)."""
    if time_s.size < 2:
        return np.zeros_like(mass_kg)
    if time_s.size == 2:
        d = (mass_kg[1] - mass_kg[0]) / (time_s[1] - time_s[0])
        return np.array([d, d])
    return np.gradient(mass_kg, time_s, edge_order=2)


def effective_damping(
    form: str,
    damping_n_s_m: np.ndarray,
    mass_rate_kg_s: np.ndarray | None,
) -> np.ndarray:
    """Velocity coefficient of the chosen form: ``c`` (thesis) or ``c + M'`` (momentum)."""
    if form == "thesis":
        return damping_n_s_m
    if form == "momentum":
        if mass_rate_kg_s is None:
            raise EomInputError("the momentum form needs the mass rate dM/dt")
        return damping_n_s_m + mass_rate_kg_s
    raise EomInputError(f"unknown form {form!r}; choose one of {FORMS}")


def integrate_eom(
    time_s: np.ndarray | Sequence[float],
    mass_kg: float | np.ndarray,
    force_n: float | np.ndarray,
    stiffness_n_m: float | np.ndarray,
    damping_ratio: float | np.ndarray,
    *,
    y0_m: float = 0.0,
    v0_m_s: float = 0.0,
    form: str = "thesis",
    scheme: str = "newmark",
    rho_inf: float = 0.8,
    mass_rate_kg_s: np.ndarray | None = None,
    _mass_weight: float | None = None,
) -> Response:
    """Solve the time-varying-mass SDOF at the given nodes (thesis Eq 6-7, or its momentum form).

    Parameters
    ----------
    time_s : (N,) strictly increasing sample times in s (steps may vary).
    mass_kg : total vibrating mass M(t) in kg (stationary + ore), scalar or (N,), > 0.
    force_n : excitation F(t) in N (the internal dynamic force, weight excluded), scalar or (N,).
    stiffness_n_m : k(t) in N/m, scalar or (N,).
    damping_ratio : zeta(t) (fraction of critical, 0.02 = 2 %), scalar or (N,);
        ``c = 2 zeta sqrt(k M)`` is recomputed at every node.
    y0_m, v0_m_s : initial displacement (m) and velocity (m/s) at ``time_s[0]``.
    form : ``"thesis"`` (default) or ``"momentum"`` (adds ``M' y'``; see module docstring).
    scheme : ``"newmark"`` (average acceleration, default) or ``"generalized-alpha"``.
    rho_inf : spectral radius at infinite step for generalized-alpha (1 = no dissipation).
    mass_rate_kg_s : optional dM/dt (N,) for the momentum form; by default second-order finite
        differences of ``mass_kg``.

    Between nodes every input is taken as linear in time. The returned acceleration is the one
    that satisfies the equation of motion at each node (for generalized-alpha the algorithmic
    acceleration belongs to a shifted time and is not reported).
    """
    t, m, f, k, z = _validate_common(time_s, mass_kg, force_n, stiffness_n_m, damping_ratio)
    if not (np.isfinite(y0_m) and np.isfinite(v0_m_s)):
        raise EomInputError("initial displacement and velocity must be finite")
    p = scheme_parameters(scheme, rho_inf)
    c = damping_coefficient(z, k, m)
    mdot = None
    if form == "momentum":
        if mass_rate_kg_s is None:
            mdot = mass_rate(t, m)
        else:
            mdot = _as_node_array("mass_rate_kg_s", mass_rate_kg_s, t.size)
    c_eff = np.ascontiguousarray(effective_damping(form, c, mdot))
    a0 = (f[0] - c_eff[0] * v0_m_s - k[0] * y0_m) / m[0]
    y = np.empty_like(t)
    v = np.empty_like(t)
    a = np.empty_like(t)
    w = p.alpha_f if _mass_weight is None else float(_mass_weight)
    _eom_kernel(
        t, m, c_eff, k, f, float(y0_m), float(v0_m_s), a0,
        p.alpha_m, p.alpha_f, p.beta, p.gamma, w, y, v, a,
    )  # fmt: skip
    return Response(t, y, v, a, m, c, k)


def integrate_silo(
    time_s: np.ndarray | Sequence[float],
    ore_mass_kg: float | np.ndarray,
    force_n: float | np.ndarray,
    stationary_mass_kg: float,
    stiffness_n_m: float | np.ndarray,
    damping_ratio: float | np.ndarray,
    **kwargs: object,
) -> Response:
    """Thesis workflow (6.3-6.7): ``M(t) = stationary mass + ore remaining``, then
    :func:`integrate_eom`. ``ore_mass_kg`` must be >= 0 (kg); other arguments as there."""
    ore = np.asarray(ore_mass_kg, dtype=np.float64)
    bad = _first_bad(np.atleast_1d(ore < 0.0))
    if bad is not None:
        raise EomInputError(f"ore_mass_kg must be >= 0: sample {bad} is {np.atleast_1d(ore)[bad]}")
    if not (np.isfinite(stationary_mass_kg) and stationary_mass_kg > 0.0):
        raise EomInputError(f"stationary mass must be positive, got {stationary_mass_kg} kg")
    return integrate_eom(
        time_s, stationary_mass_kg + ore, force_n, stiffness_n_m, damping_ratio, **kwargs
    )


# --------------------------------------------------------------------------------------------
# Streaming
# --------------------------------------------------------------------------------------------


class StreamingEom:
    """Block-by-block integration with the state carried between blocks.

    Blocks may have any length; the concatenation of the outputs equals :func:`integrate_eom`
    on the concatenated inputs (to rounding) when the same ``mass_rate_kg_s`` is supplied. For the
    momentum form, pass the live flow estimate as ``mass_rate_kg_s`` (finite differences of a
    noisy mass would amplify the noise); without it a one-sided difference within the block is used.
    """

    def __init__(
        self,
        *,
        y0_m: float = 0.0,
        v0_m_s: float = 0.0,
        form: str = "thesis",
        scheme: str = "newmark",
        rho_inf: float = 0.8,
    ) -> None:
        if form not in FORMS:
            raise EomInputError(f"unknown form {form!r}; choose one of {FORMS}")
        self.form = form
        self.params = scheme_parameters(scheme, rho_inf)
        self._y = float(y0_m)
        self._v = float(v0_m_s)
        self._a: float | None = None
        self._last: tuple[float, float, float, float, float] | None = None  # t, M, Ceff, K, F

    @property
    def state(self) -> tuple[float, float]:
        """Current (displacement m, velocity m/s)."""
        return self._y, self._v

    def update(
        self,
        time_s: np.ndarray,
        mass_kg: float | np.ndarray,
        force_n: float | np.ndarray,
        stiffness_n_m: float | np.ndarray,
        damping_ratio: float | np.ndarray,
        mass_rate_kg_s: float | np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance through one block; returns (y m, y' m/s, y'' m/s^2) at the block's nodes."""
        t, m, f, k, z = _validate_common(time_s, mass_kg, force_n, stiffness_n_m, damping_ratio)
        c = damping_coefficient(z, k, m)
        mdot = None
        if self.form == "momentum":
            if mass_rate_kg_s is None:
                tt = t if self._last is None else np.concatenate(([self._last[0]], t))
                mm = m if self._last is None else np.concatenate(([self._last[1]], m))
                mdot = np.gradient(mm, tt) if tt.size > 1 else np.zeros(1)
                mdot = mdot[-t.size :]
            else:
                mdot = _as_node_array("mass_rate_kg_s", mass_rate_kg_s, t.size)
        c_eff = effective_damping(self.form, c, mdot)
        if self._last is not None:
            if t[0] <= self._last[0]:
                raise EomInputError(
                    f"block starts at {t[0]} s, not after the previous block's end "
                    f"{self._last[0]} s"
                )
            t = np.concatenate(([self._last[0]], t))
            m = np.concatenate(([self._last[1]], m))
            c_eff = np.concatenate(([self._last[2]], c_eff))
            k = np.concatenate(([self._last[3]], k))
            f = np.concatenate(([self._last[4]], f))
        c_eff = np.ascontiguousarray(c_eff)
        if self._a is None:
            self._a = (f[0] - c_eff[0] * self._v - k[0] * self._y) / m[0]
        y = np.empty_like(t)
        v = np.empty_like(t)
        a = np.empty_like(t)
        p = self.params
        self._a = _eom_kernel(
            t, m, c_eff, k, f, self._y, self._v, self._a,
            p.alpha_m, p.alpha_f, p.beta, p.gamma, p.alpha_f, y, v, a,
        )  # fmt: skip
        self._y = float(y[-1])
        self._v = float(v[-1])
        self._last = (float(t[-1]), float(m[-1]), float(c_eff[-1]), float(k[-1]), float(f[-1]))
        if t.size > np.asarray(time_s).size:
            return y[1:], v[1:], a[1:]
        return y, v, a


# --------------------------------------------------------------------------------------------
# What-if study (thesis 6.7)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WhatIfVariant:
    """Multipliers applied to the stationary mass, damping ratio and stiffness of a baseline."""

    label: str
    scale_mass: float = 1.0
    scale_damping: float = 1.0
    scale_stiffness: float = 1.0


@dataclass(frozen=True)
class WhatIfResult:
    """Peak and RMS acceleration (m/s^2) of one variant, and their ratios to the baseline."""

    label: str
    stationary_mass_kg: float
    damping_ratio: float
    stiffness_n_m: float
    peak_acceleration_m_s2: float
    rms_acceleration_m_s2: float
    peak_ratio: float
    rms_ratio: float
    peak_displacement_m: float


def what_if(
    time_s: np.ndarray,
    ore_mass_kg: np.ndarray,
    force_n: np.ndarray,
    stationary_mass_kg: float,
    stiffness_n_m: float,
    damping_ratio: float,
    variants: Sequence[WhatIfVariant],
    **kwargs: object,
) -> list[WhatIfResult]:
    """Thesis 6.7 / Table 6-6: rerun Eq 6-7 with the same masses and forces but a scaled
    stationary mass, damping ratio or stiffness; the baseline (all scales 1) comes first.

    Only the stationary mass is scaled, the ore mass is the measured one (as in Table 6-6, where
    175 kg becomes 1750 kg). ``kwargs`` go to :func:`integrate_eom` (form, scheme, y0_m, v0_m_s).
    """
    all_variants = [WhatIfVariant("baseline")] + list(variants)
    results: list[WhatIfResult] = []
    base_peak = base_rms = None
    for var in all_variants:
        for name, s in (
            ("scale_mass", var.scale_mass),
            ("scale_damping", var.scale_damping),
            ("scale_stiffness", var.scale_stiffness),
        ):
            if not (np.isfinite(s) and s > 0.0):
                raise EomInputError(f"variant {var.label!r}: {name} must be positive, got {s}")
        ms = stationary_mass_kg * var.scale_mass
        zr = damping_ratio * var.scale_damping
        ks = stiffness_n_m * var.scale_stiffness
        r = integrate_silo(time_s, ore_mass_kg, force_n, ms, ks, zr, **kwargs)
        acc = r.acceleration_m_s2
        peak = float(np.max(np.abs(acc)))
        rms = float(np.sqrt(np.mean(acc * acc)))
        if base_peak is None:
            base_peak, base_rms = peak, rms
        results.append(
            WhatIfResult(
                var.label, ms, zr, ks, peak, rms,
                peak / base_peak if base_peak > 0 else float("nan"),
                rms / base_rms if base_rms > 0 else float("nan"),
                float(np.max(np.abs(r.displacement_m))),
            )
        )  # fmt: skip
    return results
