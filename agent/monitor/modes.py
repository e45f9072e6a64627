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


class ModeBandLevels:
    """Band levels of one channel about ``n_modes`` live mode frequencies, block by block.

    Parameters
    ----------
    sample_rate_hz : channel rate (S/s)
    window_s : sliding window of the envelope RMS (s)
    band_ratios : per mode band, the band edges ``f / ratio`` and ``f x ratio`` (each > 1)
    """

    def __init__(
        self, sample_rate_hz: float, window_s: float, band_ratios: tuple[float, ...]
    ) -> None:
        if not sample_rate_hz > 0:
            raise ValueError(f"sample_rate_hz must be positive, got {sample_rate_hz}")
        if not all(r > 1 for r in band_ratios):
            raise ValueError(f"band ratios must exceed 1, got {band_ratios}")
        self.fs = float(sample_rate_hz)
        self.band_ratios = tuple(float(r) for r in band_ratios)
        self.n_modes = len(self.band_ratios)
        self.window_n = max(1, round(window_s * self.fs))
        # per mode: filter state, last filtered sample and envelope ring (kernel arguments, one
        # array each rather than rows of one: a row view costs ~0.2 us every block), and the
        # ring position and counts as Python ints (numpy scalars cost as much per operation)
        self._zi = [np.zeros((2, 2)) for _ in range(self.n_modes)]
        self._prev = [np.zeros(1) for _ in range(self.n_modes)]
        self._ring = [np.zeros(self.window_n) for _ in range(self.n_modes)]
        self._pos = [0] * self.n_modes
        self._seen = [0] * self.n_modes
        self._settle = [0] * self.n_modes

    def reset(self, mode: int | None = None) -> None:
        """Forget the state of one mode band (or all): after a gap, bad data or no frequency."""
        modes = range(self.n_modes) if mode is None else (mode,)
        for m in modes:
            self._zi[m][:] = 0.0
            self._prev[m][:] = 0.0
            self._ring[m][:] = 0.0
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
        """:meth:`update` as a list of floats (the pipeline's per-block path)."""
        x = np.ascontiguousarray(samples, dtype=np.float64)
        out = [math.nan] * self.n_modes
        if not contiguous:
            self.reset()
        if not np.isfinite(x).all():
            self.reset()
            return out
        n = x.shape[0]
        for m in range(self.n_modes):
            f, ratio = float(freqs_hz[m]), self.band_ratios[m]
            if not (math.isfinite(f) and MIN_BAND_HZ <= f / ratio and f * ratio < 0.5 * self.fs):
                self.reset(m)
                continue
            sos, f_grid = band_sos(f, self.fs, ratio)
            seen = self._seen[m]
            if seen == 0:
                self._settle[m] = math.ceil(SETTLE_PERIODS * self.fs / f_grid)
            filled = min(seen + n, self.window_n)
            w_dt = 2.0 * math.sin(math.pi * f_grid / self.fs)  # |1 - e^{-i w dt}| at f
            rms = _envelope_kernel(
                x, sos, self._zi[m], self._prev[m], self._ring[m], self._pos[m], filled, w_dt
            )
            self._pos[m] = (self._pos[m] + n) % self.window_n
            self._seen[m] = seen = seen + n
            if seen >= self._settle[m] + self.window_n:
                out[m] = rms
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
