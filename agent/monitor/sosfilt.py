"""Second-order-section IIR filtering with carried state, as a numba kernel.

``scipy.signal.sosfilt`` is the reference (and what the tests compare against); its Python-level
argument handling costs ~80 us a call, which on 0.1 s blocks of 16 channels and several filters
per channel is most of the agent's time. The kernel is the same direct-form-II-transposed
recursion, with the state ``zi`` of shape (n_sections, 2) updated in place.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _sosfilt(sos: np.ndarray, x: np.ndarray, zi: np.ndarray) -> np.ndarray:
    y = x.copy()
    for s in range(sos.shape[0]):
        b0, b1, b2 = sos[s, 0], sos[s, 1], sos[s, 2]
        a1, a2 = sos[s, 4], sos[s, 5]
        z0, z1 = zi[s, 0], zi[s, 1]
        for i in range(y.shape[0]):
            xi = y[i]
            yi = b0 * xi + z0
            z0 = b1 * xi - a1 * yi + z1
            z1 = b2 * xi - a2 * yi
            y[i] = yi
        zi[s, 0], zi[s, 1] = z0, z1
    return y


def sosfilt(sos: np.ndarray, x: np.ndarray, zi: np.ndarray) -> np.ndarray:
    """Filter 1-D ``x`` (float64) through ``sos`` (n, 6, with a0 = 1), updating ``zi`` (n, 2)."""
    return _sosfilt(sos, np.ascontiguousarray(x, dtype=np.float64), zi)
