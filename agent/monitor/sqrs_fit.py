"""Least-squares fit of the silo quake response spectrum, thesis Eq 5-1 (section 5.3, Table 5-2).

numpy and scipy.optimize only (no numba, no Hilbert-Huang engine), so the Rerun view process can
fit its running marginal spectra without importing the estimators;
:func:`agent.monitor.spectra.fit_sqrs` is the same fit with the spectra module's error class.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize

from drivers.errors import SiloquakeError


class SQRSInputError(SiloquakeError, ValueError):
    """Invalid input to the Eq 5-1 fit."""


def sqrs_model(freq_hz: np.ndarray, k1: float, k2: float, k3: float, k4: float) -> np.ndarray:
    """phi(f) = k1 exp(k2 f) + k3 exp(k4 f) (thesis Eq 5-1); f in Hz, k2 and k4 in 1/Hz."""
    f = np.asarray(freq_hz, dtype=np.float64)
    return k1 * np.exp(k2 * f) + k3 * np.exp(k4 * f)


@dataclass(frozen=True)
class SQRSFit:
    """Fit of Eq 5-1 with the goodness-of-fit columns of thesis Table 5-2.

    k1, k3 in the unit of the spectrum; k2, k4 in 1/Hz with k2 <= k4 (first term is the faster
    one). sse = sum of squared residuals; rsquare = 1 - sse/sst; dfe = n - 4 (degrees of freedom
    of the error); adjrsquare = 1 - (1 - rsquare)(n - 1)/dfe; rmse = sqrt(sse/dfe).
    """

    k1: float
    k2: float
    k3: float
    k4: float
    sse: float
    rsquare: float
    dfe: int
    adjrsquare: float
    rmse: float
    n_starts: int

    @property
    def k(self) -> tuple[float, float, float, float]:
        return (self.k1, self.k2, self.k3, self.k4)

    def __call__(self, freq_hz: np.ndarray) -> np.ndarray:
        return sqrs_model(freq_hz, *self.k)


def _linear_amplitudes(f, y, k2, k4):
    """Best (k1, k3) and SSE for every pair (k2[i], k4[i]) by 2x2 normal equations."""
    with np.errstate(over="ignore", invalid="ignore"):
        return _linear_amplitudes_unsafe(f, y, k2, k4)


def _linear_amplitudes_unsafe(f, y, k2, k4):
    e1 = np.exp(np.outer(k2, f))
    e2 = np.exp(np.outer(k4, f))
    a11 = np.einsum("ij,ij->i", e1, e1)
    a22 = np.einsum("ij,ij->i", e2, e2)
    a12 = np.einsum("ij,ij->i", e1, e2)
    b1 = e1 @ y
    b2 = e2 @ y
    det = a11 * a22 - a12 * a12
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        k1 = (b1 * a22 - b2 * a12) / det
        k3 = (a11 * b2 - a12 * b1) / det
    resid = y[None, :] - k1[:, None] * e1 - k3[:, None] * e2
    sse = np.einsum("ij,ij->i", resid, resid)
    sse[~np.isfinite(sse) | (np.abs(det) <= 1e-12 * a11 * a22)] = np.inf
    return k1, k3, sse


def fit_sqrs(
    freq_hz: np.ndarray,
    amplitude: np.ndarray,
    *,
    rate_bound_per_hz: float | None = None,
    n_starts: int = 6,
    loss: str = "linear",
) -> SQRSFit:
    """Least-squares fit of the silo quake response spectrum, Eq 5-1 (thesis 5.3, Table 5-2).

    The model is separable: for fixed decay rates (k2, k4) the amplitudes (k1, k3) follow from
    linear least squares. A grid over k2 <= k4 (sinh-spaced, both signs) gives starting values;
    the ``n_starts`` best distinct cells are refined by bounded trust-region least squares over
    the two rates with the amplitudes solved linearly at every step (variable projection,
    scipy ``least_squares``), and the lowest-SSE result is returned.

    Parameters
    ----------
    freq_hz : (n,) array
        Frequencies, Hz (n >= 5, finite, not all equal), e.g. the bin centres of an averaged
        marginal spectrum.
    amplitude : (n,) array
        Spectrum values phi at those frequencies (any unit).
    rate_bound_per_hz : float, optional
        |k2|, |k4| <= this bound, 1/Hz (default max(100, 60 / span of f), at most 700 / max|f|
        so that exp cannot overflow). The thesis' fits stay within |k| < 35 /Hz.
    n_starts : int
        Number of grid starts refined.
    loss : str
        scipy ``least_squares`` loss ("linear" = plain SSE as in Table 5-2; "soft_l1" for a
        fit robust to outlying bins). The reported SSE is always the plain sum of squares.

    Returns
    -------
    SQRSFit
    """
    f = np.asarray(freq_hz, dtype=np.float64)
    y = np.asarray(amplitude, dtype=np.float64)
    if f.ndim != 1 or y.shape != f.shape:
        raise SQRSInputError(
            f"freq_hz and amplitude must be 1-D of equal length: {f.shape}, {y.shape}"
        )
    if f.size < 5:
        raise SQRSInputError(f"need at least 5 points to fit 4 parameters, got {f.size}")
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(y))):
        raise SQRSInputError("freq_hz and amplitude must be finite")
    span = float(np.ptp(f))
    if span <= 0:
        raise SQRSInputError("freq_hz must not be all equal")
    fmax = float(np.max(np.abs(f)))
    bound = max(100.0, 60.0 / span) if rate_bound_per_hz is None else float(rate_bound_per_hz)
    bound = min(bound, 700.0 / max(fmax, 1e-12))
    if not bound > 0:
        raise SQRSInputError(f"rate_bound_per_hz must be > 0, got {rate_bound_per_hz}")
    # grid: sinh-spaced so that slow rates (|k| << 1/span) and fast ones are both covered
    u = np.linspace(-1.0, 1.0, 61)
    scale = 0.1 / span
    grid = np.sinh(u * np.arcsinh(bound / scale)) * scale
    i2, i4 = np.triu_indices(grid.size, k=1)
    k2g, k4g = grid[i2], grid[i4]
    k1g, k3g, sseg = _linear_amplitudes(f, y, k2g, k4g)
    order = np.argsort(sseg)
    starts = []
    for idx in order:
        if not np.isfinite(sseg[idx]):
            break
        cand = (i2[idx], i4[idx])
        if all(
            abs(cand[0] - s[0]) + abs(cand[1] - s[1]) > 3 for s in [(i2[j], i4[j]) for j in starts]
        ):
            starts.append(idx)
        if len(starts) >= n_starts:
            break
    if not starts:
        raise SQRSInputError("no finite starting point: check the data")

    def amplitudes(k2, k4):
        """Best (k1, k3) for fixed rates: linear least squares (minimum norm if the two
        exponentials are numerically collinear)."""
        a = np.column_stack([np.exp(k2 * f), np.exp(k4 * f)])
        c, *_ = np.linalg.lstsq(a, y, rcond=None)
        return c, a @ c - y

    def resid(q):
        with np.errstate(over="ignore", invalid="ignore"):
            r = amplitudes(q[0], q[1])[1]
        return np.where(np.isfinite(r), r, 1e150)

    # Variable projection (Golub & Pereyra 1973): only the two rates are iterated, the
    # amplitudes follow linearly, which is far better conditioned than iterating all four
    # (the near-cancelling pairs k1 ~ -k3, k2 ~ k4 of rise-then-decay spectra otherwise send
    # the four-parameter search along a long flat valley).
    lo = np.array([-bound, -bound])
    hi = np.array([bound, bound])
    best = None
    for idx in starts:
        q0 = np.clip(np.array([k2g[idx], k4g[idx]]), -bound * (1 - 1e-9), bound * (1 - 1e-9))
        try:
            sol = scipy.optimize.least_squares(
                resid, q0, bounds=(lo, hi), loss=loss, x_scale="jac", max_nfev=400
            )
            q = sol.x
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            q = q0
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                c, r = amplitudes(q[0], q[1])
        except np.linalg.LinAlgError:
            continue
        sse = float(np.sum(r**2))
        if np.isfinite(sse) and (best is None or sse < best[0]):
            best = (sse, np.array([c[0], q[0], c[1], q[1]]))
    if best is None:
        raise SQRSInputError("the fit did not converge from any starting point")
    sse, p = best
    k1, k2, k3, k4 = (float(v) for v in p)
    if k2 > k4:  # report the faster decay first, as in Table 5-2
        k1, k2, k3, k4 = k3, k4, k1, k2
    n = f.size
    dfe = n - 4
    sst = float(np.sum((y - y.mean()) ** 2))
    rsq = 1.0 - sse / sst if sst > 0 else float("nan")
    adj = 1.0 - (1.0 - rsq) * (n - 1) / dfe if dfe > 0 else float("nan")
    rmse = float(np.sqrt(sse / dfe)) if dfe > 0 else float("nan")
    return SQRSFit(k1, k2, k3, k4, sse, rsq, dfe, adj, rmse, len(starts))
