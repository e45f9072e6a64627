"""Drift-free motion from accelerometers, with the AC-coupling of the channel undone in band.

The NI-9234 is AC coupled and the PCB 393B04 is an ICP sensor with its own discharge time
constant (DOMAIN.md, thesis 4.4 and App. A): each is a first-order high-pass ``s / (s + w_c)``
whose corner the driver reports (``highpass_corners_hz``). The thesis integrated denoised
accelerations "by the fundamentals of calculus" (4.5, Eq 4-1/4-2), which drifts without a
high-pass. Here every quantity leaves through one analogue prototype, discretised by the bilinear
transform and run as second-order sections with carried state (streaming):

    acc  = A_m(s) * prod_i (s + w_i)/s * B(s)
    vel  = acc / s
    disp = acc / s^2
    B(s) = Butterworth high-pass (order n_hp, corner band_lo_hz) * Butterworth low-pass
           (order n_lp, corner band_hi_hz)

``prod (s + w_i)/s`` is the exact inverse of the instrument high-passes; the band high-pass has
``n_hp >= n_instr + 3`` zeros at the origin, so the combined filters have no pole at DC: a constant
offset in the measured acceleration gives no velocity or displacement (drift-free), and the
response to the true acceleration is ``B(s)`` whatever the instrument corners were. The same
``B(s)`` (same orders, without the inverse) is offered for forces so that load-cell reactions and
``k y + c y'`` are filtered identically before they are compared (agent/monitor/residual.py): ``B``
has a large phase lead near its corner (35 deg at 1 Hz for the default 5th order at 0.2 Hz), so a
force filtered with any other high-pass would not line up with the motion.

Bounding instead of correcting: :func:`band_gain` gives the complex response of the chain relative
to the true quantity at given frequencies (with or without the correction), e.g. to state the
amplitude and phase error in the quake band.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import signal

from agent.monitor.sosfilt import sosfilt as sosfilt_kernel
from drivers.errors import SiloquakeError

QUANTITIES = ("acc", "vel", "disp", "force")


class MotionConfigError(SiloquakeError, ValueError):
    """Invalid filter design parameters."""


@dataclass(frozen=True)
class BandDesign:
    """Analogue band shared by all channels: corners in Hz, Butterworth orders.

    ``hp_order`` must be at least (number of corrected instrument corners) + 3; the default 5
    suits the NI-9234 + PCB 393B04 pair of corners. Forces and motion must use the same design.
    """

    band_lo_hz: float = 0.2
    band_hi_hz: float = 60.0
    lp_order: int = 4
    hp_order: int = 5


def _analog_zpk(
    quantity: str,
    instrument_corners_hz: Sequence[float],
    band: BandDesign,
    correct_instrument: bool = True,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Analogue (zeros, poles, gain) in rad/s from measured acceleration (or force) to output."""
    if quantity not in QUANTITIES:
        raise MotionConfigError(f"quantity must be one of {QUANTITIES}, got {quantity!r}")
    corners = [float(c) for c in instrument_corners_hz] if correct_instrument else []
    for c in corners:
        if not (np.isfinite(c) and c > 0.0):
            raise MotionConfigError(f"high-pass corner must be a positive frequency, got {c} Hz")
    if not (0.0 < band.band_lo_hz < band.band_hi_hz):
        raise MotionConfigError(
            f"need 0 < band_lo_hz < band_hi_hz, got {band.band_lo_hz}, {band.band_hi_hz}"
        )
    n_i = len(corners) if quantity != "force" else 0
    n_hp = int(band.hp_order)
    if band.lp_order < 1 or n_hp < n_i + 3:
        raise MotionConfigError(
            f"need lp_order >= 1 and hp_order >= corrected corners + 3 = {n_i + 3}, got "
            f"lp_order {band.lp_order}, hp_order {n_hp}"
        )
    zh, ph, kh = signal.butter(n_hp, 2 * np.pi * band.band_lo_hz, "highpass", analog=True,
                               output="zpk")  # fmt: skip
    zl, pl, kl = signal.butter(band.lp_order, 2 * np.pi * band.band_hi_hz, "lowpass",
                               analog=True, output="zpk")  # fmt: skip
    n_int = {"acc": 0, "vel": 1, "disp": 2, "force": 0}[quantity]
    n_zero_origin = n_hp - n_i - n_int
    zeros = [0.0] * n_zero_origin
    if quantity != "force":
        zeros += [-2 * np.pi * c for c in corners]
    return np.asarray(zeros, dtype=complex), np.concatenate([ph, pl]), float(kh * kl)


def design_sos(
    quantity: str,
    rate_hz: float,
    instrument_corners_hz: Sequence[float] = (),
    band: BandDesign | None = None,
) -> np.ndarray:
    """Second-order sections (bilinear transform at ``rate_hz``) for one output quantity.

    ``quantity``: "acc" (m/s^2 -> corrected, band-limited m/s^2), "vel" (-> m/s), "disp" (-> m),
    or "force" (N -> band-limited N, no instrument correction).
    """
    band = band or BandDesign()
    if not (np.isfinite(rate_hz) and rate_hz > 2.0 * band.band_hi_hz):
        raise MotionConfigError(
            f"rate_hz ({rate_hz}) must exceed twice band_hi_hz ({band.band_hi_hz})"
        )
    z, p, k = _analog_zpk(quantity, instrument_corners_hz, band)
    zd, pd, kd = signal.bilinear_zpk(z, p, k, rate_hz)
    return signal.zpk2sos(zd, pd, kd)


def band_gain(
    freq_hz: np.ndarray,
    quantity: str = "acc",
    instrument_corners_hz: Sequence[float] = (),
    band: BandDesign | None = None,
    correct_instrument: bool = True,
) -> np.ndarray:
    """Complex response of the chain relative to the true quantity at ``freq_hz``.

    For ``acc``/``vel``/``disp`` this is instrument * filter * (j w)^n relative to the true
    acceleration integrated n times; 1 means no error. With ``correct_instrument=False`` the
    instrument's high-pass is left in, which bounds the error of not correcting it. Note that
    ``B`` itself is part of the response: the comparison of forces and motion is exact because
    both carry the same ``B``, not because ``B`` is 1.
    """
    band = band or BandDesign()
    s = 2j * np.pi * np.asarray(freq_hz, dtype=float)
    z, p, k = _analog_zpk(quantity, instrument_corners_hz, band, correct_instrument)
    h = k * np.prod(s[..., None] - z, axis=-1) / np.prod(s[..., None] - p, axis=-1)
    if quantity in ("vel", "disp"):
        h = h * s ** {"vel": 1, "disp": 2}[quantity]
    if quantity != "force":
        for c in instrument_corners_hz:
            h = h * s / (s + 2 * np.pi * c)
    return h


class _SosStream:
    """sosfilt with carried state for (n,) or (n, ch) blocks.

    With ``steady_start`` the state starts as if the first sample had been applied forever
    (``sosfilt_zi``): a load-cell sum starts at ``M g``, and a filter at rest would ring for
    tens of seconds after that step."""

    def __init__(self, sos: np.ndarray, steady_start: bool = False) -> None:
        self.sos = sos
        self.steady = steady_start
        self.zi: np.ndarray | None = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if x.shape[0] == 0:
            return x.copy()
        if self.zi is None:
            if self.steady:
                zi0 = signal.sosfilt_zi(self.sos)  # (n_sections, 2) for a unit step
                self.zi = zi0.reshape(zi0.shape + (1,) * (x.ndim - 1)) * x[0]
            else:
                self.zi = np.zeros((self.sos.shape[0], 2) + x.shape[1:])
        if x.ndim == 1:  # the common case, through the numba kernel (state updated in place)
            return sosfilt_kernel(self.sos, x, self.zi)
        y, self.zi = signal.sosfilt(self.sos, x, axis=0, zi=self.zi)
        return y


@dataclass(frozen=True)
class Motion:
    """Band-limited motion (arrays shaped like the input block)."""

    acc_m_s2: np.ndarray
    vel_m_s: np.ndarray
    disp_m: np.ndarray


class MotionIntegrator:
    """Streaming acceleration -> (acceleration, velocity, displacement) in the band.

    Parameters
    ----------
    rate_hz : sample rate of the accelerometer channel(s), S/s.
    highpass_corners_hz : first-order high-pass corners of the channel (sensor + DAQ AC coupling),
        Hz, all undone; ``()`` for a DC-coupled channel.
    band : shared band (corners in Hz); the same ``band`` must be used for the forces.

    ``update(block)`` takes (n,) or (n, ch) accelerations in m/s^2 (all channels with the same
    corners) and returns :class:`Motion` of the same shape. Start-up transient: about
    ``2 / band_lo_hz`` s.
    """

    def __init__(
        self,
        rate_hz: float,
        highpass_corners_hz: Sequence[float] = (),
        band: BandDesign | None = None,
    ) -> None:
        self.rate_hz = float(rate_hz)
        self.band = band or BandDesign()
        self.corners = tuple(float(c) for c in highpass_corners_hz)
        self._f = {
            q: _SosStream(design_sos(q, self.rate_hz, self.corners, self.band))
            for q in ("acc", "vel", "disp")
        }

    def update(self, acc_m_s2: np.ndarray) -> Motion:
        x = np.asarray(acc_m_s2, dtype=np.float64)
        if x.ndim not in (1, 2):
            raise MotionConfigError(f"acceleration block must be (n,) or (n, ch), got {x.shape}")
        bad = ~np.isfinite(x)
        if bad.any():
            # keep the filter state finite: hold the channel at zero for the bad samples
            x = np.where(bad, 0.0, x)
        return Motion(self._f["acc"](x), self._f["vel"](x), self._f["disp"](x))


class ForceBand:
    """Streaming band filter for forces (N), identical to the motion band ``B(s)``; starts in
    steady state on the first sample (the weight is not a step)."""

    def __init__(self, rate_hz: float, band: BandDesign | None = None) -> None:
        self.band = band or BandDesign()
        self._f = _SosStream(design_sos("force", float(rate_hz), (), self.band), True)

    def update(self, force_n: np.ndarray) -> np.ndarray:
        x = np.asarray(force_n, dtype=np.float64)
        return self._f(np.where(np.isfinite(x), x, 0.0))


def integrate_motion(
    acc_m_s2: np.ndarray,
    rate_hz: float,
    highpass_corners_hz: Sequence[float] = (),
    band: BandDesign | None = None,
) -> Motion:
    """Batch form of :class:`MotionIntegrator` (causal, same result as one big block)."""
    return MotionIntegrator(rate_hz, highpass_corners_hz, band).update(acc_m_s2)


def resample_linear(
    t_src_s: float,
    rate_src_hz: float,
    values: np.ndarray,
    t_dst_s: np.ndarray,
) -> np.ndarray:
    """Linear interpolation of a uniformly sampled block (first sample at ``t_src_s``) at the
    times ``t_dst_s`` (s). Accurate for band-limited signals (error ~ (pi f / rate)^2 / 2)."""
    pos = (np.asarray(t_dst_s) - t_src_s) * rate_src_hz
    # (np.minimum/np.maximum: the same for integers, and np.clip costs ~5 us a call)
    i0 = np.minimum(np.maximum(np.floor(pos).astype(np.int64), 0), max(values.shape[0] - 2, 0))
    w = (pos - i0)[(...,) + (None,) * (values.ndim - 1)]
    if values.shape[0] == 1:
        return np.repeat(values, len(pos), axis=0)
    return values[i0] * (1.0 - w) + values[i0 + 1] * w
