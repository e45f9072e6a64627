"""Alert rules: hysteresis, minimum duration, latching alarms, votes and flood control."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.monitor.alerts import FLOOD_RULE, AlertManager, RuleConfig, Severity


def feed(mgr, rule, times, values_per_t):
    events = []
    for t, values in zip(times, values_per_t, strict=True):
        events += mgr.update(float(t), rule, values)
    return events


def test_hysteresis_does_not_chatter_around_one_level():
    # A noisy level hovering between clear (1.0) and raise (2.0) after one excursion.
    rule = RuleConfig("level", raise_level=2.0, clear_level=1.0, clear_duration_s=0.0)
    mgr = AlertManager([rule])
    rng = np.random.default_rng(0)
    t = np.arange(0, 20, 0.1)
    x = 1.5 + 0.4 * rng.uniform(-1, 1, t.size)
    x[20:25] = 3.0
    events = feed(mgr, "level", t, [{"c": v} for v in x])
    assert [e.kind for e in events] == ["raised"]
    # A single threshold at 1.5 would have toggled dozens of times on the same data.
    single = np.count_nonzero(np.diff((x > 1.5).astype(int)) != 0)
    assert single > 20
    events = feed(mgr, "level", [20.0], [{"c": 0.5}])
    assert [e.kind for e in events] == ["cleared"]


def test_min_duration_and_onset_time():
    rule = RuleConfig("level", 2.0, 1.0, min_duration_s=0.5, clear_duration_s=0.3)
    mgr = AlertManager([rule])
    t = np.round(np.arange(0, 5, 0.1), 10)
    x = np.where((t >= 1.0) & (t < 1.3), 3.0, 0.0)  # 0.3 s spike: too short
    x = np.where((t >= 2.0) & (t < 3.0), 3.0, x)  # 1 s episode
    events = feed(mgr, "level", t, [{"c": v} for v in x])
    raised = [e for e in events if e.kind == "raised"]
    cleared = [e for e in events if e.kind == "cleared"]
    assert len(raised) == 1 and raised[0].onset_s == pytest.approx(2.0)
    assert raised[0].t_s == pytest.approx(2.5)
    assert raised[0].values == {"c": 3.0} and raised[0].channels == ("c",)
    assert len(cleared) == 1 and cleared[0].t_s == pytest.approx(3.3)


def test_alarms_latch_until_acknowledged_warnings_do_not():
    rules = [
        RuleConfig("a", 1.0, 0.5, Severity.ALARM, clear_duration_s=0.0),
        RuleConfig("w", 1.0, 0.5, Severity.WARNING, clear_duration_s=0.0),
    ]
    mgr = AlertManager(rules)
    for name in ("a", "w"):
        mgr.update(0.0, name, {"c": 2.0})
        mgr.update(1.0, name, {"c": 0.0})
    on_list = mgr.active_alerts()
    assert [a.rule for a in on_list] == ["a"]  # the cleared alarm stays until acknowledged
    assert not on_list[0].active
    ack = mgr.acknowledge(2.0, on_list[0].alert_id, who="operator")
    assert [e.kind for e in ack] == ["acknowledged"] and mgr.active_alerts() == []
    # Acknowledging an active alarm keeps it listed until it clears.
    mgr.update(3.0, "a", {"c": 2.0})
    mgr.acknowledge(3.5)
    assert [a.rule for a in mgr.active_alerts()] == ["a"]
    mgr.update(4.0, "a", {"c": 0.0})
    assert mgr.active_alerts() == []
    kinds = [(e.rule, e.kind) for e in mgr.journal]
    assert kinds == [
        ("a", "raised"),
        ("a", "cleared"),
        ("w", "raised"),
        ("w", "cleared"),
        ("a", "acknowledged"),
        ("a", "raised"),
        ("a", "acknowledged"),
        ("a", "cleared"),
    ]


def test_one_loose_sensor_cannot_raise_a_voted_alarm():
    rule = RuleConfig(
        "quake",
        1.0,
        0.5,
        Severity.ALARM,
        vote=2.0,
        weights={"hopper1": 1.0, "hopper2": 1.0, "frame1": 0.5, "frame2": 0.5},
    )
    mgr = AlertManager([rule])
    quiet = {"hopper1": 0.1, "hopper2": 0.1, "frame1": 0.1, "frame2": 0.1}
    loose = dict(quiet, hopper1=50.0)
    assert mgr.update(0.0, "quake", loose) == []
    assert mgr.update(1.0, "quake", dict(loose, frame1=2.0)) == []  # 1.5 < 2
    events = mgr.update(2.0, "quake", dict(loose, frame1=2.0, frame2=2.0))
    assert [e.kind for e in events] == ["raised"]
    assert set(events[0].channels) == {"hopper1", "frame1", "frame2"}
    events = mgr.update(3.0, "quake", dict(loose, frame1=2.0, frame2=2.0, hopper2=3.0))
    assert [e.kind for e in events] == ["updated"] and "hopper2" in events[0].channels


def test_non_finite_values_are_no_vote_not_an_alarm():
    mgr = AlertManager([RuleConfig("level", 1.0, 0.5)])
    assert mgr.update(0.0, "level", {"c": math.nan, "d": math.inf}) == []


def test_alarm_flood_is_reported():
    rule = RuleConfig("a", 1.0, 0.5, Severity.ALARM, clear_duration_s=0.0)
    mgr = AlertManager([rule], flood_count=10, flood_window_s=600.0)
    flood = []
    for i in range(12):
        flood += [e for e in mgr.update(10.0 * i, "a", {"c": 2.0}) if e.rule == FLOOD_RULE]
        mgr.update(10.0 * i + 5, "a", {"c": 0.0})
    assert [e.kind for e in flood] == ["raised"]
    assert flood[0].t_s == pytest.approx(100.0)  # the 11th alarm in 10 minutes
    late = mgr.update(2000.0, "a", {"c": 2.0})
    assert any(e.rule == FLOOD_RULE and e.kind == "cleared" for e in late)


def test_same_input_gives_the_same_journal():
    def run():
        mgr = AlertManager(
            [RuleConfig("level", 2.0, 1.0, min_duration_s=0.2, clear_duration_s=0.2)]
        )
        rng = np.random.default_rng(4)
        for t in np.arange(0, 60, 0.1):
            level = 2.5 if math.sin(t) > 0 else 0.5
            mgr.update(float(t), "level", {"c": level + float(rng.normal(0, 0.3))})
        return list(mgr.journal)

    a, b = run(), run()
    assert a == b and len(a) > 2


@pytest.mark.parametrize(
    "kw",
    [
        dict(raise_level=1.0, clear_level=2.0),
        dict(raise_level=math.nan, clear_level=0.0),
        dict(raise_level=1.0, clear_level=0.5, min_duration_s=-1),
        dict(raise_level=1.0, clear_level=0.5, stage_s=-0.1),
        dict(raise_level=1.0, clear_level=0.5, stage_s=math.inf),
        dict(raise_level=1.0, clear_level=0.5, stage_after="x"),
    ],
)
def test_bad_rule_configs_are_refused(kw):
    with pytest.raises(ValueError, match="rule 'x'"):
        RuleConfig("x", **kw)


def test_a_channel_that_stops_reporting_loses_its_vote():
    mgr = AlertManager([RuleConfig("level", 1.0, 0.5, clear_duration_s=0.0)])
    assert [e.kind for e in mgr.update(0.0, "level", {"a": 2.0})] == ["raised"]
    # The sensor dies while beyond the level: its NaN must not keep the alert up.
    assert [e.kind for e in mgr.update(1.0, "level", {"a": math.nan})] == ["cleared"]


def test_flood_clears_without_further_alarms():
    rule = RuleConfig("a", 1.0, 0.5, Severity.ALARM, clear_duration_s=0.0)
    mgr = AlertManager([rule, RuleConfig("b", 1.0, 0.5)], flood_count=2, flood_window_s=10.0)
    for i in range(3):
        mgr.update(float(i), "a", {"c": 2.0})
        mgr.update(i + 0.5, "a", {"c": 0.0})
    assert any(a.rule == FLOOD_RULE for a in mgr.active_alerts())
    events = mgr.update(30.0, "b", {"c": 0.0})  # any later update, no new alarm
    assert [(e.rule, e.kind) for e in events] == [(FLOOD_RULE, "cleared")]


def test_shelving_holds_a_rule_back_until_expiry_and_raises_it_then_if_it_still_holds():
    """ISA-18.2 shelving: shelved for 5 s, the rule's re-raise at 3 s is not annunciated; at
    expiry (6 s) it unshelves by itself and, its condition still holding, is raised then."""
    rule = RuleConfig("a", 1.0, 0.5, Severity.ALARM, clear_duration_s=0.0)
    mgr = AlertManager([rule])
    first = mgr.update(0.0, "a", {"c": 2.0})[0]
    shelved = mgr.shelve(1.0, first.alert_id, 5.0, who="op")
    assert [(e.kind, e.alert_id) for e in shelved] == [("shelved", first.alert_id)]
    assert mgr.shelved() == {"a": 6.0}
    events = feed(mgr, "a", [2.0, 3.0, 4.0, 5.9], [{"c": 0.0}, {"c": 2.0}, {"c": 2.0}, {"c": 2.0}])
    assert [e.kind for e in events] == ["cleared"]  # the re-raise at 3 s is held back
    events = mgr.update(6.0, "a", {"c": 2.0})
    assert [e.kind for e in events] == ["unshelved", "raised"]
    assert events[1].alert_id != first.alert_id and events[1].onset_s == pytest.approx(3.0)
    assert mgr.shelved() == {}
    # Expired while the condition had gone: unshelved, nothing raised.
    mgr.shelve(7.0, events[1].alert_id, 1.0)
    events = feed(mgr, "a", [7.5, 8.5], [{"c": 0.0}, {"c": 0.0}])
    assert [e.kind for e in events] == ["cleared", "unshelved"]
    assert mgr.shelve(9.0, 12345, 1.0) == [] and mgr.shelve(9.0, first.alert_id, 0.0) == []


def test_raise_scale_lifts_only_the_raise_level_of_that_update():
    # A known transient (a gate opening) must go 1.5x further to raise; a channel already
    # beyond stays beyond (the clear level is unchanged), and the next plain update raises.
    rule = RuleConfig("level", raise_level=1.0, clear_level=0.5, vote=2.0)
    mgr = AlertManager([rule])
    two = {"a": 1.2, "b": 1.3}
    assert mgr.update(0.0, "level", two, raise_scale=1.5) == []
    raised = mgr.update(0.1, "level", {"a": 1.6, "b": 1.55}, raise_scale=1.5)
    assert [e.kind for e in raised] == ["raised"] and raised[0].onset_s == 0.1
    mgr = AlertManager([rule])
    assert mgr.update(0.0, "level", two, raise_scale=math.inf) == []
    assert [e.kind for e in mgr.update(0.1, "level", two)] == ["raised"]


def _staged(stage_s: float = 0.3) -> AlertManager:
    """A warning at 1 and an alarm at 2 that follows it by ``stage_s``, as the quake rules."""
    return AlertManager([
        RuleConfig("warn", 1.0, 0.5, clear_duration_s=0.0),
        RuleConfig("alarm", 2.0, 0.5, Severity.ALARM, clear_duration_s=0.0,
                   stage_after="warn", stage_s=stage_s),
    ])  # fmt: skip


def _tick(mgr: AlertManager, t: float, value: float) -> list[tuple[str, str, float]]:
    """One tick: the warning first, then the alarm, on the same value (as the pipeline)."""
    events = mgr.update(t, "warn", {"c": value}) + mgr.update(t, "alarm", {"c": value})
    return [(e.rule, e.kind, e.t_s) for e in events]


def test_a_staged_alarm_waits_for_its_warning_to_stand_stage_s():
    # Both levels crossed on one tick: the alarm comes stage_s after the warning, with the
    # onset at the crossing; a warning already standing lets the alarm through at once.
    mgr = _staged()
    times = np.round(np.arange(0.0, 1.0, 0.1), 10)
    events = [e for t in times for e in _tick(mgr, float(t), 0.0 if t < 0.2 else 3.0)]
    assert events == [("warn", "raised", 0.2), ("alarm", "raised", 0.5)]
    assert mgr.rules["alarm"].onset_s == pytest.approx(0.2)
    mgr = _staged()
    events = [e for t in times for e in _tick(mgr, float(t), 1.5 if t < 0.6 else 3.0)]
    assert events == [("warn", "raised", 0.0), ("alarm", "raised", 0.6)]
    # stage_s = 0: the former behaviour, both on one tick
    mgr = _staged(0.0)
    events = [e for t in times for e in _tick(mgr, float(t), 0.0 if t < 0.2 else 3.0)]
    assert events == [("warn", "raised", 0.2), ("alarm", "raised", 0.2)]


def test_a_staged_alarm_is_never_more_than_stage_s_late():
    # A warning that never rises (its vote cannot be met) or is shelved must not hold the
    # alarm back: the alarm's own condition standing stage_s raises it.
    mgr = AlertManager([
        RuleConfig("warn", 1.0, 0.5, clear_duration_s=0.0, vote=2.0),
        RuleConfig("alarm", 2.0, 0.5, Severity.ALARM, clear_duration_s=0.0,
                   stage_after="warn", stage_s=0.3),
    ])  # fmt: skip
    times = np.round(np.arange(0.0, 1.0, 0.1), 10)
    events = [e for t in times for e in _tick(mgr, float(t), 0.0 if t < 0.4 else 3.0)]
    assert events == [("alarm", "raised", 0.7)]
    mgr = _staged()
    first = mgr.update(0.0, "warn", {"c": 1.5})[0]
    mgr.shelve(0.05, first.alert_id, 60.0)
    mgr.update(0.1, "warn", {"c": 0.0})  # cleared while shelved
    events = [e for t in times[2:] for e in _tick(mgr, float(t), 3.0)]
    # the shelved warning's re-raise at 0.2 s is not annunciated but still stages the alarm
    assert events == [("alarm", "raised", 0.5)]


def test_stage_after_must_name_a_rule():
    with pytest.raises(ValueError, match="stage_after 'nothing' is no rule"):
        AlertManager([RuleConfig("alarm", 2.0, 0.5, stage_after="nothing", stage_s=0.3)])
