"""Bands about the global modes (issue 15 item 1): the band levels against closed forms and
scipy's frequency response, and vertical and torsional lock-ins, which the fixed 3 Hz quake band
never saw, raising the quake alarm."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from agent.monitor.config import AgentConfig, ConfigError, parse_config
from agent.monitor.modes import ModeBandLevels, band_sos
from drivers.scenarios import QuakeEpisode, Scenario, get_scenario
from tests.closed_forms import ring_up_time_s
from tests.monitor.runs import quake_level_raises

FS = 2048.0
BLOCK = 205


def _levels(x: np.ndarray, f_hz, window_s: float = 0.2) -> np.ndarray:
    """Feed ``x`` in 0.1 s blocks with the mode frequency ``f_hz(t)`` at each block's start."""
    tracker = ModeBandLevels(FS, window_s, (1.25,))
    out = []
    for i in range(0, x.size - BLOCK + 1, BLOCK):
        out.append(tracker.update(x[i : i + BLOCK], np.array([f_hz(i / FS)]))[0])
    return np.array(out)


@pytest.mark.parametrize("f_hz", [0.84, 3.3, 7.3, 25.0])
def test_the_level_of_a_tone_at_the_mode_is_its_rms(f_hz):
    t = np.arange(int(12 * FS)) / FS
    lv = _levels(1.7 * np.sin(2 * np.pi * f_hz * t + 0.4), lambda _: f_hz)
    settled = lv[-20:]
    # (y^2 + (y'/w)^2) / 2 is the mean square of a sinusoid at every instant: no beat
    assert np.all(np.abs(settled / (1.7 / math.sqrt(2)) - 1) < 0.01)


@pytest.mark.parametrize("ratio", [0.5, 0.8, 1.2, 2.0])
def test_a_tone_off_the_mode_is_passed_as_the_band_pass_gain(ratio):
    f_mode, f_tone = 7.3, 7.3 * ratio
    t = np.arange(int(8 * FS)) / FS
    lv = _levels(np.sin(2 * np.pi * f_tone * t), lambda _: f_mode)
    sos, _ = band_sos(f_mode, FS, 1.25)
    _, h = signal.sosfreqz(sos, worN=[f_tone], fs=FS)
    # the envelope's derivative term is scaled for the mode's frequency: off it the level is
    # the gain times sqrt((1 + (f_tone / f_mode)^2) / 2) of the tone's RMS
    expected = abs(h[0]) * math.sqrt((1 + ratio**2) / 2) / math.sqrt(2)
    assert np.median(lv[-20:]) == pytest.approx(expected, rel=0.03)
    if ratio in (0.5, 2.0):
        assert np.median(lv[-20:]) < 0.25 / math.sqrt(2)


def test_the_band_follows_a_moving_mode():
    """A mode sweeping from 7 to 25 Hz (the model bin emptying) tracked through its live
    frequency keeps the tone's level."""
    dur = 20.0
    t = np.arange(int(dur * FS)) / FS

    def f_of(tt):
        return 7.0 * (25.0 / 7.0) ** (tt / dur)

    phase = 2 * np.pi * 7.0 * dur / math.log(25.0 / 7.0) * ((25.0 / 7.0) ** (t / dur) - 1)
    lv = _levels(np.sin(phase), f_of)
    assert np.all(np.abs(lv[10:] * math.sqrt(2) - 1) < 0.05)


def test_gaps_bad_samples_and_unknown_frequencies_reset_the_band():
    t = np.arange(int(4 * FS)) / FS
    x = np.sin(2 * np.pi * 7.3 * t)
    tr = ModeBandLevels(FS, 0.2, (1.25, 1.15))
    f = np.array([7.3, math.nan])
    outs = [tr.update(x[i : i + BLOCK], f) for i in range(0, 20 * BLOCK, BLOCK)]
    assert all(math.isnan(o[1]) for o in outs)  # no frequency: no level
    assert math.isfinite(outs[-1][0])
    bad = x[:BLOCK].copy()
    bad[7] = math.nan
    assert np.isnan(tr.update(bad, f)).all()
    # afresh: settling again (3 periods plus the window), then the level is back
    again = [tr.update(x[i : i + BLOCK], f)[0] for i in range(0, 8 * BLOCK, BLOCK)]
    assert math.isnan(again[0]) and math.isfinite(again[-1])
    restarted = tr.update(x[:BLOCK], f, contiguous=False)
    assert math.isnan(restarted[0])
    # a frequency no global mode has (a band below 0.05 Hz, or beyond Nyquist) is not judged
    assert np.isnan(tr.update(x[:BLOCK], np.array([0.04, 2000.0]))).all()


def test_the_same_frequency_always_gives_the_same_filter():
    a, fa = band_sos(7.3001, FS, 1.25)
    b, fb = band_sos(7.3002, FS, 1.25)
    assert a is b and fa == fb and abs(fa / 7.3 - 1) < 0.005


def test_mode_settings_are_checked():
    assert parse_config({"modes": {"vertical_raise_m_s2": 0.5}}).modes.vertical_raise_m_s2 == 0.5
    with pytest.raises(ConfigError, match="modes.torsion_band_ratio"):
        parse_config({"modes": {"torsion_band_ratio": 1.0}})
    with pytest.raises(ConfigError, match="modes.torsion_raise_m_s2"):
        parse_config({"modes": {"torsion_raise_m_s2": 0}})
    with pytest.raises(ConfigError, match="modes.vertical_relative_ratio"):
        parse_config({"modes": {"vertical_relative_ratio": 0.5}})
    with pytest.raises(ConfigError, match="modes.vertical_forced_centre"):
        parse_config({"modes": {"vertical_forced_centre": 1.0}})
    with pytest.raises(ConfigError, match="unknown config field modes.nope"):
        parse_config({"modes": {"nope": 1}})


# ------------------------------------------------------------------ lock-ins through the pipeline
ONSET_S = 16.0


def _lock_in(mode: str | None, **episode) -> Scenario:
    """model-400 (24 s) with one 4 s lock-in from ONSET_S (none if ``mode`` is None)."""
    quakes = (QuakeEpisode(ONSET_S, ONSET_S + 4.0, mode=mode, **episode),) if mode else ()
    return replace(get_scenario("model-400"), duration_s=24.0, quakes=quakes)


def _without_relative(cfg: AgentConfig) -> AgentConfig:
    return replace(cfg, modes=replace(cfg.modes, vertical_relative_ratio=0.0))


def _quake_raises(mode: str | None, enabled: bool = True) -> list[tuple[str, float]]:
    sc = _lock_in(mode, gain=0.5, lock_strength=1.0)
    cfg = AgentConfig()
    return quake_level_raises(sc, replace(cfg, modes=replace(cfg.modes, enabled=enabled)), 9)


@pytest.mark.parametrize("mode", ["z", "rz"])
def test_vertical_and_torsional_lock_ins_raise_the_quake_alarm_through_their_bands(mode):
    sc = get_scenario("model-400")
    ring_up = ring_up_time_s(sc, 9, ONSET_S, mode)
    raised = _quake_raises(mode)
    alarms = [t for rule, t in raised if rule == "quake_level" and t >= ONSET_S]
    assert alarms and alarms[0] <= ONSET_S + ring_up, (raised, ring_up)
    warnings = [t for rule, t in raised if rule == "quake_level_warning" and t >= ONSET_S]
    # the early stage: the alarm is staged behind the warning (alerts.quake_level.stage_s)
    stage_s = next(r.stage_s for r in AgentConfig().rules if r.name == "quake_level")
    assert warnings and warnings[0] <= alarms[0] - stage_s + 1e-9, (raised, stage_s)
    # the fixed quake band alone does not see it within the ring-up (torsion leaks through its
    # skirt once it has grown further)
    late = [t for rule, t in _quake_raises(mode, enabled=False) if rule == "quake_level"]
    assert not [t for t in late if t <= ONSET_S + ring_up], (late, ring_up)


def test_a_lock_in_of_a_few_times_the_vertical_response_is_alarmed_against_its_own_past():
    """A gentle vertical lock-in (gain 0.05) mid-discharge stays under the vertical bands' raise
    level for over two ring-up times, but is alarmed within one through its level against the
    discharge's own recent one (modes.vertical_relative_ratio)."""
    sc = _lock_in("z", gain=0.05, lock_strength=1.0)
    ring_up = ring_up_time_s(sc, 9, ONSET_S, "z")
    cfg = AgentConfig()
    alarms = [t for r, t in quake_level_raises(sc, cfg, 9) if r == "quake_level"]
    assert alarms and ONSET_S < alarms[0] <= ONSET_S + ring_up, (alarms, ring_up)
    late = [t for r, t in quake_level_raises(sc, _without_relative(cfg), 9) if r == "quake_level"]
    assert not [t for t in late if t <= ONSET_S + 2 * ring_up], (late, ring_up)


def test_a_partly_locked_vertical_lock_in_is_alarmed_through_the_forced_band(monkeypatch):
    """Pulses at 0.8 x 0.8 f_z + 0.2 x their free rate force the vertical mode below its band
    (f_z / 1.25): the forced band (0.44-0.81 f_z) alarms it during the episode, the band about
    f_z alone does not (both with the relative criterion off)."""
    from agent.monitor import pipeline

    sc = _lock_in("z", gain=0.6, lock_strength=0.8, detuning=-0.2)
    cfg = _without_relative(AgentConfig())

    def alarms() -> list[float]:
        return [t for r, t in quake_level_raises(sc, cfg, 9) if r == "quake_level"]

    got = alarms()
    assert got and ONSET_S < got[0] <= ONSET_S + 4.0, got
    without = dict(pipeline.MODES_BY_DIRECTION, z=("vertical",))
    monkeypatch.setattr(pipeline, "MODES_BY_DIRECTION", without)
    assert alarms() == []


def test_the_last_ore_leaving_is_not_judged_against_the_discharge(monkeypatch):
    """The jolt as the last ore leaves rings every vertical channel at several times the
    discharge's own level before the flow state sees the end (seed 300, a calibration seed of
    the relative criterion): below RELATIVE_MIN_FILL of the capacity it is not judged."""
    from agent.monitor import pipeline

    sc = replace(get_scenario("model-400"), duration_s=33.0)
    assert quake_level_raises(sc, AgentConfig(), 300) == []
    monkeypatch.setattr(pipeline, "RELATIVE_MIN_FILL", 0.0)
    raised = quake_level_raises(sc, AgentConfig(), 300)
    assert raised and all(28.5 < t < 31.0 for _, t in raised), raised


def test_an_ordinary_discharge_raises_nothing_through_the_bands():
    assert _quake_raises(None) == []


def test_alarms_do_not_wait_for_the_mode_frequency_when_the_motion_sensors_fail():
    """The level rules wait for the natural frequency as for the flow state; with the four
    accelerometers beside the load cells dead (NaN, flagged) from 3 s, the support monitor's
    frequency no longer comes from their motion, and the lateral quake is alarmed exactly when
    it is with them."""
    from drivers.scenarios import SensorFault

    sc = replace(get_scenario("model-400-quake"), duration_s=22.0)
    eom = ("SN44341", "SN44342", "SN44343", "SN44344")
    dead = replace(sc, sensor_faults=tuple(SensorFault(c, "dropout", 3.0) for c in eom))
    healthy = quake_level_raises(sc, AgentConfig(), 1)
    assert healthy and quake_level_raises(dead, AgentConfig(), 1) == healthy
