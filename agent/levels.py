"""Streaming vibration levels of one accelerometer channel: quake band and DIN 4150-3 velocity.

Per block (a DAQ read, typically 0.1 s) :class:`LevelTracker` returns

* the RMS and peak of the acceleration in the quake band (low-pass, default below 3 Hz: the
  thesis finds most of the silo-quake energy below 2 Hz, 5.3) over a short sliding window, which
  is what reacts within a second of a quake's onset;
* the peak particle velocity (PPV) of the band 1-80 Hz over the same window, with the frequency of
  its largest half cycle, and the DIN 4150-3 (1999) guideline value for short-term vibration of
  industrial buildings (Table 1, line 1) at that frequency, so the rule can compare the two.

Filters keep their state across blocks and are reset on a gap or a non-finite sample, like ObsPy's
``RtTrace``: samples across a gap are never mixed. Filtering is a numba second-order-section
kernel with carried state (``agent.sosfilt``), no per-sample Python.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy import signal

from agent.sosfilt import sosfilt

# DIN 4150-3:1999 Table 1, line 1 (commercial/industrial buildings), foundation, short-term:
# (frequency Hz, guideline peak velocity m/s), linear in between, constant outside.
DIN4150_3_LINE1 = ((1.0, 0.020), (10.0, 0.020), (50.0, 0.040), (100.0, 0.050))


def din4150_3_limit_m_s(freq_hz: float | np.ndarray) -> float | np.ndarray:
    """DIN 4150-3 line 1 guideline value (m/s) at the dominant frequency ``freq_hz``."""
    f, v = zip(*DIN4150_3_LINE1, strict=True)
    return np.interp(freq_hz, f, v)


@dataclass(frozen=True)
class Level:
    """Levels of one channel at the end of a block (time ``t_s`` on the acquisition clock)."""

    t_s: float
    quake_rms_m_s2: float
    quake_peak_m_s2: float
    ppv_m_s: float
    ppv_freq_hz: float
    din_limit_m_s: float
    valid: bool  # False while the window holds fewer samples than it should (start, gap, NaN)


class LevelTracker:
    """Quake-band acceleration and peak velocity of one channel, block by block.

    Parameters
    ----------
    sample_rate_hz : channel rate (S/s)
    quake_band_hz : upper edge of the quake band (Hz), 4th-order Butterworth low-pass
    window_s : sliding window for RMS and peaks (s)
    velocity_band_hz : band of the velocity measurement (DIN 4150-3 uses 1-80 Hz)
    """

    def __init__(
        self,
        sample_rate_hz: float,
        quake_band_hz: float = 3.0,
        window_s: float = 1.0,
        velocity_band_hz: tuple[float, float] = (1.0, 80.0),
    ) -> None:
        if not sample_rate_hz > 0:
            raise ValueError(f"sample_rate_hz must be positive, got {sample_rate_hz}")
        nyq = sample_rate_hz / 2
        if not 0 < quake_band_hz < nyq:
            raise ValueError(f"quake_band_hz must be in (0, {nyq}), got {quake_band_hz}")
        lo, hi = velocity_band_hz
        hi = min(2 * hi, 0.45 * sample_rate_hz)
        self.fs = float(sample_rate_hz)
        self._lp = signal.butter(4, quake_band_hz, "lowpass", fs=self.fs, output="sos")
        # Corners at half / twice the band edges keep the DIN band itself flat to a few %.
        self._bp = signal.butter(2, (lo / 2, hi), "bandpass", fs=self.fs, output="sos")
        self._hp = signal.butter(2, lo / 2, "highpass", fs=self.fs, output="sos")
        self.window_n = max(1, round(window_s * self.fs))
        self.settle_n = round(4.0 * self.fs / lo)  # filters ring down from a reset
        self.reset()

    def reset(self) -> None:
        """Forget filter state and window (after a gap or bad data)."""
        self._zlp = np.zeros((self._lp.shape[0], 2))
        self._zbp = np.zeros((self._bp.shape[0], 2))
        self._zhp = np.zeros((self._hp.shape[0], 2))
        self._vel_sum = 0.0
        self._acc_prev = 0.0
        self._seen = 0
        self._quake: deque[np.ndarray] = deque()
        self._vel: deque[np.ndarray] = deque()
        self._held = 0

    def update(self, t_end_s: float, samples: np.ndarray, contiguous: bool = True) -> Level:
        """Feed one block ending at ``t_end_s`` (s). ``contiguous=False`` resets first."""
        x = np.asarray(samples, dtype=np.float64)
        if not contiguous:
            self.reset()
        if not np.all(np.isfinite(x)):
            self.reset()
            return Level(t_end_s, np.nan, np.nan, np.nan, np.nan, np.nan, False)
        quake = sosfilt(self._lp, x, self._zlp)
        band = sosfilt(self._bp, x, self._zbp)
        # Trapezoidal integration to velocity, then a high-pass against integration drift.
        inc = 0.5 * (band + np.concatenate(([self._acc_prev], band[:-1]))) / self.fs
        vel_raw = self._vel_sum + np.cumsum(inc)
        self._vel_sum, self._acc_prev = float(vel_raw[-1]), float(band[-1])
        vel = sosfilt(self._hp, vel_raw, self._zhp)
        self._seen += x.size
        self._push(quake, vel)
        q = np.concatenate(self._quake)
        v = np.concatenate(self._vel)
        i = int(np.argmax(np.abs(v)))
        freq = _half_cycle_freq(v, i, self.fs)
        valid = self._seen >= self.settle_n + self.window_n
        return Level(
            t_s=t_end_s,
            quake_rms_m_s2=float(np.sqrt(np.mean(q * q))),
            quake_peak_m_s2=float(np.max(np.abs(q))),
            ppv_m_s=float(abs(v[i])),
            ppv_freq_hz=freq,
            din_limit_m_s=float(din4150_3_limit_m_s(freq)),
            valid=valid,
        )

    def _push(self, quake: np.ndarray, vel: np.ndarray) -> None:
        self._quake.append(quake)
        self._vel.append(vel)
        self._held += quake.size
        while self._held - self._quake[0].size >= self.window_n:
            self._held -= self._quake.popleft().size
            self._vel.popleft()


def _half_cycle_freq(v: np.ndarray, i: int, fs: float) -> float:
    """Frequency (Hz) of the half cycle around sample ``i`` from its zero crossings.

    With crossings on both sides the half cycle spans them; when the window cuts one side off,
    the crossing-to-peak distance is a quarter period.
    """
    s = np.signbit(v)
    left = np.flatnonzero(s[:i] != s[i])
    right = np.flatnonzero(s[i:] != s[i])
    if left.size and right.size:
        return float(fs / (2.0 * max((i + right[0]) - left[-1], 1)))
    if left.size or right.size:
        quarter = (i - left[-1]) if left.size else right[0]
        return float(fs / (4.0 * max(quarter, 1)))
    return 1.0  # no crossing in the window: the most conservative DIN line
