"""Levels of one accelerometer in bands about the global modes' live frequencies (issue 15 item 1).

The quake band of :mod:`agent.monitor.levels` is a fixed low-pass (< 3 Hz, thesis 5.3: most
silo-quake energy lies below 2 Hz). It holds the model bin's lateral sway (2.2-3.7 Hz as the
bin empties) but not its vertical mode (7-25 Hz) and only part of the torsion (3.3-5.5 Hz), so
a lock-in on those modes never reached the quake rules. Here a channel is also band-passed about
the live natural frequency of each global mode it sees (thesis 6.2 and Figure 6-1: each global
mode a single degree of freedom of the time-varying mass, ``f = sqrt(k / M(t)) / 2 pi``):

* the vertical mode ``f_z``: the support monitor's natural frequency (identified stiffness when
  the bin moves enough, else the configured one, over the estimated mass);
* torsion ``f_rz = torsion_freq_ratio x sqrt(lateral_stiffness_ratio) x f_z``;
* the vertical mode forced below resonance, a band centred on ``vertical_forced_centre x f_z``:
  a pulse train only partly locked onto the vertical mode runs between its free slip-stick rate
  (1-3 Hz) and ``f_z``, and drives the stiff vertical mode at its own rate (dynamic amplification
  ``1 / (1 - r^2)``: 1.2-3 at ``r`` = 0.45-0.8), outside the band about ``f_z`` and above the
  quake band.

The band is ``f / band_ratio`` to ``f x band_ratio`` (a 2nd-order Butterworth band-pass, i.e.
two sections), ``band_ratio`` per mode: a pulse train locked a little off the mode drives the
response at its own rate, and the live ``f`` is an estimate; torsion's band is narrower, as the
lateral sway (at ``f_rz / 1.4`` on the model bin) rings in the same horizontal channels.
Coefficients are designed on a 1 % grid of frequencies (the same frequency always gives the
same filter, so a replay gives the same levels) and follow the frequency block by block; the
filter state carries over.

The level is the RMS of the band's envelope over a sliding window: for the band-passed ``y`` at
angular frequency ``w``, ``(y^2 + (y'/w)^2) / 2`` is exactly the mean square of a sinusoid at
``w`` at every instant (no ripple at ``2 w``), so a short window follows a ring-up without the
beat of a windowed RMS of a few cycles. Like :class:`agent.monitor.levels.LevelTracker` the
state resets on a gap or a non-finite sample (ObsPy ``RtTrace``); a mode whose frequency is not
known gives NaN and starts afresh when it is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from numba import njit
from scipy import signal

from agent.monitor.levels import bank_batches
from agent.monitor.sosfilt import _sosfilt

MODE_NAMES = ("vertical", "torsion", "vertical_forced")
_GRID_STEP = math.log(1.01)  # coefficient grid: 1 % in frequency
SETTLE_PERIODS = 3.0  # a reset band's envelope settles in about 3 periods (-3 dB width ~0.45 f)
# A band below this (a frequency no bin's global mode has) is not judged: its filter would need
# minutes to settle and its coefficients lose precision at the channel's rate.
MIN_BAND_HZ = 0.05


def mode_frequencies_hz(
    f_vertical_hz: float,
    lateral_stiffness_ratio: float,
    torsion_freq_ratio: float,
    vertical_forced_centre: float,
) -> np.ndarray:
    """Live centre frequencies (Hz) of the ``MODE_NAMES`` bands from the vertical mode's:
    vertical, torsion (``torsion_freq_ratio`` x the lateral ``sqrt(lateral_stiffness_ratio)
    f_z``), the forced vertical band (``vertical_forced_centre`` x ``f_z``)."""
    f_lat = f_vertical_hz * math.sqrt(lateral_stiffness_ratio)
    return np.array(
        [f_vertical_hz, torsion_freq_ratio * f_lat, vertical_forced_centre * f_vertical_hz],
        dtype=np.float64,
    )


@lru_cache(maxsize=2048)
def _band_sos(grid_index: int, fs: float, band_ratio: float) -> np.ndarray:
    f = math.exp(grid_index * _GRID_STEP)
    hi = min(f * band_ratio, 0.45 * fs)
    return signal.butter(2, (f / band_ratio, hi), "bandpass", fs=fs, output="sos")


def band_sos(f_hz: float, fs: float, band_ratio: float) -> tuple[np.ndarray, float]:
    """(SOS of the band about ``f_hz`` on the 1 % grid, the grid frequency in Hz)."""
    k = round(math.log(f_hz) / _GRID_STEP)
    return _band_sos(k, float(fs), float(band_ratio)), math.exp(k * _GRID_STEP)


class ModeBandBank:
    """Envelope filter states and rings of the mode bands of channels of one rate and window,
    one row per band, so that the bands of one block number of every channel go through one
    kernel call (:func:`update_levels_many`). Grows as channels join (the rows are copied; a
    band keeps its row number)."""

    def __init__(self, sample_rate_hz: float, window_n: int) -> None:
        self.fs = float(sample_rate_hz)
        self.window_n = int(window_n)
        self.n = 0
        self.zi = np.zeros((0, 2, 2))
        self.prev = np.zeros((0, 1))
        self.ring = np.zeros((0, self.window_n))

    def add(self, rows: int) -> list[int]:
        if self.n + rows > self.zi.shape[0]:
            cap = max(2 * self.zi.shape[0], self.n + rows)
            for name in ("zi", "prev", "ring"):
                old = getattr(self, name)
                grown = np.zeros((cap, *old.shape[1:]))
                grown[: self.n] = old[: self.n]
                setattr(self, name, grown)
        self.n += rows
        return list(range(self.n - rows, self.n))


class ModeBandLevels:
    """Band levels of one channel about ``n_modes`` live mode frequencies, block by block.

    Parameters
    ----------
    sample_rate_hz : channel rate (S/s)
    window_s : sliding window of the envelope RMS (s)
    band_ratios : per mode band, the band edges ``f / ratio`` and ``f x ratio`` (each > 1)
    bank : a :class:`ModeBandBank` of the same rate and window to keep the bands' states in
        (default: a bank of its own)
    """

    def __init__(
        self,
        sample_rate_hz: float,
        window_s: float,
        band_ratios: tuple[float, ...],
        bank: ModeBandBank | None = None,
    ) -> None:
        if not sample_rate_hz > 0:
            raise ValueError(f"sample_rate_hz must be positive, got {sample_rate_hz}")
        if not all(r > 1 for r in band_ratios):
            raise ValueError(f"band ratios must exceed 1, got {band_ratios}")
        self.fs = float(sample_rate_hz)
        self.band_ratios = tuple(float(r) for r in band_ratios)
        self.n_modes = len(self.band_ratios)
        self.window_n = max(1, round(window_s * self.fs))
        if bank is None:
            bank = ModeBandBank(self.fs, self.window_n)
        elif (bank.fs, bank.window_n) != (self.fs, self.window_n):
            raise ValueError("the bank holds bands of another rate or window")
        # per mode: its row in the bank (filter state, last filtered sample, envelope ring), and
        # the ring position and counts as Python ints (numpy scalars cost as much per operation)
        self._bank = bank
        self._rows = bank.add(self.n_modes)
        self._pos = [0] * self.n_modes
        self._seen = [0] * self.n_modes
        self._settle = [0] * self.n_modes

    def reset(self, mode: int | None = None) -> None:
        """Forget the state of one mode band (or all): after a gap, bad data or no frequency."""
        modes = range(self.n_modes) if mode is None else (mode,)
        b = self._bank
        for m in modes:
            r = self._rows[m]
            b.zi[r] = 0.0
            b.prev[r] = 0.0
            b.ring[r] = 0.0
            self._pos[m] = 0
            self._seen[m] = 0

    def update(
        self, samples: np.ndarray, freqs_hz: Sequence[float], contiguous: bool = True
    ) -> np.ndarray:
        """Feed one block; ``freqs_hz`` (n_modes,) the modes' live frequencies (NaN: unknown).
        Returns the envelope RMS per mode (m/s^2 for an accelerometer), NaN while a band is
        settling, its frequency unknown, or the block holds a non-finite sample."""
        return np.array(self.update_levels(samples, freqs_hz, contiguous), dtype=np.float64)

    def update_levels(
        self, samples: np.ndarray, freqs_hz: Sequence[float], contiguous: bool = True
    ) -> list[float]:
        """:meth:`update` as a list of floats."""
        return update_levels_many([self], [samples], [freqs_hz], [contiguous])[0]


def update_levels_many(
    trackers: list[ModeBandLevels],
    samples: list[np.ndarray],
    freqs_hz: list[Sequence[float]],
    contiguous: list[bool],
) -> list[list[float]]:
    """:meth:`ModeBandLevels.update_levels` of each tracker with its block and frequencies,
    the same levels bit for bit; the bands of trackers of one bank with blocks of one length
    (one block number of a set of channels) in one kernel call. A tracker may appear more than
    once: its blocks are fed in order."""
    out = [[math.nan] * tr.n_modes for tr in trackers]
    for batch in bank_batches(trackers, samples):
        bank, n = trackers[batch[0]]._bank, len(samples[batch[0]])
        x = np.empty((len(batch), n))
        for k, i in enumerate(batch):
            if not contiguous[i]:
                trackers[i].reset()
            x[k] = samples[i]
        finite = np.isfinite(x).all(axis=1).tolist()
        # the bands to feed: (tracker, mode) and the kernel's arguments per band
        bands, xi, soss, rows, pos, filled, w_dt = [], [], [], [], [], [], []
        for k, i in enumerate(batch):
            tr = trackers[i]
            if not finite[k]:
                tr.reset()
                continue
            for m in range(tr.n_modes):
                f, ratio = float(freqs_hz[i][m]), tr.band_ratios[m]
                if not (math.isfinite(f) and MIN_BAND_HZ <= f / ratio and f * ratio < 0.5 * tr.fs):
                    tr.reset(m)
                    continue
                sos, f_grid = band_sos(f, tr.fs, ratio)
                if tr._seen[m] == 0:
                    tr._settle[m] = math.ceil(SETTLE_PERIODS * tr.fs / f_grid)
                bands.append((i, m))
                xi.append(k)
                soss.append(sos)
                rows.append(tr._rows[m])
                pos.append(tr._pos[m])
                filled.append(min(tr._seen[m] + n, tr.window_n))
                w_dt.append(2.0 * math.sin(math.pi * f_grid / tr.fs))  # |1 - e^{-i w dt}| at f
        if bands:
            rms = _envelope_kernel_many(
                x, np.array(xi, dtype=np.int64), np.array(soss), bank.zi, bank.prev, bank.ring,
                np.array(rows, dtype=np.int64), np.array(pos, dtype=np.int64),
                np.array(filled, dtype=np.int64), np.array(w_dt),
            ).tolist()  # fmt: skip
            for (i, m), level in zip(bands, rms, strict=True):
                tr = trackers[i]
                tr._pos[m] = (tr._pos[m] + n) % tr.window_n
                tr._seen[m] += n
                if tr._seen[m] >= tr._settle[m] + tr.window_n:
                    out[i][m] = level
    return out


@njit(cache=True, nogil=True)
def _envelope_kernel_many(x, xi, sos, zi, prev, ring, rows, pos, filled, w_dt):
    """:func:`_envelope_kernel` of each band ``j``: block ``x[xi[j]]``, coefficients
    ``sos[j]``, the bank's row ``rows[j]``; returns the RMS per band."""
    out = np.empty(xi.shape[0])
    for j in range(xi.shape[0]):
        r = rows[j]
        out[j] = _envelope_kernel(
            x[xi[j]], sos[j], zi[r], prev[r], ring[r], pos[j], filled[j], w_dt[j]
        )
    return out


@njit(cache=True, nogil=True)
def _envelope_kernel(x, sos, zi, prev, ring, pos, filled, w_dt):
    """Band-pass ``x`` (state ``zi``), put ``(y^2 + (dy / w_dt)^2) / 2`` into ``ring`` from
    ``pos`` (``prev[0]``: the last filtered sample before ``x``); RMS of the newest ``filled``."""
    y = _sosfilt(sos, x, zi)
    m = ring.shape[0]
    p = pos
    yp = prev[0]
    # ring indices stepped and wrapped by hand rather than an integer modulo per sample
    for k in range(y.shape[0]):
        d = (y[k] - yp) / w_dt
        ring[p] = 0.5 * (y[k] * y[k] + d * d)
        yp = y[k]
        p += 1
        if p == m:
            p = 0
    prev[0] = yp
    s = 0.0
    r = p
    for _ in range(filled):  # newest first
        r = m - 1 if r == 0 else r - 1
        s += ring[r]
    return math.sqrt(s / filled)
