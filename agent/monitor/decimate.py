"""Streaming anti-aliased decimation by an integer factor, block by block.

The agent's Hilbert-Huang analysis looks at the quake band and the global modes (below ~30 Hz on
the model bin, below ~10 Hz full scale), so it runs on a decimated copy of each 2048 S/s channel:
16x fewer samples make EMD about 16x cheaper without touching what it is asked to see. The
low-pass keeps its state across blocks and the output phase is tracked, so the output does not
depend on how the input is cut into blocks; :meth:`Decimator.reset` starts over after a gap.
"""

from __future__ import annotations

import numpy as np
from scipy import signal

from agent.monitor.sosfilt import sosfilt


class Decimator:
    """Low-pass (8th-order Butterworth at 0.8 x the new Nyquist) then keep every ``factor``-th
    sample. ``update`` returns the output samples and the position of the first of them in the
    input block (0 <= offset < factor)."""

    def __init__(self, factor: int, sample_rate_hz: float) -> None:
        if factor < 1:
            raise ValueError(f"factor must be >= 1, got {factor}")
        self.factor = int(factor)
        self.rate_in_hz = float(sample_rate_hz)
        self.rate_out_hz = self.rate_in_hz / self.factor
        self._sos = (
            signal.butter(8, 0.8 * self.rate_out_hz / 2, fs=self.rate_in_hz, output="sos")
            if self.factor > 1
            else None
        )
        self.reset()

    def reset(self) -> None:
        self._zi = None if self._sos is None else np.zeros((self._sos.shape[0], 2))
        self._phase = 0  # input samples to skip before the next kept one

    def update(self, x: np.ndarray) -> tuple[np.ndarray, int]:
        """Filter and decimate one block; returns (samples, offset of samples[0] in ``x``)."""
        x = np.asarray(x, dtype=np.float64)
        if self._sos is not None:
            x = sosfilt(self._sos, x, self._zi)
        offset = self._phase
        out = x[offset :: self.factor]
        self._phase = (offset - x.size) % self.factor
        return out, offset
