"""A channel's lagged baseline (agent.monitor.baseline) against a direct median of its past."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.monitor.baseline import LaggedBaseline


def _feed(levels: np.ndarray, tick_s: float, **kw) -> np.ndarray:
    b = LaggedBaseline(**kw)
    return np.array([b.update(i * tick_s, float(v)) for i, v in enumerate(levels)])


def test_the_baseline_is_the_median_of_the_levels_between_lag_and_window():
    rng = np.random.default_rng(3)
    tick = 0.1
    levels = rng.uniform(0.04, 0.06, 400)  # never twice the median: nothing is held
    got = _feed(levels, tick)
    t = np.arange(levels.size) * tick
    for i in range(levels.size):
        sel = (t >= t[i] - 10.0 - 1e-9) & (t <= t[i] - 2.0 + 1e-9)
        if t[i] < 5.0 - 1e-9:
            assert math.isnan(got[i])  # 2 s lag + 3 s of history first
        else:
            assert got[i] == pytest.approx(np.median(levels[sel]), rel=1e-12)


def test_a_ring_up_does_not_become_its_own_baseline():
    """A lock-in that holds the level at 5x for longer than the window leaves the baseline at
    the discharge's own level: its levels enter as the baseline (hold ratio 2)."""
    tick = 0.1
    levels = np.concatenate([np.full(150, 0.05), np.full(300, 0.25)])
    got = _feed(levels, tick)
    assert np.allclose(got[200:], 0.05)
    # a rise within the hold ratio is the discharge changing: the baseline follows it
    slow = np.concatenate([np.full(150, 0.05), np.full(300, 0.09)])
    assert _feed(slow, tick)[-1] == pytest.approx(0.09)


def test_the_cadence_of_the_ticks_does_not_matter():
    rng = np.random.default_rng(5)
    fine = rng.uniform(0.04, 0.06, 800)  # 0.05 s ticks
    coarse = fine[::2]  # 0.1 s ticks of the same levels
    a = _feed(fine, 0.05)[::2]
    b = _feed(coarse, 0.1)
    ok = np.isfinite(b)
    # same window in time; the finer ticks hold twice the levels, so the medians differ only
    # by sampling: within the spread of the levels, and both start at 5 s
    assert np.array_equal(np.isfinite(a), ok)
    assert np.all(np.abs(np.log(a[ok] / b[ok])) < 0.15)


def test_missing_levels_and_resets():
    b = LaggedBaseline()
    for i in range(100):
        b.update(i * 0.1, 0.04 if i % 3 else math.nan)  # a third of the ticks without a level
    assert b.update(10.0, 0.04) == pytest.approx(0.04)
    b.reset()  # a new discharge: no baseline until 5 s of it
    assert math.isnan(b.update(10.1, 0.04))
    assert math.isnan(b.update(15.0, 0.04))
    assert b.update(15.1, 0.04) == pytest.approx(0.04)


def test_settings_are_checked():
    with pytest.raises(ValueError, match="lag_s"):
        LaggedBaseline(window_s=4.0, lag_s=2.0, min_history_s=3.0)
    with pytest.raises(ValueError, match="hold_ratio"):
        LaggedBaseline(hold_ratio=1.0)
