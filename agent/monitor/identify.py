"""Online identification of the support's effective stiffness and damping.

With the load cells between bin and frame, the dynamic part of their sum is the frame reaction
``R = k y + c y'`` (the spring and dashpot of thesis Eq 6-2/6-7; agent/monitor/residual.py). ``R``
is measured, ``y`` and ``y'`` come from the accelerometers beside the load cells
(agent/monitor/motion.py, same band filter on both sides), so ``(k, c)`` follow from recursive least
squares with exponential forgetting (Ljung & Soderstrom 1983, *Theory and Practice of Recursive
Identification*, 2.6; Astrom & Wittenmark, *Adaptive Control*, 2nd ed., 2.2):

    e_n     = z_n - phi_n^T theta_(n-1)
    g_n     = P_(n-1) phi_n / (lambda + phi_n^T P_(n-1) phi_n)
    theta_n = theta_(n-1) + g_n e_n
    P_n     = (P_(n-1) - g_n phi_n^T P_(n-1)) / lambda

Conditioning: the unknowns are the ratios ``theta = (k / k_ref, c / c_ref)`` with regressors
``(k_ref y, c_ref y')``, and every equation is divided by its own force scale
``sqrt((k_ref y)^2 + (c_ref y')^2 + R^2 + floor^2)`` (``y`` and ``y'`` are in quadrature, so the
scale never vanishes with the motion), so the same settings work on a 2.5 t model bin and a
2000 t TLO and a transient ten times the usual amplitude does not outweigh seconds of data.
Prediction errors beyond ``huber`` running sigmas are clipped (Huber 1964): the sudden sag after
a connection failure violates ``R = k y + c y'`` in band for a moment. Forgetting is suspended
while ``trace(P)`` exceeds its cap, so a quiet period does not wind the covariance up.
``lambda = exp(-dt / memory_s)``.

The reported 1-sigma uncertainties are ``sqrt(diag(P) * s2)`` with ``s2`` the running variance of
the normalised prediction error: exact for white equation errors, optimistic for coloured ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from drivers.errors import SiloquakeError


class IdentifyConfigError(SiloquakeError, ValueError):
    """Invalid identification settings."""


@njit(cache=True)
def _rls_kernel(
    y: np.ndarray,
    v: np.ndarray,
    z: np.ndarray,
    k_ref: float,
    c_ref: float,
    lam: float,
    floor: float,
    p_cap: float,
    huber: float,
    min_exc2: float,
    lam_gate: float,
    theta: np.ndarray,
    p: np.ndarray,
    stat: np.ndarray,
    out_k: np.ndarray,
    out_c: np.ndarray,
    out_sk: np.ndarray,
    out_sc: np.ndarray,
    out_e: np.ndarray,
) -> None:
    """One block of normalised 2-parameter RLS. ``theta`` (2,), ``p`` (2, 2) and ``stat`` (3,)
    = (running mean square of the forces, running mean square of the normalised error, 0.25 s
    mean square of the forces for the dead zone) are updated in place. Outputs per sample:
    k (N/m), c (N s/m), their 1-sigma, and the a-priori prediction error in N."""
    one_m = 1.0 - lam
    floor2 = floor * floor
    for n in range(y.shape[0]):
        f1 = k_ref * y[n]
        f2 = c_ref * v[n]
        inst = f1 * f1 + f2 * f2 + z[n] * z[n]
        stat[0] = lam * stat[0] + one_m * inst
        stat[2] = lam_gate * stat[2] + (1.0 - lam_gate) * inst
        scale = np.sqrt(inst + floor2)
        p1 = f1 / scale
        p2 = f2 / scale
        zz = z[n] / scale
        e = zz - (p1 * theta[0] + p2 * theta[1])
        out_e[n] = e * scale
        if stat[2] < min_exc2:
            # dead zone: no vibration above the noise, keep theta and P (no forgetting)
            out_k[n] = theta[0] * k_ref
            out_c[n] = theta[1] * c_ref
            out_sk[n] = np.sqrt(max(p[0, 0], 0.0) * stat[1]) * k_ref
            out_sc[n] = np.sqrt(max(p[1, 1], 0.0) * stat[1]) * c_ref
            continue
        # Huber: equations far off the running error level count as at the limit
        lim = huber * np.sqrt(stat[1] + 1e-6)
        if e > lim:
            e = lim
        elif e < -lim:
            e = -lim
        pp1 = p[0, 0] * p1 + p[0, 1] * p2
        pp2 = p[1, 0] * p1 + p[1, 1] * p2
        den = lam + p1 * pp1 + p2 * pp2
        g1 = pp1 / den
        g2 = pp2 / den
        theta[0] += g1 * e
        theta[1] += g2 * e
        # P <- (P - g phi^T P) / lam ; phi^T P = (pp1, pp2) by symmetry
        div = lam if (p[0, 0] + p[1, 1]) < p_cap else 1.0
        a00 = (p[0, 0] - g1 * pp1) / div
        a01 = (p[0, 1] - g1 * pp2) / div
        a11 = (p[1, 1] - g2 * pp2) / div
        p[0, 0] = a00
        p[0, 1] = a01
        p[1, 0] = a01
        p[1, 1] = a11
        e_post = zz - (p1 * theta[0] + p2 * theta[1])
        stat[1] = lam * stat[1] + one_m * min(e_post * e_post, 4.0 * lim * lim)
        out_k[n] = theta[0] * k_ref
        out_c[n] = theta[1] * c_ref
        out_sk[n] = np.sqrt(max(p[0, 0], 0.0) * stat[1]) * k_ref
        out_sc[n] = np.sqrt(max(p[1, 1], 0.0) * stat[1]) * c_ref


@dataclass(frozen=True)
class Identification:
    """Per-sample identified parameters (arrays (n,))."""

    stiffness_n_m: np.ndarray
    damping_n_s_m: np.ndarray
    stiffness_sigma_n_m: np.ndarray
    damping_sigma_n_s_m: np.ndarray
    prediction_error_n: np.ndarray

    def damping_ratio(self, mass_kg: np.ndarray | float) -> np.ndarray:
        """zeta = c / (2 sqrt(k M)) with the given total mass (kg)."""
        k = np.maximum(self.stiffness_n_m, 1e-12)
        return self.damping_n_s_m / (2.0 * np.sqrt(k * np.asarray(mass_kg)))

    def natural_frequency_hz(self, mass_kg: np.ndarray | float) -> np.ndarray:
        """f_n = sqrt(k / M) / (2 pi) with the identified k (Hz)."""
        return np.sqrt(np.maximum(self.stiffness_n_m, 0.0) / np.asarray(mass_kg)) / (2 * np.pi)


class StiffnessIdentifier:
    """Streaming RLS for ``R = k y + c y'``.

    Parameters
    ----------
    rate_hz : sample rate of the inputs (S/s).
    stiffness_ref_n_m : nominal stiffness (N/m), the starting value and the scale of ``k``.
    damping_ref_n_s_m : nominal damping coefficient (N s/m), start and scale of ``c``; must be
        > 0 (use ``2 * 0.02 * sqrt(k M)`` if unknown).
    memory_s : forgetting time constant (s); the estimate follows a step change in about
        2-3 memories when the bin vibrates.
    noise_floor_n : force level (N) below which the data are treated as noise (load-cell noise of
        the band-filtered sum); it floors the normalisation.
    p0 : initial covariance of the normalised parameters (diagonal), 1 = "as uncertain as the
        nominal value itself".
    huber : prediction errors beyond this many running sigmas are clipped.
    min_excitation_n : dead zone: while the RMS of the regressor and reaction forces over the
        last 0.25 s (N) is below this, nothing is updated (a quiet bin would teach noise).
    """

    def __init__(
        self,
        rate_hz: float,
        stiffness_ref_n_m: float,
        damping_ref_n_s_m: float,
        memory_s: float = 2.0,
        noise_floor_n: float = 1.0,
        p0: float = 1.0,
        p_cap: float = 1e3,
        huber: float = 3.0,
        min_excitation_n: float = 0.0,
    ) -> None:
        for name, val in (
            ("rate_hz", rate_hz),
            ("stiffness_ref_n_m", stiffness_ref_n_m),
            ("damping_ref_n_s_m", damping_ref_n_s_m),
            ("memory_s", memory_s),
            ("p0", p0),
            ("p_cap", p_cap),
            ("huber", huber),
        ):
            if not (np.isfinite(val) and val > 0):
                raise IdentifyConfigError(f"{name} must be positive, got {val}")
        if not (np.isfinite(noise_floor_n) and noise_floor_n >= 0):
            raise IdentifyConfigError(f"noise_floor_n must be >= 0, got {noise_floor_n}")
        self.rate_hz = float(rate_hz)
        self.k_ref = float(stiffness_ref_n_m)
        self.c_ref = float(damping_ref_n_s_m)
        self.lam = float(np.exp(-1.0 / (self.rate_hz * memory_s)))
        self.floor = float(noise_floor_n)
        self.p_cap = float(p_cap)
        self.huber = float(huber)
        if not (np.isfinite(min_excitation_n) and min_excitation_n >= 0):
            raise IdentifyConfigError(f"min_excitation_n must be >= 0, got {min_excitation_n}")
        self.min_exc = float(min_excitation_n)
        self.theta = np.array([1.0, 1.0])
        self.p = np.eye(2) * float(p0)
        self.stat = np.zeros(3)
        self.lam_gate = float(np.exp(-1.0 / (self.rate_hz * 0.25)))

    @property
    def stiffness_n_m(self) -> float:
        return float(self.theta[0] * self.k_ref)

    @property
    def damping_n_s_m(self) -> float:
        return float(self.theta[1] * self.c_ref)

    def update(
        self, disp_m: np.ndarray, vel_m_s: np.ndarray, reaction_n: np.ndarray
    ) -> Identification:
        """Feed one block of band-filtered displacement (m), velocity (m/s) and dynamic reaction
        (N), all (n,) on the same time base; returns the per-sample estimates."""
        y = np.ascontiguousarray(disp_m, dtype=np.float64)
        v = np.ascontiguousarray(vel_m_s, dtype=np.float64)
        z = np.ascontiguousarray(reaction_n, dtype=np.float64)
        if not (y.shape == v.shape == z.shape and y.ndim == 1):
            raise IdentifyConfigError(
                f"disp, vel and reaction must be equal-length 1-D arrays, got "
                f"{y.shape}, {v.shape}, {z.shape}"
            )
        ok = np.isfinite(y) & np.isfinite(v) & np.isfinite(z)
        if not ok.all():  # skip bad samples: zero regressors and target leave theta unchanged
            y, v, z = np.where(ok, y, 0.0), np.where(ok, v, 0.0), np.where(ok, z, 0.0)
        n = y.size
        out = [np.empty(n) for _ in range(5)]
        _rls_kernel(
            y, v, z, self.k_ref, self.c_ref, self.lam, self.floor, self.p_cap, self.huber,
            self.min_exc**2, self.lam_gate, self.theta, self.p, self.stat, *out,
        )  # fmt: skip
        return Identification(*out)


def identify_stiffness(
    disp_m: np.ndarray,
    vel_m_s: np.ndarray,
    reaction_n: np.ndarray,
    rate_hz: float,
    stiffness_ref_n_m: float,
    damping_ref_n_s_m: float,
    **kwargs: float,
) -> Identification:
    """Batch form of :class:`StiffnessIdentifier` (one block)."""
    ident = StiffnessIdentifier(rate_hz, stiffness_ref_n_m, damping_ref_n_s_m, **kwargs)
    return ident.update(disp_m, vel_m_s, reaction_n)
