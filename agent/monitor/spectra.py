"""Spectra built on the Hilbert-Huang transform and the classical SDOF response spectrum.

* :func:`marginal_spectrum` - Hilbert marginal spectrum h(f) = integral over time of H(f, t)
  (thesis 3.6.2, Eq 3-183).
* :func:`fit_sqrs` - silo quake response spectrum phi(f) = k1 e^(k2 f) + k3 e^(k4 f) (thesis
  5.3, Eq 5-1) with the goodness-of-fit figures of Table 5-2 (SSE, R-square, DFE, adjusted
  R-square, RMSE).
* :func:`response_spectrum` - earthquake-style SDOF response spectrum of an accelerogram
  (spectral displacement, pseudo-velocity, pseudo-acceleration; the companion design tool the
  thesis asks for in 3.5.1 and 9.4), by the exact piecewise-linear recurrence of Nigam &
  Jennings (1969).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from agent.monitor import sqrs_fit as _sqrs_fit
from agent.monitor.hht.emd import HHTInputError, as_signal
from agent.monitor.hht.hilbert import (
    HilbertSpectrum,
    _as_imfs,
    _check_rate,
    bin_points,
    check_edges,
    instantaneous,
)
from agent.monitor.sqrs_fit import SQRSFit, sqrs_model

__all__ = [
    "MarginalSpectrum",
    "ResponseSpectrum",
    "SQRSFit",
    "fit_sqrs",
    "marginal_spectrum",
    "response_spectrum",
    "sqrs_model",
]


class SpectrumInputError(HHTInputError):
    """Invalid input to a spectrum function."""


# ---- marginal spectrum ---------------------------------------------------------------------


@dataclass(frozen=True)
class MarginalSpectrum:
    """Hilbert marginal spectrum on frequency bins.

    ``h[j]`` is the time integral (``normalize="integral"``, unit of the signal times s, Eq 3-183)
    or time average (``"mean"``, unit of the signal) of the instantaneous amplitude (or energy)
    of all IMFs whose instantaneous frequency lies in bin j. ``duration_s`` is the time span.
    """

    freq_edges_hz: np.ndarray
    h: np.ndarray
    duration_s: float
    normalize: str
    weight: str

    @property
    def freq_hz(self) -> np.ndarray:
        """Bin centres, Hz."""
        return 0.5 * (self.freq_edges_hz[1:] + self.freq_edges_hz[:-1])


def marginal_spectrum(
    imfs: np.ndarray | HilbertSpectrum,
    sample_rate_hz: float | None = None,
    *,
    freq_edges_hz: np.ndarray | None = None,
    method: str = "nht",
    weight: str = "amplitude",
    normalize: str = "integral",
    decimate: bool = False,
) -> MarginalSpectrum:
    """Hilbert marginal spectrum h(f) = integral_0^T H(f, t) dt (thesis Eq 3-183).

    Parameters
    ----------
    imfs : (m, n) array or HilbertSpectrum
        IMFs only (no residue row), e.g. ``emd(x)[:-1]``, in the signal unit (m/s^2); or an
        already computed :class:`~agent.monitor.hht.hilbert.HilbertSpectrum` (then
        ``sample_rate_hz``, ``freq_edges_hz``, ``method`` and ``weight`` are taken from it).
    sample_rate_hz : float
        Sampling rate, Hz (required with an array).
    freq_edges_hz : (nf + 1,) array, optional
        Frequency bin edges, Hz (default 256 bins from 0 to Nyquist).
    method : {"nht", "hilbert"}
        Instantaneous frequency method (see :func:`agent.monitor.hht.hilbert.instantaneous`).
    weight : {"amplitude", "energy"}
        Integrate a(t) or a(t)^2.
    normalize : {"integral", "mean"}
        ``integral``: Eq 3-183 as written (unit x s); ``mean``: divided by the duration T, so
        windows of different length compare directly (unit of the signal).
    decimate : bool
        ``nht``: transform slow carriers on a power-of-two subsampled grid (>= 16 samples per
        mean period) and interpolate their frequency back (see
        :func:`agent.monitor.hht.hilbert.instantaneous`): about 1.5x faster, but the interpolation
        smooths the instantaneous frequency, which moves 5-10 % of the amplitude between
        neighbouring bins of a 0.1 Hz grid (the total is kept). Default: full rate.

    Returns
    -------
    MarginalSpectrum
    """
    if normalize not in ("integral", "mean"):
        raise SpectrumInputError(f"normalize must be 'integral' or 'mean', got {normalize!r}")
    if isinstance(imfs, HilbertSpectrum):
        hs = imfs
        dt_bins = np.diff(hs.time_edges_s)
        h = hs.H @ dt_bins
        duration = float(hs.time_edges_s[-1] - hs.time_edges_s[0])
        edges = hs.freq_edges_hz
        weight = hs.weight
    else:
        if sample_rate_hz is None:
            raise SpectrumInputError("sample_rate_hz is required when passing IMFs")
        a = _as_imfs(imfs)
        fs = _check_rate(sample_rate_hz)
        if weight not in ("amplitude", "energy"):
            raise SpectrumInputError(f"weight must be 'amplitude' or 'energy', got {weight!r}")
        edges = check_edges(freq_edges_hz, fs)
        amp, freq = instantaneous(a, fs, method, decimate=decimate)
        w = amp if weight == "amplitude" else amp * amp
        h = bin_points(w, freq, edges, np.zeros(a.shape[1], np.int64), 1)[:, 0] / fs
        duration = a.shape[1] / fs
    if normalize == "mean":
        h = h / duration
    return MarginalSpectrum(np.asarray(edges), h, duration, normalize, weight)


# ---- silo quake response spectrum (Eq 5-1) --------------------------------------------------


def fit_sqrs(
    freq_hz: np.ndarray,
    amplitude: np.ndarray,
    *,
    rate_bound_per_hz: float | None = None,
    n_starts: int = 6,
    loss: str = "linear",
) -> SQRSFit:
    """:func:`agent.monitor.sqrs_fit.fit_sqrs` (thesis Eq 5-1, Table 5-2), raising
    :class:`SpectrumInputError` on bad input like the rest of this module."""
    try:
        return _sqrs_fit.fit_sqrs(freq_hz, amplitude, rate_bound_per_hz=rate_bound_per_hz,
                                  n_starts=n_starts, loss=loss)  # fmt: skip
    except _sqrs_fit.SQRSInputError as exc:
        raise SpectrumInputError(str(exc)) from None


# ---- SDOF response spectrum (Nigam & Jennings 1969) -----------------------------------------


@dataclass(frozen=True)
class ResponseSpectrum:
    """Peak responses of linear SDOF oscillators to a base acceleration, per period.

    sd : spectral displacement max|u| (m), u relative to the base
    psv : pseudo-velocity omega * sd (m/s)
    psa : pseudo-acceleration omega^2 * sd (m/s^2)
    sv : peak relative velocity max|u'| (m/s)
    sa : peak absolute acceleration max|u'' + a_g| (m/s^2)
    """

    periods_s: np.ndarray
    damping_ratio: float
    sd: np.ndarray
    psv: np.ndarray
    psa: np.ndarray
    sv: np.ndarray
    sa: np.ndarray


def _phi12(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """phi1(z) = (e^z - 1) / z and phi2(z) = (e^z - 1 - z) / z^2 of complex ``z``, elementwise,
    without the cancellation of the direct formulas at small |z| (Taylor series there)."""
    z = np.asarray(z, dtype=np.complex128)
    small = np.abs(z) < 1.0
    # |z| < 1: 22 terms of sum z^k / (k + 1)! and sum z^k / (k + 2)! reach double precision
    zs = np.where(small, z, 0.0)
    p1 = np.zeros_like(zs)
    p2 = np.zeros_like(zs)
    fact1, fact2 = float(math.factorial(23)), float(math.factorial(24))
    for k in range(22, -1, -1):
        p1 = p1 * zs + 1.0 / fact1
        p2 = p2 * zs + 1.0 / fact2
        fact1 /= k + 1
        fact2 /= k + 2
    zl = np.where(small, 1.0, z)
    em1 = np.expm1(zl)
    p1 = np.where(small, p1, em1 / zl)
    p2 = np.where(small, p2, (em1 - zl) / (zl * zl))
    return p1, p2


def _sdof_coefficients(omega: np.ndarray, zeta: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact step matrices of u'' + 2 zeta omega u' + omega^2 u = -a_g with a_g linear within
    each step: [u, v]_{i+1} = A [u, v]_i + B [a_i, a_{i+1}] (Nigam & Jennings 1969; Chopra,
    Dynamics of Structures, 5.2 "interpolation of excitation"), for every omega at once.

    In state form x' = F x + g a_g, g = (0, -1), the step is A = e^(F dt) and, for the input
    a_i + (a_{i+1} - a_i) s / dt, x_{i+1} = A x_i + dt phi1(F dt) g a_i
    + dt phi2(F dt) g (a_{i+1} - a_i). F has the eigenvalues lambda = -zeta omega
    +- i omega_d, so any f(F dt) = Re f(z) I + Im f(z) / (omega_d dt) (F dt - Re z I) with
    z = lambda dt (Sylvester's formula for a 2 x 2 matrix with conjugate eigenvalues), and f is
    a scalar function of one complex number per oscillator. The same figures as the 4 x 4
    block matrix exponential (Van Loan 1978) that the older code took with ``scipy.linalg.expm``
    per oscillator, to about 1e-13 (tests), in vectorised numpy.

    omega : (p,) natural circular frequencies, rad/s (> 0); zeta in [0, 1); dt in s.
    Returns A, B of shape (p, 2, 2).
    """
    w = np.asarray(omega, dtype=np.float64)
    wd = w * np.sqrt(1.0 - zeta * zeta)
    alpha_dt = -zeta * w * dt
    beta_dt = wd * dt
    z = alpha_dt + 1j * beta_dt
    p1, p2 = _phi12(z)
    ez = np.exp(z)

    def second_column(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # column 2 of f(F dt), F dt - Re(z) I = [[zeta w dt, dt], [-w^2 dt, -zeta w dt]]
        q = f.imag / beta_dt
        return q * dt, f.real + q * alpha_dt

    q = ez.imag / beta_dt
    A = np.empty((w.size, 2, 2))
    A[:, 0, 0] = ez.real - q * alpha_dt
    A[:, 0, 1] = q * dt
    A[:, 1, 0] = -q * w * w * dt
    A[:, 1, 1] = ez.real + q * alpha_dt
    g0u, g0v = second_column(p1)
    g1u, g1v = second_column(p2)
    # g = (0, -1): gamma0 = -dt phi1[:, 1], gamma1 = -dt phi2[:, 1]; B = [gamma0 - gamma1, gamma1]
    B = np.empty((w.size, 2, 2))
    B[:, 0, 0] = -dt * (g0u - g1u)
    B[:, 1, 0] = -dt * (g0v - g1v)
    B[:, 0, 1] = -dt * g1u
    B[:, 1, 1] = -dt * g1v
    return A, B


@njit(cache=True, nogil=True)
def _sdof_peaks(acc, A, B, omega, zeta, out):
    """Run the recurrence for every period p; out[p] = (max|u|, max|v|, max|abs acc|)."""
    n = acc.shape[0]
    for p in range(A.shape[0]):
        a11 = A[p, 0, 0]
        a12 = A[p, 0, 1]
        a21 = A[p, 1, 0]
        a22 = A[p, 1, 1]
        b11 = B[p, 0, 0]
        b12 = B[p, 0, 1]
        b21 = B[p, 1, 0]
        b22 = B[p, 1, 1]
        w2 = omega[p] * omega[p]
        c = 2.0 * zeta * omega[p]
        u = 0.0
        v = 0.0
        umax = 0.0
        vmax = 0.0
        amax = 0.0
        for i in range(n - 1):
            un = a11 * u + a12 * v + b11 * acc[i] + b12 * acc[i + 1]
            vn = a21 * u + a22 * v + b21 * acc[i] + b22 * acc[i + 1]
            u = un
            v = vn
            au = abs(u)
            if au > umax:
                umax = au
            av = abs(v)
            if av > vmax:
                vmax = av
            # absolute acceleration u'' + a_g = -(c v + w2 u)
            aa = abs(c * v + w2 * u)
            if aa > amax:
                amax = aa
        out[p, 0] = umax
        out[p, 1] = vmax
        out[p, 2] = amax


def response_spectrum(
    acc_m_s2: np.ndarray,
    dt_s: float,
    periods_s: np.ndarray,
    damping_ratio: float = 0.05,
    *,
    pad_s: float | None = None,
) -> ResponseSpectrum:
    """Linear elastic SDOF response spectrum of a base accelerogram.

    Solves u'' + 2 zeta omega u' + omega^2 u = -a_g(t) from rest for each period T = 2 pi / omega
    by the Nigam & Jennings (1969) recurrence, which is exact when a_g is linear between samples.
    The oscillator starts at rest one sample before the record with zero base acceleration. The
    record is followed by ``pad_s`` of zero acceleration (default: the longest period; 0 for
    none) so that a peak reached in free vibration after the record ends is not missed.

    Parameters
    ----------
    acc_m_s2 : (n,) array
        Base acceleration, m/s^2, uniformly sampled, finite.
    dt_s : float
        Sample interval, s.
    periods_s : (p,) array
        Oscillator periods, s (> 0; a period of 0 returns the rigid response: sd = 0,
        psa = sa = max|a_g|).
    damping_ratio : float
        Fraction of critical damping zeta, 0 <= zeta < 1 (the thesis uses 0.02 for the bin).
    pad_s : float, optional
        Zero padding after the record, s.

    Returns
    -------
    ResponseSpectrum
        ``sd`` (m), ``psv`` (m/s), ``psa`` (m/s^2) per period, plus ``sv`` and ``sa``.
    """
    a = as_signal(acc_m_s2, "acc_m_s2", min_len=2)
    dt = float(dt_s)
    if not (np.isfinite(dt) and dt > 0):
        raise SpectrumInputError(f"dt_s must be positive, got {dt_s}")
    T = np.atleast_1d(np.asarray(periods_s, dtype=np.float64))
    if T.ndim != 1 or T.size == 0 or not np.all(np.isfinite(T)) or np.any(T < 0):
        raise SpectrumInputError("periods_s must be a non-empty 1-D array of finite values >= 0")
    z = float(damping_ratio)
    if not (0.0 <= z < 1.0):
        raise SpectrumInputError(f"damping_ratio must be in [0, 1), got {damping_ratio}")
    pad = float(np.max(T)) if pad_s is None else float(pad_s)
    if pad < 0:
        raise SpectrumInputError(f"pad_s must be >= 0, got {pad_s}")
    # from rest at t = -dt with a = 0 (the record is reached by one linear step); after the
    # record, one linear step back to zero and free vibration
    n_pad = int(np.ceil(pad / dt)) + 1 if pad > 0 else 0
    acc = np.concatenate([[0.0], a, np.zeros(n_pad)])
    pos = T > 0
    Tp = T[pos]
    omega = 2.0 * np.pi / Tp
    A, B = _sdof_coefficients(omega, z, dt)
    peaks = np.zeros((Tp.size, 3))
    if Tp.size:
        _sdof_peaks(acc, A, B, omega, z, peaks)
    sd = np.zeros(T.size)
    sv = np.zeros(T.size)
    sa = np.zeros(T.size)
    sd[pos], sv[pos], sa[pos] = peaks[:, 0], peaks[:, 1], peaks[:, 2]
    pga = float(np.max(np.abs(a)))
    sa[~pos] = pga
    w_all = np.zeros(T.size)
    w_all[pos] = omega
    psv = w_all * sd
    psa = w_all**2 * sd
    psa[~pos] = pga
    return ResponseSpectrum(T, z, sd, psv, psa, sv, sa)
