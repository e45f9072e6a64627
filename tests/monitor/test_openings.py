"""Gate openings are not quakes (issue 15 item 2): the flow state lifts the quake rules' raise
level while an opening rings down, without blinding them to a lock-in that starts there."""

from __future__ import annotations

from dataclasses import replace

import pytest

from agent.monitor.config import AgentConfig
from drivers.scenarios import GateSchedule, QuakeEpisode, get_scenario
from tests.monitor.runs import quake_level_raises

GATE_S = 6.0  # a warm agent: its level detectors are valid from about 4 s


def _opening(pulse_scale: float = 1.0, quakes: tuple[QuakeEpisode, ...] = ()):
    """model-400 for 10 s with one opening at GATE_S at the strongest surge of issue 14's range
    (1.2), the pulses ``pulse_scale`` x the calibrated amplitude."""
    base = get_scenario("model-400")
    return replace(
        base,
        duration_s=10.0,
        gate=GateSchedule(first_open_s=GATE_S, open_s=1.5),
        flow=replace(base.flow, surge_gain=1.2),
        pulsation=replace(
            base.pulsation, amplitude_ref_n=pulse_scale * base.pulsation.amplitude_ref_n
        ),
        quakes=quakes,
    )


def _lifted(factor: float) -> AgentConfig:
    cfg = AgentConfig()
    return replace(cfg, bin=replace(cfg.bin, opening_level_factor=factor))


def _quake_raises(factor: float, lock_in: bool) -> list[tuple[str, float]]:
    # A violent opening: pulses 2.5x the calibrated amplitude, so that its ring-down alone
    # passes the alarm level.
    quake = QuakeEpisode(GATE_S + 0.5, 9.5, mode="x", gain=0.6, axis_fraction=0.75)
    return quake_level_raises(_opening(2.5, (quake,) if lock_in else ()), _lifted(factor), 21)


@pytest.mark.parametrize("factor", [1.0, AgentConfig().bin.opening_level_factor])
def test_an_opening_raises_no_quake_alarm_with_the_flow_state_and_does_without(factor):
    raised = _quake_raises(factor, lock_in=False)
    alarms = [t for rule, t in raised if rule == "quake_level"]
    if factor == 1.0:
        # the opening itself passes the alarm level (what the lift is for)
        assert alarms and GATE_S < alarms[0] < GATE_S + 4.0, raised
    else:
        assert not alarms, raised


def test_a_lock_in_starting_at_the_opening_is_still_caught():
    raised = _quake_raises(AgentConfig().bin.opening_level_factor, lock_in=True)
    alarms = [t for rule, t in raised if rule == "quake_level"]
    warnings = [t for rule, t in raised if rule == "quake_level_warning"]
    # within 1.5 s of its onset, and the warning (the early stage) came first
    assert alarms and alarms[0] <= GATE_S + 0.5 + 1.5, raised
    assert warnings and warnings[0] < alarms[0]


def test_built_in_scenarios_open_the_gate_after_the_agents_warm_up():
    """Every built-in opens its gate once the agent's level detectors are valid from a cold
    start, plus the quiet second the resonance rule learns its noise floor from (issue 14
    item 7): a built-in opening is seen as a bin in service sees every opening. The detectors'
    warm-up is measured by feeding a tracker quiet blocks, as the pipeline does."""
    import numpy as np

    from agent.monitor.levels import LevelTracker
    from agent.monitor.pipeline import LEVEL_WINDOW_S
    from drivers.scenarios import GATE_OPEN_S, SCENARIOS

    fs, block_s = 2048.0, 0.1
    tracker = LevelTracker(fs, AgentConfig().hht.quake_band_hz, LEVEL_WINDOW_S)
    t, n = 0.0, round(block_s * fs)
    while not tracker.update(t + block_s, np.zeros(n)).valid:
        t += block_s
    valid_s = t + block_s
    assert valid_s == pytest.approx(4.2, abs=0.051)  # 4 / 1 Hz velocity high-pass + 0.2 s window
    assert GATE_OPEN_S >= valid_s + 1.0
    for s in SCENARIOS.values():
        if s.gate.first_open_s is not None:
            assert s.gate.first_open_s >= valid_s + 1.0, s.name


def test_the_warning_is_lifted_by_the_alarms_lift_in_m_s2():
    """An ordinary opening at the strongest surge of issue 14's range (1.2; seed 35). Its
    transient passes both levels without a lift, and passed the warning's when it was
    lifted by the alarm's factor F (F x 0.3 m/s^2, a warning at 7.1 s). The transient adds the
    same m/s^2 whichever rule watches it, so the warning now gets the alarm's lift in m/s^2,
    (F - 1) x 0.6 on top of its 0.3, and the opening raises nothing."""
    assert quake_level_raises(_opening(), AgentConfig(), 35) == []
    unlifted = quake_level_raises(_opening(), _lifted(1.0), 35)
    assert [rule for rule, _ in unlifted] == ["quake_level_warning", "quake_level"], unlifted
