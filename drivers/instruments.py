"""Sensor and DAQ chain models: stateful, chunk-independent, per-channel random streams.

Accelerometer chain (PCB 393B04 on an NI-9234, thesis App. A and 4.4):

    physical a -> sensor high-pass (first order, ~0.02 Hz: discharge time constant)
               -> + sensor noise (white, ~3e-5 m/s^2 RMS broadband)
               -> sensor range +-49 m/s^2 (clip, SATURATED)
               -> x sensitivity 0.102 V/(m/s^2)
               -> NI-9234 AC coupling (first order, 0.5 Hz -3 dB)
               -> ADC +-5 V (clip, SATURATED), 24-bit quantisation
               -> / sensitivity -> m/s^2

Load cells (HBM RSCC3/5T on an MX840A): force x (1 + gain error) + zero offset + white noise,
OVER_RANGE beyond the rated force, clipped and SATURATED beyond the safe load (1.5 x rated).
Tray (AGX-1 weighing beams): mass + noise, rounded to the display division, OVER_RANGE beyond
capacity. Sensor faults (saturate, dropout, flat, drift) are applied last.

The first-order high-pass stages are bilinear (pre-warped) discretisations of s / (s + w_c),
carried sample by sample in numba with their state kept between chunks, so any chunking gives
bit-identical output. Noise comes from one PCG64 stream per channel (keyed by its id).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drivers.constants import GRAVITY_M_S2 as G
from drivers.discharge import stream_rng
from drivers.scenarios import Instruments, SensorFault
from drivers.wire import OVER_RANGE, SATURATED, SENSOR_FAULT


def highpass_coefficients(corner_hz: float, rate_hz: float) -> tuple[float, float]:
    """(b, a) of y[n] = b (x[n] - x[n-1]) + a y[n-1], the bilinear first-order high-pass."""
    if not (0.0 < corner_hz < rate_hz / 2.0):
        raise ValueError(f"high-pass corner {corner_hz} Hz must be in (0, {rate_hz / 2} Hz)")
    w = math.tan(math.pi * corner_hz / rate_hz)
    a = (1.0 - w) / (1.0 + w)
    return (1.0 + a) / 2.0, a


@njit(cache=True)
def _highpass_kernel(x, b, a, state):
    """In place over columns of x (n, c); state (c, 2) = (x_prev, y_prev) per column."""
    n, c = x.shape
    for j in range(c):
        xp = state[j, 0]
        yp = state[j, 1]
        for i in range(n):
            xi = x[i, j]
            yi = b * (xi - xp) + a * yp
            x[i, j] = yi
            xp = xi
            yp = yi
        state[j, 0] = xp
        state[j, 1] = yp


class HighPass:
    """Stateful first-order high-pass over ``n_channels`` columns (state carried by chunk)."""

    def __init__(self, corner_hz: float, rate_hz: float, n_channels: int) -> None:
        self.corner_hz = float(corner_hz)
        self.b, self.a = highpass_coefficients(corner_hz, rate_hz)
        self.state = np.zeros((n_channels, 2))

    def process(self, x: np.ndarray) -> np.ndarray:
        """Filtered copy of x (n, n_channels)."""
        y = np.array(x, dtype=np.float64, order="C", copy=True)
        if y.ndim != 2 or y.shape[1] != self.state.shape[0]:
            raise ValueError(f"expected shape (n, {self.state.shape[0]}), got {y.shape}")
        if y.shape[0]:
            _highpass_kernel(y, self.b, self.a, self.state)
        return y

    def gain(self, freq_hz: np.ndarray | float, rate_hz: float) -> np.ndarray:
        """|H| of the discrete filter at ``freq_hz`` (for checks and documentation)."""
        z = np.exp(1j * 2 * np.pi * np.asarray(freq_hz) / rate_hz)
        return np.abs(self.b * (1 - 1 / z) / (1 - self.a / z))


def quantize(volts: np.ndarray, full_scale_v: float, bits: int) -> tuple[np.ndarray, np.ndarray]:
    """Bipolar ADC over +-full_scale_v with 2^bits codes: (quantised volts, clipped mask)."""
    lsb = 2.0 * full_scale_v / 2.0**bits
    code = np.rint(volts / lsb)
    lo, hi = -(2.0 ** (bits - 1)), 2.0 ** (bits - 1) - 1.0
    clipped = (code < lo) | (code > hi)
    return np.clip(code, lo, hi) * lsb, clipped


class AccelChain:
    """PCB 393B04 + NI-9234 chain for a set of accelerometer channels at one rate."""

    def __init__(self, channel_ids: list[str], rate_hz: float, ins: Instruments, seed: int) -> None:
        self.channel_ids = list(channel_ids)
        n = len(self.channel_ids)
        self.ins = ins
        self.sensor_hp = HighPass(ins.accel_sensor_highpass_hz, rate_hz, n)
        self.daq_hp = HighPass(ins.daq_highpass_hz, rate_hz, n)
        self._rngs = [stream_rng(seed, f"noise:{c}") for c in self.channel_ids]

    def process(self, accel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Physical accelerations (n, c) in m/s^2 -> (measured m/s^2, uint8 flags)."""
        ins = self.ins
        n = accel.shape[0]
        x = self.sensor_hp.process(accel)
        noise = np.empty_like(x)
        for j, rng in enumerate(self._rngs):
            noise[:, j] = rng.standard_normal(n)
        x += ins.accel_noise_rms_m_s2 * noise
        flags = np.zeros(x.shape, dtype=np.uint8)
        rng_lim = ins.accel_range_m_s2
        sat = np.abs(x) > rng_lim
        x = np.clip(x, -rng_lim, rng_lim)
        v = self.daq_hp.process(x * ins.accel_sensitivity_v_per_m_s2)
        vq, clipped = quantize(v, ins.adc_range_v, ins.adc_bits)
        flags[sat | clipped] |= SATURATED
        return vq / ins.accel_sensitivity_v_per_m_s2, flags


class LoadCellChain:
    """Load cells on the MX840A: gain error, zero offset, noise, over-range flags (N)."""

    def __init__(self, channel_ids: list[str], ins: Instruments, seed: int) -> None:
        self.channel_ids = list(channel_ids)
        self.ins = ins
        self.rated_n = ins.lc_rated_kg * G
        cal = [stream_rng(seed, f"calibration:{c}").standard_normal(2) for c in channel_ids]
        self.gain_error = np.array([c[0] * ins.lc_gain_std for c in cal])
        self.offset_n = np.array([c[1] * ins.lc_offset_fraction * self.rated_n for c in cal])
        self._rngs = [stream_rng(seed, f"noise:{c}") for c in self.channel_ids]

    def process(self, force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True forces (n, c) in N -> (measured N, uint8 flags)."""
        n = force.shape[0]
        noise = np.empty_like(force)
        for j, rng in enumerate(self._rngs):
            noise[:, j] = rng.standard_normal(n)
        y = force * (1.0 + self.gain_error) + self.offset_n
        y = y + self.ins.lc_noise_fraction * self.rated_n * noise
        flags = np.zeros(y.shape, dtype=np.uint8)
        flags[np.abs(y) > self.rated_n] |= OVER_RANGE
        lim = self.ins.lc_safe_fraction * self.rated_n
        sat = np.abs(y) > lim
        flags[sat] |= SATURATED
        return np.clip(y, -lim, lim), flags


class TrayChain:
    """Tray weighing beams: mass (kg) + noise, rounded to the display division."""

    def __init__(self, ins: Instruments, seed: int) -> None:
        self.ins = ins
        self._rng = stream_rng(seed, "noise:TRAY")

    def process(self, mass_kg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ins = self.ins
        y = mass_kg + ins.tray_noise_kg * self._rng.standard_normal(mass_kg.shape[0])
        y = np.rint(y / ins.tray_resolution_kg) * ins.tray_resolution_kg
        flags = np.zeros(y.shape, dtype=np.uint8)
        flags[(y > ins.tray_capacity_kg) | (y < -0.01 * ins.tray_capacity_kg)] |= OVER_RANGE
        return y, flags


class FaultInjector:
    """Applies :class:`~drivers.scenarios.SensorFault` s to one channel, chunk by chunk."""

    def __init__(self, faults: list[SensorFault], range_max: float) -> None:
        self.faults = list(faults)
        self.range_max = float(range_max)
        self._held: dict[int, float] = {}

    def apply(self, t: np.ndarray, samples: np.ndarray, flags: np.ndarray) -> None:
        """In place on ``samples`` (n,) and ``flags`` (n,) at sample times ``t`` (s)."""
        for k, f in enumerate(self.faults):
            end = math.inf if f.t_end_s is None else f.t_end_s
            m = (t >= f.t_start_s) & (t < end)
            if not m.any():
                continue
            if f.kind == "dropout":
                samples[m] = np.nan
                flags[m] |= SENSOR_FAULT
            elif f.kind == "saturate":
                samples[m] = self.range_max
                flags[m] |= SATURATED
            elif f.kind == "flat":
                if k not in self._held:
                    self._held[k] = float(samples[np.argmax(m)])
                samples[m] = self._held[k]
            elif f.kind == "drift":
                samples[m] += f.value * (t[m] - f.t_start_s)


@njit(cache=True)
def _lowpass_kernel(x, alpha, state):
    """In place y[n] = alpha y[n-1] + (1 - alpha) x[n] over columns of x (n, c); state (c,)."""
    n, c = x.shape
    for j in range(c):
        yp = state[j]
        for i in range(n):
            yp = alpha * yp + (1.0 - alpha) * x[i, j]
            x[i, j] = yp
        state[j] = yp
