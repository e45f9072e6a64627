"""The opt-in lateral damping ratio (Structure.lateral_zeta, issue 14 item 3 study) against the
closed-form free decay of a damped oscillator."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from drivers.scenarios import Ambient, get_scenario
from drivers.simulator import Simulator


@pytest.mark.parametrize("lateral_zeta", [None, 0.05])
def test_lateral_free_decay_has_the_lateral_damping_ratio(lateral_zeta):
    """Gate closed, no ground motion, the bin released 1 mm off centre along x: the sway decays
    by the logarithmic decrement of its damping ratio (zeta when lateral_zeta is None); the
    vertical mode keeps zeta (it is not disturbed at all)."""
    q = get_scenario("quiet")
    sc = replace(q, ambient=Ambient(ground_acc_rms_m_s2=0.0),
                 structure=replace(q.structure, lateral_zeta=lateral_zeta))  # fmt: skip
    sim = Simulator(sc, seed=0)
    sim._state[2] = 1e-3  # lateral x displacement (state layout: u, u', x, x', ...)
    tr = sim.run(3.0).truth
    x = tr["disp_x"].samples
    f_x = float(np.mean(tr["natural_freq_x"].samples))
    peaks = np.nonzero((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:]) & (x[1:-1] > 0))[0] + 1
    cycles = np.arange(peaks.size)
    slope = np.polyfit(cycles, np.log(x[peaks]), 1)[0]  # -2 pi zeta / sqrt(1 - zeta^2) per cycle
    zeta = -slope / np.sqrt(4 * np.pi**2 + slope**2)
    want = sc.structure.zeta if lateral_zeta is None else lateral_zeta
    assert zeta == pytest.approx(want, rel=0.02)
    assert np.mean(np.diff(peaks)) / 2400.0 == pytest.approx(
        1 / f_x / np.sqrt(1 - want**2), rel=5e-3
    )
    assert np.max(np.abs(tr["disp"].samples)) < 1e-9
