"""Instantaneous amplitude and frequency of IMFs and the Hilbert spectrum (thesis 3.6.2).

For an IMF c(t) the analytic signal z = c + j H[c] = a e^{j phi} gives the instantaneous
amplitude a(t) (Eq 3-179), phase phi(t) (Eq 3-180) and frequency w = dphi/dt (Eq 3-181); the
Hilbert spectrum H(f, t) distributes a(t) over (f(t), t) (Eq 3-182) and the marginal spectrum
h(f) = integral of H over time (Eq 3-183, :func:`agent.monitor.spectra.marginal_spectrum`).

Methods
-------
``"nht"`` (default): normalised Hilbert transform (Huang et al. 2009, "On instantaneous
frequency", Adv. Adapt. Data Anal. 1(2)). The IMF is divided by its empirical envelope (a natural
spline through |c| at all extrema) until |F| <= 1; the envelope product is the amplitude and the
phase comes from the analytic signal of the unit-amplitude carrier F. This removes the
Bedrosian-theorem errors of the plain transform and keeps the frequency well defined where the
amplitude is small (the carrier always has unit amplitude there).
``"hilbert"``: plain analytic signal of c (scipy's FFT method), amplitude |z|.

In both, the FFT transform is applied to the row extended at each end by mirroring about its
last extremum (for an oscillation this continues the waveform smoothly), which keeps the
end-of-window Gibbs error small; the frequency is the phase increment over two samples,
f[i] = angle(z[i+1] conj(z[i-1])) / (4 pi dt), which needs no phase unwrapping.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.fft
from numba import njit

from agent.monitor.hht import core
from agent.monitor.hht.emd import HHTInputError

_METHODS = ("nht", "hilbert")


def _as_imfs(imfs: np.ndarray) -> np.ndarray:
    a = np.asarray(imfs, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] < 4:
        raise HHTInputError(f"imfs must have shape (n_imfs, n >= 4), got {np.shape(imfs)}")
    if not np.all(np.isfinite(a)):
        raise HHTInputError("imfs contain non-finite values")
    return np.ascontiguousarray(a)


def _check_rate(sample_rate_hz: float) -> float:
    fs = float(sample_rate_hz)
    if not (np.isfinite(fs) and fs > 0):
        raise HHTInputError(f"sample_rate_hz must be positive and finite, got {sample_rate_hz}")
    return fs


def normalize_imf(c: np.ndarray, max_iter: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Empirical AM/FM split c = e(t) F(t) (Huang et al. 2009): returns (F, e), |F| <= 1.

    e is the product of the successive envelopes (natural spline through |.| at the extrema,
    ends mirrored), at most ``max_iter`` passes; F is clipped to [-1, 1] after the last pass.
    Accepts one IMF (n,) or several (m, n).
    """
    a = _as_imfs(c)
    F = np.empty_like(a)
    E = np.empty_like(a)
    core.normalize_rows(a, F, E, int(max_iter))
    if np.ndim(c) == 1:
        return F[0], E[0]
    return F, E


def _extend(rows: np.ndarray, pad: int) -> np.ndarray:
    """Rows extended by ``pad`` samples at each end, mirrored about the end extrema."""
    m, n = rows.shape
    out = np.empty((m, n + 2 * pad))
    core.mirror_extend(np.ascontiguousarray(rows), int(pad), out)
    return out


def _hilbert_rows(rows: np.ndarray, pad: int) -> np.ndarray:
    """Hilbert transforms (real) of the rows, FFT method on mirror-extended rows."""
    m, n = rows.shape
    ext = _extend(rows, pad)
    L = scipy.fft.next_fast_len(ext.shape[1], real=True)
    if L % 2:
        L += 1
    spec = scipy.fft.rfft(ext, n=L, axis=1)
    spec[:, 0] = 0.0
    spec[:, -1] = 0.0
    spec *= -1j
    y = scipy.fft.irfft(spec, n=L, axis=1)
    return y[:, pad : pad + n]


def analytic_signal(rows: np.ndarray, pad: int | None = None) -> np.ndarray:
    """Analytic signals x + j H[x] of the rows (FFT Hilbert transform on mirror-extended rows).

    rows : (m, n) real array; pad : samples mirrored at each end (default n // 4).
    """
    a = _as_imfs(rows)
    n = a.shape[1]
    p = max(8, n // 4) if pad is None else int(pad)
    return a + 1j * _hilbert_rows(a, min(p, 4 * n))


def _decimation(row: np.ndarray, min_samples_per_period: int = 16, zc: int | None = None) -> int:
    """Power-of-two subsampling factor keeping >= min_samples_per_period per mean period
    (``zc``: the row's zero-crossing count if already known)."""
    n = row.shape[0]
    nz = int(_crossings_kernel(row[None, :])[0]) if zc is None else zc
    if nz < 2:
        return 1
    period = 2.0 * n / nz
    q = 1
    while period / (2 * q) >= min_samples_per_period and n // (2 * q) >= 64:
        q *= 2
    return q


def _inst_freq(x: np.ndarray, y: np.ndarray, fs: float) -> np.ndarray:
    """Frequency (Hz) from the phase increment of x + j y over two samples (ends: one), for
    rows (m, n) or a single row (n,)."""
    one = x.ndim == 1
    x2 = np.ascontiguousarray(np.atleast_2d(x), dtype=np.float64)
    y2 = np.ascontiguousarray(np.atleast_2d(y), dtype=np.float64)
    re = np.empty_like(x2)
    im = np.empty_like(x2)
    core.phase_increment_parts(x2, y2, re, im)
    f = np.arctan2(im, re, out=im)
    f *= fs / (4 * np.pi)
    f[:, 0] *= 2.0  # one-sample increments at the ends
    f[:, -1] *= 2.0
    return f[0] if one else f


def _inst_freq_rows(x: np.ndarray, y: np.ndarray, fs: float) -> np.ndarray:
    return _inst_freq(x, y, fs)


def _zero_crossings(rows: np.ndarray) -> np.ndarray:
    """Sign changes along each row (m, n): samples whose sign bit differs from the previous
    one's, as ``count_nonzero(signbit(r[1:]) != signbit(r[:-1]))`` (-0.0 counts as negative)."""
    return _crossings_kernel(rows)


@njit(cache=True, nogil=True)
def _crossings_kernel(rows: np.ndarray) -> np.ndarray:
    # one pass instead of numpy's two signbit arrays, a comparison and a count (~10 us a
    # window for each of the three places that count an IMF's crossings)
    m, n = rows.shape
    out = np.zeros(m, dtype=np.int64)
    for r in range(m):
        if n == 0:
            continue
        prev = math.copysign(1.0, rows[r, 0]) < 0.0
        c = 0
        for i in range(1, n):
            neg = math.copysign(1.0, rows[r, i]) < 0.0
            c += neg != prev
            prev = neg
        out[r] = c
    return out


def _freq_rows(carriers: np.ndarray, fs: float, decimate: bool) -> np.ndarray:
    """Instantaneous frequency of each row (NHT carriers, |c| <= 1).

    The FFT transform runs on each row extended by ``_PAD`` samples at each end (mirrored
    about its end extrema; at most a quarter of the row). The wrap-around of the FFT then lies
    ``_PAD`` samples beyond the row, and a jump there perturbs the transform by at most
    1 / (pi * distance), < 0.07 % of the carrier's unit amplitude at the row's end samples and
    less inside, whatever the period of the row.

    With ``decimate`` slow rows are subsampled by a power of two first (>= 16 samples per mean
    period remain) and the frequency is linearly interpolated back to every sample.
    """
    m, n = carriers.shape
    out = np.empty((m, n))
    zc = _zero_crossings(carriers)
    groups: dict[int, list[int]] = {}
    for r in range(m):
        q = _decimation(carriers[r], zc=int(zc[r])) if decimate else 1
        groups.setdefault(q, []).append(r)
    for q, rows in sorted(groups.items()):
        sub = carriers[rows, ::q] if (q > 1 or len(rows) < m) else carriers
        sub = np.ascontiguousarray(sub)
        ns = sub.shape[1]
        y = _hilbert_rows(sub, min(_PAD, max(8, ns // 4)))
        f = _inst_freq(sub, y, fs / q)
        if q == 1 and len(rows) == m:
            return f
        for k, r in enumerate(rows):
            if q == 1:
                out[r] = f[k]
            else:
                out[r] = np.interp(np.arange(n), np.arange(ns) * q, f[k])
    return out


_PAD = 512


def instantaneous(
    imfs: np.ndarray, sample_rate_hz: float, method: str = "nht", *, decimate: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Instantaneous amplitude and frequency of each IMF (thesis Eq 3-178 to 3-181).

    Parameters
    ----------
    imfs : (m, n) or (n,) array
        IMFs only (leave out the residue row of :func:`agent.monitor.hht.emd`).
    sample_rate_hz : float
        Sampling rate in Hz.
    method : {"nht", "hilbert"}
        See module notes.
    decimate : bool
        ``nht`` only: transform slow carriers on a power-of-two subsampled grid (>= 16 samples
        per mean period kept) and interpolate their frequency back (faster, and the same
        within the interpolation error of a smooth frequency).

    Returns
    -------
    amplitude : (m, n) ndarray, unit of the IMFs (m/s^2 for accelerations)
    freq_hz : (m, n) ndarray, Hz; can be negative or above Nyquist where the phase is not
        monotonic (noise, riding waves); such points fall outside any spectrum grid.
    """
    a = _as_imfs(imfs)
    fs = _check_rate(sample_rate_hz)
    if method not in _METHODS:
        raise HHTInputError(f"method must be one of {_METHODS}, got {method!r}")
    if method == "hilbert":
        y = _hilbert_rows(a, max(8, a.shape[1] // 4))
        return np.hypot(a, y), _inst_freq_rows(a, y, fs)
    carriers = np.empty_like(a)
    amps = np.empty_like(a)
    core.normalize_rows(a, carriers, amps, 3)
    return amps, _freq_rows(carriers, fs, decimate)


@dataclass(frozen=True)
class HilbertSpectrum:
    """Hilbert spectrum H(f, t) on a frequency x time grid (thesis Eq 3-182).

    H[j, c] is the sum over IMFs of the instantaneous amplitude (``weight="amplitude"``, unit of
    the signal) or energy (``"energy"``, unit squared) whose instantaneous frequency falls in
    frequency bin j, averaged over the samples of time bin c; so sum_c H[:, c] * dt_bin is the
    marginal spectrum (Eq 3-183) whatever the time binning.
    """

    freq_edges_hz: np.ndarray  # (nf + 1,)
    time_edges_s: np.ndarray  # (nt + 1,), relative to the first sample
    H: np.ndarray  # (nf, nt)
    amplitude: np.ndarray  # (m, n)
    freq_hz: np.ndarray  # (m, n)
    sample_rate_hz: float
    weight: str

    @property
    def freq_hz_centres(self) -> np.ndarray:
        return 0.5 * (self.freq_edges_hz[1:] + self.freq_edges_hz[:-1])

    @property
    def time_s_centres(self) -> np.ndarray:
        return 0.5 * (self.time_edges_s[1:] + self.time_edges_s[:-1])


def default_freq_edges(sample_rate_hz: float, n_bins: int = 256) -> np.ndarray:
    """``n_bins`` equal frequency bins from 0 to Nyquist, Hz."""
    return np.linspace(0.0, 0.5 * float(sample_rate_hz), int(n_bins) + 1)


def check_edges(freq_edges_hz: np.ndarray | None, fs: float) -> np.ndarray:
    if freq_edges_hz is None:
        return default_freq_edges(fs)
    e = np.asarray(freq_edges_hz, dtype=np.float64)
    if e.ndim != 1 or e.size < 2 or not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0):
        raise HHTInputError("freq_edges_hz must be a finite, strictly increasing 1-D array (>= 2)")
    return e


def bin_points(
    weights: np.ndarray,
    freq_hz: np.ndarray,
    freq_edges_hz: np.ndarray,
    time_bin: np.ndarray,
    n_time_bins: int,
) -> np.ndarray:
    """Sum ``weights`` (m, n) into (frequency bin of freq_hz, time_bin[i]) cells: (nf, nt).

    Frequencies outside [edges[0], edges[-1]] are dropped (the top edge belongs to the last bin).
    """
    e = np.ascontiguousarray(freq_edges_hz, dtype=np.float64)
    return bin_points_on(weights, freq_hz, e, uniform_edges(e), time_bin, n_time_bins)


def uniform_edges(freq_edges_hz: np.ndarray) -> bool:
    """Whether the bin edges are equally spaced (to 1e-12): the O(1) bin look-up applies."""
    w = np.diff(freq_edges_hz)
    return bool(np.allclose(w, w[0], rtol=1e-12, atol=0.0))


def bin_points_on(
    weights: np.ndarray,
    freq_hz: np.ndarray,
    e: np.ndarray,
    uniform: bool,
    time_bin: np.ndarray,
    n_time_bins: int,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`bin_points` on float64 contiguous edges ``e`` whose :func:`uniform_edges` is
    known (a caller binning many windows on the same edges checks them once); ``out``, a
    float64 (nf, n_time_bins) C-contiguous array, is added into (and returned) if given."""
    if out is None:
        out = np.zeros((e.size - 1, int(n_time_bins)))
    core.bin_amplitudes(
        np.ascontiguousarray(weights, dtype=np.float64),
        np.ascontiguousarray(freq_hz, dtype=np.float64),
        e,
        uniform,
        np.ascontiguousarray(time_bin, dtype=np.int64),
        int(n_time_bins),
        out,
    )
    return out


def hilbert_spectrum(
    imfs: np.ndarray,
    sample_rate_hz: float,
    *,
    freq_edges_hz: np.ndarray | None = None,
    time_bin_s: float | None = None,
    method: str = "nht",
    weight: str = "amplitude",
    decimate: bool = False,
) -> HilbertSpectrum:
    """Hilbert spectrum of a set of IMFs (thesis Eq 3-182).

    Parameters
    ----------
    imfs : (m, n) array
        IMFs only (no residue), unit of the signal.
    sample_rate_hz : float
        Sampling rate, Hz.
    freq_edges_hz : (nf + 1,) array, optional
        Frequency bin edges in Hz (default 256 bins from 0 to Nyquist).
    time_bin_s : float, optional
        Width of the time bins in s (default one sample); the last bin may be shorter.
    method : {"nht", "hilbert"}
        Instantaneous amplitude/frequency method (see :func:`instantaneous`).
    weight : {"amplitude", "energy"}
        Accumulate a(t) or a(t)^2.
    decimate : bool
        Transform slow carriers on a subsampled grid (see :func:`instantaneous`).

    Returns
    -------
    HilbertSpectrum
    """
    a = _as_imfs(imfs)
    fs = _check_rate(sample_rate_hz)
    if weight not in ("amplitude", "energy"):
        raise HHTInputError(f"weight must be 'amplitude' or 'energy', got {weight!r}")
    edges = check_edges(freq_edges_hz, fs)
    n = a.shape[1]
    amp, freq = instantaneous(a, fs, method, decimate=decimate)
    w = amp if weight == "amplitude" else amp * amp
    if time_bin_s is None:
        per = 1
    else:
        if not (np.isfinite(time_bin_s) and time_bin_s > 0):
            raise HHTInputError(f"time_bin_s must be positive, got {time_bin_s}")
        per = max(1, int(round(float(time_bin_s) * fs)))
    nt = -(-n // per)
    tbin = np.arange(n) // per
    H = bin_points(w, freq, edges, tbin, nt)
    counts = np.bincount(tbin, minlength=nt).astype(np.float64)
    H /= counts[None, :]
    t_edges = np.minimum(np.arange(nt + 1) * per, n) / fs
    return HilbertSpectrum(edges, t_edges, H, amp, freq, fs, weight)
