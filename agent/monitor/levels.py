"""Streaming vibration levels of one accelerometer channel: quake band and DIN 4150-3 velocity.

Per block (a DAQ read, typically 0.1 s) :class:`LevelTracker` returns

* the RMS and peak of the acceleration in the quake band (low-pass, default below 3 Hz: the
  thesis finds most of the silo-quake energy below 2 Hz, 5.3) over a short sliding window, which
  is what reacts within a second of a quake's onset;
* the peak particle velocity (PPV) of the band 1-80 Hz over the same window, with the frequency of
  its largest half cycle, and the DIN 4150-3 (1999) guideline value for short-term vibration of
  industrial buildings (Table 1, line 1) for the part of the structure the channel is on (its
  foundation: frequency-dependent; the structure above it: horizontal or vertical, one value at
  every frequency), so the rule can compare the two.

Filters keep their state across blocks and are reset on a gap or a non-finite sample, like ObsPy's
``RtTrace``: samples across a gap are never mixed. Filtering is a numba second-order-section
kernel with carried state (``agent.monitor.sosfilt``), no per-sample Python.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import signal

from agent.monitor.sosfilt import _sosfilt

# DIN 4150-3:1999 Table 1, line 1 (commercial/industrial buildings), short-term vibration.
# At the foundation (every component): (frequency Hz, guideline peak velocity m/s), linear in
# between, constant outside. Our reading of why it is lower below 10 Hz than higher up: the
# foundation is where vibration enters the structure, before the structure's own response
# amplifies it.
DIN4150_3_LINE1 = ((1.0, 0.020), (10.0, 0.020), (50.0, 0.040), (100.0, 0.050))
# Table 1, line 1, last column: horizontal vibration at the structure's highest floor level, at
# every frequency. It judges the sway of the structure itself.
DIN4150_3_LINE1_TOP_HORIZONTAL_M_S = 0.040
# Vertical vibration of floors (DIN 4150-3:1999, short-term vibration of floor slabs, which
# carry their load in bending like the frame's beams under the bin): below 20 mm/s it is not
# expected to reduce their serviceability.
DIN4150_3_FLOOR_VERTICAL_M_S = 0.020
# The parts of DIN 4150-3 a channel can be judged by (agent.monitor.config.ChannelConfig
# .din4150_part says which applies to a sensor).
DIN4150_PARTS = ("foundation", "structure_horizontal", "structure_vertical")


def din4150_3_limit_m_s(
    freq_hz: float | np.ndarray, part: str = "foundation"
) -> float | np.ndarray:
    """DIN 4150-3 line 1 guideline value (m/s) at the dominant frequency ``freq_hz`` for a
    sensor on ``part`` (one of ``DIN4150_PARTS``)."""
    if part == "foundation":
        f, v = zip(*DIN4150_3_LINE1, strict=True)
        return np.interp(freq_hz, f, v)
    if part == "structure_horizontal":
        value = DIN4150_3_LINE1_TOP_HORIZONTAL_M_S
    elif part == "structure_vertical":
        value = DIN4150_3_FLOOR_VERTICAL_M_S
    else:
        raise ValueError(f"unknown DIN 4150-3 part {part!r} (known: {', '.join(DIN4150_PARTS)})")
    return np.full_like(np.asarray(freq_hz, dtype=np.float64), value)[()]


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
    din_part : the part of the structure the sensor is on, which sets the guideline value
        (``DIN4150_PARTS``; default the foundation's frequency-dependent values)
    bank : a :class:`LevelBank` of trackers of the same rate, band and window to join (default:
        a bank of its own)
    """

    def __init__(
        self,
        sample_rate_hz: float,
        quake_band_hz: float = 3.0,
        window_s: float = 1.0,
        velocity_band_hz: tuple[float, float] = (1.0, 80.0),
        din_part: str = "foundation",
        bank: LevelBank | None = None,
    ) -> None:
        if not sample_rate_hz > 0:
            raise ValueError(f"sample_rate_hz must be positive, got {sample_rate_hz}")
        nyq = sample_rate_hz / 2
        if not 0 < quake_band_hz < nyq:
            raise ValueError(f"quake_band_hz must be in (0, {nyq}), got {quake_band_hz}")
        if din_part not in DIN4150_PARTS:
            raise ValueError(f"din_part must be one of {DIN4150_PARTS}, got {din_part!r}")
        self.din_part = din_part
        lo, hi = velocity_band_hz
        hi = min(2 * hi, 0.45 * sample_rate_hz)
        self.fs = float(sample_rate_hz)
        self._lp = signal.butter(4, quake_band_hz, "lowpass", fs=self.fs, output="sos")
        # Corners at half / twice the band edges keep the DIN band itself flat to a few %.
        self._bp = signal.butter(2, (lo / 2, hi), "bandpass", fs=self.fs, output="sos")
        self._hp = signal.butter(2, lo / 2, "highpass", fs=self.fs, output="sos")
        self.window_n = max(1, round(window_s * self.fs))
        self.settle_n = round(4.0 * self.fs / lo)  # filters ring down from a reset
        # DIN limit per half-cycle span (samples): the span is a whole or half number below
        # 4 windows, so the few values met are kept rather than interpolated every block.
        self._din_by_span: dict[float, float] = {}
        # The filter states and rings are one row of a bank (LevelBank) that trackers of the
        # same filters share, so that update_many feeds them all in one kernel call.
        if bank is None:
            bank = LevelBank(self)
        elif not bank.fits(self):
            raise ValueError("the bank holds trackers of another rate, band or window")
        self._bank = bank
        self._row = bank.add()
        self.reset()

    def reset(self) -> None:
        """Forget filter state and window (after a gap or bad data)."""
        self._bank.clear(self._row)
        self._pos = 0  # next write position in the rings
        self._seen = 0

    def update(self, t_end_s: float, samples: np.ndarray, contiguous: bool = True) -> Level:
        """Feed one block ending at ``t_end_s`` (s). ``contiguous=False`` resets first."""
        return update_many([self], [t_end_s], [samples], [contiguous])[0]

    def _level(self, t_end_s: float, n: int, rms: float, q_peak: float, ppv: float,
               span: float) -> Level:  # fmt: skip
        """The level from the kernel's figures of an ``n``-sample block (span -1: a
        non-finite sample, which the kernel left untouched)."""
        if span < 0:
            self.reset()
            return Level(t_end_s, np.nan, np.nan, np.nan, np.nan, np.nan, False)
        self._seen += n
        self._pos = (self._pos + n) % self.window_n
        freq = self.fs / span if span > 0 else 1.0  # no crossing: the most conservative DIN line
        din = self._din_by_span.get(span)
        if din is None:
            din = self._din_by_span[span] = _din_limit(freq, self.din_part)
        return Level(
            t_s=t_end_s,
            quake_rms_m_s2=rms,
            quake_peak_m_s2=q_peak,
            ppv_m_s=ppv,
            ppv_freq_hz=freq,
            din_limit_m_s=din,
            valid=self._seen >= self.settle_n + self.window_n,
        )


class LevelBank:
    """Filter states and rings of the trackers of one rate, band and window, one row each,
    so that the blocks of one read of all of them go through one kernel call
    (:func:`update_many`) rather than one call per channel. Grows as trackers join (the rows
    are copied; a tracker keeps its row number)."""

    def __init__(self, like: LevelTracker) -> None:
        self.lp, self.bp, self.hp = like._lp, like._bp, like._hp
        self.window_n = like.window_n
        self.dt = 1.0 / like.fs
        self.n = 0
        self._alloc(1)

    def fits(self, tracker: LevelTracker) -> bool:
        return (
            tracker.window_n == self.window_n
            and 1.0 / tracker.fs == self.dt
            and all(np.array_equal(a, b) for a, b in ((tracker._lp, self.lp),
                    (tracker._bp, self.bp), (tracker._hp, self.hp)))
        )  # fmt: skip

    def _alloc(self, rows: int) -> None:
        old = getattr(self, "zlp", None)
        shapes = {"zlp": (self.lp.shape[0], 2), "zbp": (self.bp.shape[0], 2),
                  "zhp": (self.hp.shape[0], 2), "state": (2,), "qring": (self.window_n,),
                  "vring": (self.window_n,)}  # fmt: skip
        for name, shape in shapes.items():
            grown = np.zeros((rows, *shape))
            if old is not None:
                grown[: self.n] = getattr(self, name)[: self.n]
            setattr(self, name, grown)

    def add(self) -> int:
        if self.n == self.zlp.shape[0]:
            self._alloc(2 * self.n)
        self.n += 1
        return self.n - 1

    def clear(self, row: int) -> None:
        for a in (self.zlp, self.zbp, self.zhp, self.state, self.qring, self.vring):
            a[row] = 0.0


def update_many(
    trackers: list[LevelTracker],
    t_end_s: list[float],
    samples: list[np.ndarray],
    contiguous: list[bool],
) -> list[Level]:
    """:meth:`LevelTracker.update` of each tracker with its block, the same levels bit for
    bit; trackers of one bank with blocks of one length (one read of a set of channels) in one
    kernel call. A tracker may appear more than once: its blocks are fed in order."""
    out: list[Level | None] = [None] * len(trackers)
    for batch in bank_batches(trackers, samples):
        bank, n = trackers[batch[0]]._bank, len(samples[batch[0]])
        x = np.empty((len(batch), n))
        pos = np.empty(len(batch), dtype=np.int64)
        filled = np.empty(len(batch), dtype=np.int64)
        row = np.empty(len(batch), dtype=np.int64)
        for k, i in enumerate(batch):
            tr = trackers[i]
            if not contiguous[i]:
                tr.reset()
            x[k] = samples[i]
            row[k], pos[k] = tr._row, tr._pos
            filled[k] = min(tr._seen + n, tr.window_n)
        figures = _level_kernel_many(
            x, row, bank.lp, bank.zlp, bank.bp, bank.zbp, bank.hp, bank.zhp, bank.state,
            bank.qring, bank.vring, pos, filled, bank.dt,
        ).tolist()  # fmt: skip
        for i, f in zip(batch, figures, strict=True):
            out[i] = trackers[i]._level(t_end_s[i], n, *f)
    return out


def bank_batches(trackers: list, samples: list[np.ndarray]) -> Iterator[list[int]]:
    """Indices of ``trackers`` (each with a ``_bank``) in runs for one kernel call each: the
    longest run from the first one left that shares its bank and block length and holds each
    tracker once, so that a tracker's blocks are fed in order."""
    todo = list(range(len(trackers)))
    while todo:
        bank, n = trackers[todo[0]]._bank, len(samples[todo[0]])
        ids: set[int] = set()
        k = 0
        while k < len(todo):
            tr = trackers[todo[k]]
            if tr._bank is not bank or len(samples[todo[k]]) != n or id(tr) in ids:
                break
            ids.add(id(tr))
            k += 1
        yield todo[:k]
        todo = todo[k:]


@njit(cache=True, nogil=True)
def _level_kernel_many(x, row, lp, zlp, bp, zbp, hp, zhp, state, qring, vring, pos, filled, dt):
    """:func:`_level_kernel` of each block ``x[k]`` on the bank's row ``row[k]``; returns
    (k, 4): quake RMS, quake peak, peak |velocity|, span."""
    out = np.empty((x.shape[0], 4))
    for k in range(x.shape[0]):
        r = row[k]
        rms, q_peak, ppv, span = _level_kernel(
            x[k], lp, zlp[r], bp, zbp[r], hp, zhp[r], state[r], qring[r], vring[r], pos[k],
            filled[k], dt,
        )  # fmt: skip
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = rms, q_peak, ppv, span
    return out


@functools.lru_cache(maxsize=8192)
def _din_limit(freq_hz: float, part: str) -> float:
    """:func:`din4150_3_limit_m_s` of one frequency, kept across the channels: each meets
    the same few half-cycle spans (and so frequencies) block after block."""
    return float(din4150_3_limit_m_s(freq_hz, part))


@njit(cache=True, nogil=True)
def _level_kernel(x, lp, zlp, bp, zbp, hp, zhp, state, qring, vring, pos, filled, dt):
    """Filters, velocity integration, ring update and window statistics of one block.

    Returns (quake RMS, quake peak, peak |velocity|, samples per cycle of the peak's half cycle:
    twice the zero-crossing span, or four times the crossing-to-peak distance when the window
    cuts one side off; 0 when there is no crossing), or span -1 with no state changed when
    ``x`` holds a non-finite sample.
    """
    for k in range(x.shape[0]):
        if not np.isfinite(x[k]):
            return np.nan, np.nan, np.nan, -1.0
    quake = _sosfilt(lp, x, zlp)
    band = _sosfilt(bp, x, zbp)
    vel_raw = np.empty_like(band)
    acc = state[0]
    prev = state[1]
    for k in range(band.shape[0]):  # trapezoidal rule, then a high-pass against drift
        acc += 0.5 * (band[k] + prev) * dt
        prev = band[k]
        vel_raw[k] = acc
    state[0] = acc
    state[1] = prev
    vel = _sosfilt(hp, vel_raw, zhp)
    m = qring.shape[0]
    p = pos
    # ring indices stepped and wrapped by hand: an integer modulo per sample was most of
    # this kernel's time on a 0.2 s window
    for k in range(x.shape[0]):
        qring[p] = quake[k]
        vring[p] = vel[k]
        p += 1
        if p == m:
            p = 0
    # p is now the oldest sample of a full ring; only the newest `filled` samples are data.
    oldest = (p - filled) % m
    ss = 0.0
    q_peak = 0.0
    v_peak = -1.0
    i_peak = 0
    r = oldest
    for j in range(filled):
        ss += qring[r] * qring[r]
        a = abs(qring[r])
        if a > q_peak:
            q_peak = a
        b = abs(vring[r])
        if b > v_peak:
            v_peak = b
            i_peak = j
        r += 1
        if r == m:
            r = 0
    sign = vring[(oldest + i_peak) % m] < 0.0
    left = -1
    for j in range(i_peak - 1, -1, -1):
        if (vring[(oldest + j) % m] < 0.0) != sign:
            left = j
            break
    right = -1
    for j in range(i_peak + 1, filled):
        if (vring[(oldest + j) % m] < 0.0) != sign:
            right = j
            break
    if left >= 0 and right >= 0:
        span = 2.0 * max(right - left, 1)
    elif left >= 0:
        span = 4.0 * max(i_peak - left, 1)
    elif right >= 0:
        span = 4.0 * max(right - i_peak, 1)
    else:
        span = 0.0
    return np.sqrt(ss / filled), q_peak, v_peak, span
