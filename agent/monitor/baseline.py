"""A channel's level over its own recent past in this discharge (issue 15 item 1).

An absolute level cannot tell a moderate vertical lock-in from the jolts of an ordinary
discharge: on the model bin a lock-in that triples the vertical response mid-discharge reaches
0.15-0.4 m/s^2 in the vertical bands, about what the gate's opening surge and the last ore
leaving give (docs/agent.md). Mid-discharge, though, the vertical mode rings at a steady 0.03-0.07
m/s^2, so the same lock-in is several times the channel's own recent level. This module keeps
that recent level: the median of the channel's levels between ``lag_s`` and ``window_s`` ago,
the lag so that the first seconds of a ring-up do not raise their own baseline, a value above
``hold_ratio`` x the baseline entering as the baseline itself (a long lock-in does not become
the norm). NaN until ``min_history_s`` of levels has aged past the lag since the last reset;
the caller resets it when a discharge starts and judges nothing outside one.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

_EPS_S = 1e-9


class LaggedBaseline:
    """Lagged median of one channel's level, fed once per rule tick (any cadence).

    Parameters
    ----------
    window_s : oldest level used (s before the tick)
    lag_s : newest level used (s before the tick)
    min_history_s : time (s) that must have passed beyond the lag since the last reset before
        there is a baseline
    hold_ratio : a level above hold_ratio x the baseline is recorded as the baseline (> 1)
    """

    def __init__(
        self,
        window_s: float = 10.0,
        lag_s: float = 2.0,
        min_history_s: float = 3.0,
        hold_ratio: float = 2.0,
    ) -> None:
        if not (0 <= lag_s and min_history_s > 0 and lag_s + min_history_s <= window_s):
            raise ValueError("need lag_s >= 0, min_history_s > 0 and their sum <= window_s")
        if not hold_ratio > 1:
            raise ValueError(f"hold_ratio must exceed 1, got {hold_ratio}")
        self.window_s = float(window_s)
        self.lag_s = float(lag_s)
        self.min_history_s = float(min_history_s)
        self.hold_ratio = float(hold_ratio)
        self._hist: deque[tuple[float, float]] = deque()
        self._t0_s = math.nan

    def reset(self) -> None:
        """Forget the history (a discharge starts)."""
        self._hist.clear()
        self._t0_s = math.nan

    def update(self, t_s: float, level: float) -> float:
        """Take the level at ``t_s`` (NaN: none this tick) and return the baseline for it
        (NaN: not enough history since the reset)."""
        if math.isnan(self._t0_s):
            self._t0_s = t_s
        # _EPS_S: tick times are sums of block lengths; a boundary must not hang on rounding
        while self._hist and self._hist[0][0] < t_s - self.window_s - _EPS_S:
            self._hist.popleft()
        base = math.nan
        if t_s - self._t0_s >= self.lag_s + self.min_history_s - _EPS_S:
            newest = t_s - self.lag_s + _EPS_S
            old = [v for t, v in self._hist if t <= newest and math.isfinite(v)]
            if old:
                base = float(np.median(old))
        if math.isfinite(level) and math.isfinite(base) and level > self.hold_ratio * base:
            level = base
        self._hist.append((t_s, level))
        return base
