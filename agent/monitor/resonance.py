"""Resonance from the excitation: pulse rate, frequency ratio, dynamic amplification, lock-in.

Pure numerical core (arrays in, a dataclass out; numba kernels with their state carried between
calls). The input is the excitation the support monitor reconstructs on its grid,
``F = M y'' + R`` (load-cell sum plus the vibrating mass times the acceleration beside the load
cells, ``agent.monitor.residual`` (b); thesis 6.2, Eq 6-3 to 6-7), not the response: a lightly
damped structure rings at its own frequency whatever drives it, so only the force says at what
rate the ore pulses.

1. **Pulse rate from pulse onsets.** Each slip-stick pulse (thesis 3.3, Roberts' plug drop and
   arrest) first unloads the supports and then loads them: the force falls and then rises
   steeply, the arrest being the fastest change of the force. Successive pulses overlap (their
   spacing is a few pulse widths), so the force itself often shows two pulses as one swing; its
   slope separates them. The onset of a pulse is a peak of ``dF/dt`` (the force through a
   second-order low-pass at ``lowpass_hz``, first difference): a maximum above ``+d`` that the
   slope rose to and fell back from by more than ``d`` (``threshold_fraction`` x the slope's
   exponentially weighted RMS, floored at ``noise_factor`` x the slope RMS of the quietest
   second in the last ``noise_memory_s``: the noise of the reconstruction, learnt while the gate
   is shut, whatever the bin's size; offset-free, unlike a level trigger), its time refined by a
   parabola through three samples. The rate is ``1 / median`` of the last ``n_intervals`` onset
   intervals (a missed or doubled pulse moves one interval, not the median), none older than
   ``max_age_s``; NaN before ``min_intervals`` intervals and once no onset came for
   ``stale_periods`` periods (the flow stopped).
2. **Ratio and amplification.** For each mode of natural frequency ``f_n`` and each harmonic
   ``h = 1..harmonics`` of the pulse rate ``f_p``: ``r = h f_p / f_n``; the harmonic nearest
   ``r = 1`` is kept, with the steady-state dynamic amplification of a single-degree-of-freedom
   mode under harmonic forcing (the deformation response factor of Chopra, Dynamics of
   Structures, 3.2; the thesis' Eq 6-7 with constant M, c, k)::

       D(r) = 1 / sqrt((1 - r^2)^2 + (2 zeta r)^2)

3. **Lock-in.** The share of the force's power within ``+-2 zeta f_n``: the force through a
   band-pass resonator centred on the live ``f_n`` (second order, bilinear, coefficients per
   sample as ``f_n`` moves) whose equivalent noise bandwidth is that band, ``4 zeta f_n``
   (resonator damping ``4 zeta / pi``), over the force's own power, both exponentially averaged
   over the resonator's time constant ``1 / (zeta_b omega_n)`` (2.7 s at 2.3 Hz). A flat force
   spectrum gives the band's part of it (4 zeta f_n over the spectrum's width); the jittered
   pulses of an ordinary discharge 0.01-0.12; a pulse train locked on ``f_n`` nearly 1. It rises
   with the resonator's time constant, as the mode itself rings up.

The rule ``resonance`` (agent.monitor.pipeline) judges the lock-in share of each mode while the
nearest pulse harmonic amplifies at least ``bin.resonance_min_amplification``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import signal

# Onset-tracker state (one float64 array, carried between calls).
_S_MS = 0  # exponentially weighted mean square of the slope ((N/s)^2)
_S_SEEK_PEAK = 1  # 1 while looking for the next peak, 0 for the next valley
_S_PREV_X = 2  # previous sample's slope (N/s)
_S_PREV_T = 3  # previous sample's time (s)
_S_EXT = 4  # running extreme of the slope since the last turn (N/s)
_S_COUNT = 5  # onsets in the ring
_S_HEAD = 6  # next ring slot
_S_RATE = 7  # current rate estimate (Hz), NaN none
_S_STARTED = 8  # 1 once a sample was seen
_S_EXT_T = 9  # time of the running maximum (s)
_S_EXT_M1 = 10  # the slope's sample before the running maximum (N/s)
_S_NEXT = 11  # 1: the next sample refines the maximum's time
_S_ACC = 12  # sum of squared slopes in the current noise second
_S_ACC_N = 13  # samples in it
_S_FLOOR = 14  # noise_factor x the quietest second's slope RMS (N/s); inf until one is known
_S_NHEAD = 15  # next slot of the noise ring
_N_S = 16
_MAX_RING = 64


@dataclass(frozen=True)
class ResonanceConfig:
    """Settings of :class:`ResonanceTracker` (SI).

    damping_ratio : modal damping ratio zeta of the modes judged (Table 6-2: 2 %).
    min_slope_n_s : absolute floor of the peak hysteresis d (N/s), 0: none.
    noise_factor, noise_memory_s : d is at least noise_factor x the slope RMS of the quietest
        whole second in the last noise_memory_s (min statistics). 12 puts it above the noise of
        weak 200-250 mm flow on the model bin (seeds 3-4, no test or bench seed; at 6 the 200 mm
        rate came out 23 % high) and a third below typical pulse slopes at full scale.
    threshold_fraction : d / RMS of the slope.
    rms_window_s : time constant of the slope RMS behind d (s).
    lowpass_hz : corner of the low-pass before the slope: above the pulse rates (the vertical
        mode's lock-ins reach about 12 Hz mid-discharge on the model bin), below the lower
        hopper's local mode (35 Hz), whose ringing would add peaks.
    n_intervals, min_intervals : onset intervals the median takes at most / needs at least.
    max_age_s : onsets older than this leave the median (s).
    stale_periods : no onset for this many periods (and at least 1 s): rate NaN.
    min_rate_hz, max_rate_hz : plausible pulse rates (intervals outside are not used).
    harmonics : harmonics of the pulse rate compared with each natural frequency.
    """

    damping_ratio: float = 0.02
    min_slope_n_s: float = 0.0
    noise_factor: float = 12.0
    noise_memory_s: int = 120
    threshold_fraction: float = 0.8
    lowpass_hz: float = 12.0
    rms_window_s: float = 2.0
    n_intervals: int = 6
    min_intervals: int = 3
    max_age_s: float = 8.0
    stale_periods: float = 3.0
    min_rate_hz: float = 0.1
    max_rate_hz: float = 60.0
    harmonics: int = 3

    def __post_init__(self) -> None:
        if not 0 < self.damping_ratio < 1:
            raise ValueError(f"damping_ratio must be in (0, 1), got {self.damping_ratio}")
        if not 2 <= self.n_intervals + 1 <= _MAX_RING:
            raise ValueError(f"n_intervals must be in [1, {_MAX_RING - 1}]")
        if not 1 <= self.min_intervals <= self.n_intervals:
            raise ValueError("min_intervals must be in [1, n_intervals]")
        if self.harmonics < 1:
            raise ValueError("harmonics must be >= 1")
        if not (self.min_slope_n_s >= 0 and 1 <= self.noise_memory_s <= 3600):
            raise ValueError("min_slope_n_s must be >= 0 and noise_memory_s in [1, 3600]")
        for name in ("noise_factor", "threshold_fraction", "lowpass_hz", "rms_window_s",
                     "max_age_s", "stale_periods", "min_rate_hz"):  # fmt: skip
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if not self.max_rate_hz > self.min_rate_hz:
            raise ValueError("max_rate_hz must exceed min_rate_hz")

    @property
    def resonator_damping(self) -> float:
        """Damping ratio of the lock-in resonator: equivalent noise bandwidth pi zeta_b f_n
        equal to the +-2 zeta f_n band."""
        return 4.0 * self.damping_ratio / math.pi


@dataclass
class ResonanceBlock:
    """Per grid sample (n,) and per mode (n_modes, n)."""

    time_s: np.ndarray
    pulse_rate_hz: np.ndarray  # NaN: not pulsing (or not yet known)
    harmonic: np.ndarray  # int, harmonic of the pulse rate nearest each mode (0: no rate)
    ratio: np.ndarray  # r = harmonic x pulse rate / f_n
    amplification: np.ndarray  # D(r)
    lock_in: np.ndarray  # share of the force's power within +-2 zeta f_n


def dynamic_amplification(ratio: np.ndarray | float, damping_ratio: float) -> np.ndarray:
    """``D(r) = 1 / sqrt((1 - r^2)^2 + (2 zeta r)^2)`` (steady-state SDOF, Chopra 3.2)."""
    r = np.asarray(ratio, dtype=np.float64)
    return 1.0 / np.sqrt((1.0 - r * r) ** 2 + (2.0 * damping_ratio * r) ** 2)


def nearest_harmonic(
    pulse_rate_hz: np.ndarray, natural_hz: np.ndarray, harmonics: int
) -> tuple[np.ndarray, np.ndarray]:
    """Harmonic ``h`` in 1..harmonics of the pulse rate nearest each natural frequency (in
    ``|ln r|``, so r = 0.5 and r = 2 are equally far), and ``r = h f_p / f_n``. Shapes
    broadcast (rate (n,), f_n (m, n)); h = 0 and r NaN where either is not finite."""
    fp = np.asarray(pulse_rate_hz, dtype=np.float64)
    fn = np.asarray(natural_hz, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        r1 = fp / fn
        h = np.clip(np.rint(1.0 / r1), 1, harmonics)
        # rint of 1/r1 is nearest on a linear scale; compare with the next one up in ln r
        up = np.minimum(h + 1, harmonics)
        better = np.abs(np.log(up * r1)) < np.abs(np.log(h * r1))
        h = np.where(better, up, h)
    ok = np.isfinite(r1) & (r1 > 0)
    return np.where(ok, h, 0).astype(np.int64), np.where(ok, h * r1, np.nan)


@njit(cache=True)
def _onset_kernel(t, x, a_ms, frac, floor, noise, n_sec, nfac, ring, st, n_int, min_int, max_age,
                  stale, fmin, fmax, out):  # fmt: skip
    nring = ring.shape[0]
    for i in range(x.shape[0]):
        ti = t[i]
        xi = x[i]
        if not np.isfinite(xi):
            out[i] = st[_S_RATE]
            continue
        if st[_S_STARTED] == 0.0:
            st[_S_STARTED] = 1.0
            st[_S_MS] = xi * xi
            st[_S_EXT] = xi
            st[_S_EXT_T] = ti
            st[_S_PREV_X] = xi
            st[_S_PREV_T] = ti
        # min statistics of the noise: per whole second, the quietest in the ring
        st[_S_ACC] += xi * xi
        st[_S_ACC_N] += 1.0
        if st[_S_ACC_N] >= n_sec:
            noise[int(st[_S_NHEAD])] = st[_S_ACC] / st[_S_ACC_N]
            st[_S_NHEAD] = (st[_S_NHEAD] + 1.0) % noise.shape[0]
            st[_S_ACC] = 0.0
            st[_S_ACC_N] = 0.0
            st[_S_FLOOR] = nfac * math.sqrt(np.nanmin(noise))
        d = max(frac * math.sqrt(st[_S_MS]), floor, st[_S_FLOOR])
        if st[_S_NEXT] == 1.0:
            # the sample after the running maximum: parabolic vertex through the three
            st[_S_NEXT] = 0.0
            den = st[_S_EXT_M1] - 2.0 * st[_S_EXT] + xi
            off = 0.5 * (st[_S_EXT_M1] - xi) / den if den < 0.0 else 0.0
            st[_S_EXT_T] += max(-0.5, min(0.5, off)) * (ti - st[_S_PREV_T])
        if st[_S_SEEK_PEAK] == 1.0:
            if xi > st[_S_EXT]:
                st[_S_EXT] = xi
                st[_S_EXT_T] = ti
                st[_S_EXT_M1] = st[_S_PREV_X]
                st[_S_NEXT] = 1.0
            elif xi < st[_S_EXT] - d:
                # a turn: the slope rose by more than d and fell back by more than d; a pulse
                # only if the force rose at least d fast (between isolated pulses the slope
                # climbs from the last pulse's negative lobe back to zero, not above)
                st[_S_SEEK_PEAK] = 0.0
                st[_S_NEXT] = 0.0
                if st[_S_EXT] <= 0.3 * d:
                    st[_S_EXT] = xi
                    st[_S_MS] = (1.0 - a_ms) * st[_S_MS] + a_ms * xi * xi
                    st[_S_PREV_X] = xi
                    st[_S_PREV_T] = ti
                    out[i] = st[_S_RATE]
                    continue
                ring[int(st[_S_HEAD])] = st[_S_EXT_T]
                st[_S_HEAD] = (st[_S_HEAD] + 1.0) % nring
                st[_S_COUNT] = min(st[_S_COUNT] + 1.0, nring)
                st[_S_EXT] = xi
                cnt = int(st[_S_COUNT])
                head = int(st[_S_HEAD])
                newest = ring[(head - 1) % nring]
                iv = np.empty(n_int)
                k = 0
                for j in range(1, min(cnt, n_int + 1)):
                    a = ring[(head - j) % nring]
                    b = ring[(head - j - 1) % nring]
                    if newest - b > max_age:
                        break
                    dt = a - b
                    if 1.0 / fmax <= dt <= 1.0 / fmin:
                        iv[k] = dt
                        k += 1
                st[_S_RATE] = 1.0 / np.median(iv[:k]) if k >= min_int else np.nan
        else:
            if xi < st[_S_EXT]:
                st[_S_EXT] = xi
            elif xi > st[_S_EXT] + d:
                st[_S_SEEK_PEAK] = 1.0
                st[_S_EXT] = xi
                st[_S_EXT_T] = ti
                st[_S_EXT_M1] = st[_S_PREV_X]
                st[_S_NEXT] = 1.0
        st[_S_MS] = (1.0 - a_ms) * st[_S_MS] + a_ms * xi * xi
        st[_S_PREV_X] = xi
        st[_S_PREV_T] = ti
        rate = st[_S_RATE]
        if rate == rate and st[_S_COUNT] > 0.0:
            last = ring[(int(st[_S_HEAD]) - 1) % nring]
            if ti - last > max(stale / rate, 1.0):
                st[_S_RATE] = np.nan
                st[_S_COUNT] = 0.0
        out[i] = st[_S_RATE]


@njit(cache=True)
def _slope_kernel(x, sos, zs, rate_hz, out):
    """dF/dt (N/s) of ``x`` through one second-order section ``sos`` (b0 b1 b2 1 a1 a2,
    transposed direct form II), first difference at the later sample. zs = (z1, z2, last
    filtered value); a NaN sample gives NaN and leaves the state as it was."""
    b0, b1, b2, a1, a2 = sos[0], sos[1], sos[2], sos[4], sos[5]
    z1, z2, last = zs[0], zs[1], zs[2]
    for i in range(x.shape[0]):
        xi = x[i]
        if not np.isfinite(xi):
            out[i] = np.nan
            continue
        y = b0 * xi + z1
        z1 = b1 * xi - a1 * y + z2
        z2 = b2 * xi - a2 * y
        out[i] = (y - last) * rate_hz
        last = y
    zs[0], zs[1], zs[2] = z1, z2, last


@njit(cache=True)
def _ratio_kernel(rate, fn, harmonics, zeta, h_out, r_out, d_out):
    """Per sample and mode: the harmonic nearest the mode in |ln r|, r, D(r) (the scalar form
    of :func:`nearest_harmonic` and :func:`dynamic_amplification`)."""
    for m in range(fn.shape[0]):
        for i in range(rate.shape[0]):
            r1 = rate[i] / fn[m, i]
            if not (np.isfinite(r1) and r1 > 0.0):
                h_out[m, i] = 0
                r_out[m, i] = np.nan
                d_out[m, i] = np.nan
                continue
            best, gap = 1, abs(math.log(r1))
            for h in range(2, harmonics + 1):
                g = abs(math.log(h * r1))
                if g < gap:
                    best, gap = h, g
            r = best * r1
            h_out[m, i] = best
            r_out[m, i] = r
            d_out[m, i] = 1.0 / math.sqrt((1.0 - r * r) ** 2 + (2.0 * zeta * r) ** 2)


@njit(cache=True)
def _lockin_kernel(x, fn, dt, zb, st, out):
    """Per mode m: band power / total power, both EW-averaged over 1 / (zb omega).

    st[m] = (x1, x2, y1, y2, band ms, total ms) of the resonator (direct form I: its state is
    the signal itself, which stays valid while the coefficients move with f_n)."""
    m_modes = fn.shape[0]
    for m in range(m_modes):
        x1, x2, y1, y2, pb, pt = st[m, 0], st[m, 1], st[m, 2], st[m, 3], st[m, 4], st[m, 5]
        for i in range(x.shape[0]):
            xi = x[i]
            f = fn[m, i]
            if not (np.isfinite(xi) and np.isfinite(f) and f > 0.0 and f * dt < 0.45):
                out[m, i] = np.nan
                continue
            w0 = 2.0 * math.pi * f * dt
            alpha = math.sin(w0) * zb  # sin(w0) / (2 Q), Q = 1 / (2 zb)
            a0 = 1.0 + alpha
            y = (alpha * xi - alpha * x2 + 2.0 * math.cos(w0) * y1 - (1.0 - alpha) * y2) / a0
            x2, x1 = x1, xi
            y2, y1 = y1, y
            a = min(1.0, zb * 2.0 * math.pi * f * dt)
            pb = (1.0 - a) * pb + a * y * y
            pt = (1.0 - a) * pt + a * xi * xi
            out[m, i] = pb / pt if pt > 0.0 else np.nan
        st[m, 0], st[m, 1], st[m, 2], st[m, 3], st[m, 4], st[m, 5] = x1, x2, y1, y2, pb, pt


class ResonanceTracker:
    """Streaming pulse rate, ratios, amplification and lock-in on the monitor's grid.

    ``update(time_s, force_n, natural_hz)``: grid times (n,) s, the reconstructed excitation
    (n,) N (band-filtered, mean free), the natural frequency of each mode (n_modes, n) Hz.
    Samples must be contiguous across calls (``restart()`` after a break). The noise is learnt
    from the quiet seconds it has seen: until one (a shut gate) was seen, no pulse rate.
    """

    def __init__(self, config: ResonanceConfig, rate_hz: float, n_modes: int) -> None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be positive")
        self.cfg = config
        self.rate_hz = float(rate_hz)
        self.n_modes = int(n_modes)
        self._a_ms = min(1.0, 1.0 / (config.rms_window_s * self.rate_hz))
        self._ring = np.full(config.n_intervals + 1, np.nan)
        self._st = np.zeros(_N_S)
        self._st[_S_FLOOR] = np.inf
        self._noise = np.full(int(config.noise_memory_s), np.nan)
        self._n_sec = max(1, round(self.rate_hz))
        self._st[_S_RATE] = np.nan
        self._lock = np.zeros((self.n_modes, 6))
        if not config.lowpass_hz < 0.5 * self.rate_hz:
            raise ValueError(f"lowpass_hz must be below half the rate ({self.rate_hz} Hz)")
        self._sos = signal.butter(2, config.lowpass_hz, fs=self.rate_hz, output="sos")[0]
        self._zs = np.array([0.0, 0.0, np.nan])  # low-pass state, last low-passed force (N)

    def restart(self) -> None:
        """Forget the signal after a break in it (filters, onsets, lock-in), but keep the noise
        learnt so far, so that a restart mid-discharge can still tell pulses from noise."""
        noise, floor = self._noise.copy(), self._st[_S_FLOOR]
        self.__init__(self.cfg, self.rate_hz, self.n_modes)
        self._noise[:], self._st[_S_FLOOR] = noise, floor

    def update(
        self, time_s: np.ndarray, force_n: np.ndarray, natural_hz: np.ndarray
    ) -> ResonanceBlock:
        c = self.cfg
        t = np.ascontiguousarray(time_s, dtype=np.float64)
        x = np.ascontiguousarray(force_n, dtype=np.float64)
        fn = np.asarray(natural_hz, dtype=np.float64)
        if fn.shape != (self.n_modes, x.size):
            fn = np.broadcast_to(fn, (self.n_modes, x.size))
        fn = np.ascontiguousarray(fn)
        if t.shape != x.shape or x.ndim != 1:
            raise ValueError("time_s and force_n must be (n,) alike")
        if x.size == 0:
            e = np.empty((self.n_modes, 0))
            return ResonanceBlock(t, x.copy(), e.astype(np.int64), e, e.copy(), e.copy())
        slope = np.empty_like(x)
        _slope_kernel(x, self._sos, self._zs, self.rate_hz, slope)
        rate = np.empty_like(x)
        _onset_kernel(t, slope, self._a_ms, c.threshold_fraction, c.min_slope_n_s, self._noise,
                      self._n_sec, c.noise_factor, self._ring,
                      self._st, c.n_intervals, c.min_intervals, c.max_age_s, c.stale_periods,
                      c.min_rate_hz, c.max_rate_hz, rate)  # fmt: skip
        lock = np.empty_like(fn)
        _lockin_kernel(x, fn, 1.0 / self.rate_hz, c.resonator_damping, self._lock, lock)
        h = np.empty(fn.shape, dtype=np.int64)
        r, amp = np.empty_like(fn), np.empty_like(fn)
        _ratio_kernel(rate, fn, c.harmonics, c.damping_ratio, h, r, amp)
        return ResonanceBlock(time_s=t, pulse_rate_hz=rate, harmonic=h, ratio=r,
                              amplification=amp, lock_in=lock)  # fmt: skip
