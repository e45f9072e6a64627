"""The thesis' inputs to Eq 6-7 rebuilt from measured records (4.5 items 1-6, 6.3 items 1-2).

Thesis 4.5 computes its "instantaneous forces" from the denoised accelerations of the four
accelerometers under the load-cell brackets, their integrals, k = 4546000 N/m, 2 % damping and
the interpolated mass: F = M a + c v + k y. Re-solving Eq 6-7 with that F returns the measured
motion by construction, so its comparison of computed and measured accelerations (6.4) is an
identity, and its what-if study (6.7, Table 6-6) inherits the content of the measured motion.
This module rebuilds those inputs so that the identity and the what-if pattern can be checked
(bench/table6_6.py, tests/offline/test_table6_6.py). Arrays in, arrays out; SI units.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, sosfiltfilt

from drivers.constants import GRAVITY_M_S2 as G


def _integrate(x: np.ndarray, fs: float) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(0.5 * (x[1:] + x[:-1]) / fs)])


def ore_mass_from_load_cells(
    lc_sum_n: np.ndarray, fs: float, stationary_mass_kg: float, window_s: float = 1.0
) -> np.ndarray:
    """Thesis 6.3: load-cell sum / g smoothed by a moving average of ``window_s``, forced
    non-increasing, minus the stationary mass, floored at 0 (kg), shape of ``lc_sum_n``."""
    w = max(1, int(round(window_s * fs)))
    x = np.asarray(lc_sum_n, dtype=np.float64) / G
    pad = np.concatenate([np.full(w // 2, x[0]), x, np.full(w - 1 - w // 2, x[-1])])
    smooth = np.convolve(pad, np.ones(w) / w, mode="valid")
    return np.maximum(np.minimum.accumulate(smooth) - stationary_mass_kg, 0.0)


def instantaneous_force(
    acc_m_s2: np.ndarray,
    fs: float,
    total_mass_kg: np.ndarray,
    stiffness_n_m: float,
    damping_ratio: float,
    highpass_hz: float = 0.5,
) -> np.ndarray:
    """Thesis 4.5: F = M a + c v + k y (N), v and y the trapezoidal integrals of ``acc_m_s2``
    (vertical, sampled at ``fs``), each high-passed at ``highpass_hz`` (zero-phase 2nd-order
    Butterworth; an AC-coupled record has no DC to integrate), c = 2 zeta sqrt(k M) (Eq 6-5)."""
    sos = butter(2, highpass_hz, "highpass", fs=fs, output="sos")
    a = np.asarray(acc_m_s2, dtype=np.float64)
    v = sosfiltfilt(sos, _integrate(a, fs))
    y = sosfiltfilt(sos, _integrate(v, fs))
    m = np.asarray(total_mass_kg, dtype=np.float64)
    return m * a + 2.0 * damping_ratio * np.sqrt(stiffness_n_m * m) * v + stiffness_n_m * y
