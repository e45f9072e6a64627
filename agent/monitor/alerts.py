"""Alert rules with explicit raise/clear levels, and an alarm lifecycle like industrial systems.

Pure logic: values in, transitions out; no Zenoh, no Rerun. The detectors follow the shape of
ObsPy's ``trigger_onset`` (separate on and off thresholds), extended with what alarm management
practice (ISA-18.2 / EEMUA 191) expects of a plant alarm:

* hysteresis: an alert is raised when its value has stayed beyond ``raise_level`` for
  ``min_duration_s`` and cleared when it has stayed on the safe side of ``clear_level`` for
  ``clear_duration_s``;
* stages: a rule with ``stage_after`` (an alarm) is raised only once that rule (its warning) has
  been active for ``stage_s``, so the warning leads it; or once its own condition has held for
  ``stage_s``, so it is never more than ``stage_s`` late, whatever the warning does;
* severities ``advisory < warning < alarm``; alarms **latch**: a cleared alarm stays on the list
  until acknowledged, and an acknowledged alarm that is still active clears by itself;
* a vote across channels, so one loose sensor cannot raise a structure-wide alarm: each channel
  has its own hysteresis state and the rule is active while the weights of the channels beyond
  their raise level add up to ``vote``;
* an alarm-rate monitor: more than ``flood_count`` alarms in ``flood_window_s`` is a flood, reported
  as an alert of its own.

Every transition is an :class:`AlertEvent` carrying the onset time, the rule, the values that
triggered it and the channels, so a journal of events replays transition for transition.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum


class Severity(IntEnum):
    ADVISORY = 1
    WARNING = 2
    ALARM = 3

    @classmethod
    def parse(cls, text: str) -> Severity:
        try:
            return cls[str(text).upper()]
        except KeyError:
            names = ", ".join(s.name.lower() for s in cls)
            raise ValueError(f"severity {text!r} is not one of {names}") from None


@dataclass(frozen=True)
class RuleConfig:
    """One rule. ``above=True`` raises on high values (levels), ``False`` on low (stiffness)."""

    name: str
    raise_level: float
    clear_level: float
    severity: Severity = Severity.WARNING
    min_duration_s: float = 0.0
    clear_duration_s: float = 1.0
    above: bool = True
    vote: float = 0.0  # summed channel weight needed; 0 = any one channel
    weights: Mapping[str, float] = field(default_factory=dict)  # default weight 1
    description: str = ""
    stage_after: str = ""  # the rule whose alert must have stood stage_s before this raises
    stage_s: float = 0.0

    def __post_init__(self) -> None:
        for what in ("raise_level", "clear_level", "min_duration_s", "clear_duration_s", "vote",
                     "stage_s"):  # fmt: skip
            if not math.isfinite(getattr(self, what)):
                raise ValueError(f"rule {self.name!r}: {what} must be finite")
        if self.above and self.clear_level > self.raise_level:
            raise ValueError(f"rule {self.name!r}: clear_level must be <= raise_level")
        if not self.above and self.clear_level < self.raise_level:
            raise ValueError(f"rule {self.name!r}: clear_level must be >= raise_level")
        if min(self.min_duration_s, self.clear_duration_s, self.vote, self.stage_s) < 0:
            raise ValueError(f"rule {self.name!r}: durations and vote must not be negative")
        if self.stage_after == self.name:
            raise ValueError(f"rule {self.name!r}: stage_after cannot name the rule itself")


@dataclass(frozen=True)
class AlertEvent:
    """A transition of an alert: ``raised``, ``updated``, ``cleared``, ``acknowledged``,
    ``shelved``, ``unshelved``."""

    t_s: float
    kind: str
    rule: str
    severity: Severity
    alert_id: int
    onset_s: float
    values: dict[str, float]
    channels: tuple[str, ...]
    message: str = ""


@dataclass
class _ChannelState:
    beyond: bool = False


class Rule:
    """Hysteresis detector for one rule over any number of channels (with a weighted vote)."""

    def __init__(self, config: RuleConfig) -> None:
        self.config = config
        self._channels: dict[str, _ChannelState] = {}
        self.condition = False  # vote satisfied right now
        self._since: float | None = None  # when the condition last changed
        self.active = False
        self.onset_s = math.nan
        self.raised_s = math.nan
        self.peak: dict[str, float] = {}

    def _beyond(self, value: float, level: float) -> bool:
        return value > level if self.config.above else value < level

    def update(
        self,
        t_s: float,
        values: Mapping[str, float],
        raise_scale: float = 1.0,
        stage_ready: bool = True,
    ) -> str | None:
        """Feed the latest value per channel. A non-finite value means "no data": the channel
        stops voting until a finite value comes back (a dead sensor cannot hold an alert up).
        ``raise_scale`` (>= 1) multiplies the raise level of an ``above`` rule for this update
        only (a known transient, such as a gate opening, must go further to raise); the clear
        level stays. ``stage_ready``: whether the rule this one follows (``stage_after``) has
        stood ``stage_s``; if not, the condition must hold ``stage_s`` itself.

        Returns ``"raise"``, ``"clear"`` or ``"update"`` when the alert changes, else ``None``.
        """
        c = self.config
        level = c.raise_level * raise_scale if c.above else c.raise_level
        for ch, v in values.items():
            st = self._channels.setdefault(ch, _ChannelState())
            if not math.isfinite(v):
                st.beyond = False
                continue
            if not st.beyond and self._beyond(v, level):
                st.beyond = True
            elif st.beyond and not self._beyond(v, c.clear_level):
                st.beyond = False
        weight = sum(c.weights.get(ch, 1.0) for ch, st in self._channels.items() if st.beyond)
        condition = weight > 0 and weight >= c.vote
        if condition != self.condition:
            self.condition = condition
            self._since = t_s
        # Times come as floats (block times); a nanosecond of slack keeps 0.1 s steps exact.
        held = t_s - (self._since if self._since is not None else t_s) + 1e-9
        if self.active:
            for ch, v in values.items():
                if math.isfinite(v) and self._channels.get(ch, _ChannelState()).beyond:
                    worse = (
                        v > self.peak.get(ch, -math.inf)
                        if c.above
                        else (v < self.peak.get(ch, math.inf))
                    )
                    if worse:
                        self.peak[ch] = float(v)
            if not condition and held >= c.clear_duration_s:
                self.active = False
                return "clear"
            return None
        hold_s = c.min_duration_s if stage_ready else max(c.min_duration_s, c.stage_s)
        if condition and held >= hold_s:
            self.active = True
            self.onset_s = self._since if self._since is not None else t_s
            self.raised_s = t_s
            self.peak = {
                ch: float(values[ch])
                for ch, st in self._channels.items()
                if st.beyond and ch in values and math.isfinite(values[ch])
            }
            return "raise"
        return None

    def channels_beyond(self) -> tuple[str, ...]:
        return tuple(sorted(ch for ch, st in self._channels.items() if st.beyond))


@dataclass
class Alert:
    alert_id: int
    rule: str
    severity: Severity
    onset_s: float
    active: bool = True
    acknowledged: bool = False
    cleared_s: float | None = None
    values: dict[str, float] = field(default_factory=dict)
    channels: tuple[str, ...] = ()

    @property
    def on_list(self) -> bool:
        """Still listed for the operator: active, or a cleared alarm not yet acknowledged."""
        return self.active or (self.severity == Severity.ALARM and not self.acknowledged)


FLOOD_RULE = "alarm_flood"


class AlertManager:
    """Runs the rules, keeps the alert list and the journal, watches the alarm rate."""

    def __init__(
        self,
        rules: list[RuleConfig],
        flood_count: int = 10,
        flood_window_s: float = 600.0,
        history: int = 1000,
    ) -> None:
        names = [r.name for r in rules]
        if len(set(names)) != len(names):
            raise ValueError(f"rule names must be unique: {names}")
        for r in rules:
            if r.stage_after and r.stage_after not in names:
                raise ValueError(f"rule {r.name!r}: stage_after {r.stage_after!r} is no rule")
        self.rules = {r.name: Rule(r) for r in rules}
        self.alerts: dict[int, Alert] = {}
        self.journal: deque[AlertEvent] = deque(maxlen=history)
        self._by_rule: dict[str, int] = {}
        self._next_id = 1
        self._alarm_times: deque[float] = deque()
        self.flood_count = flood_count
        self.flood_window_s = flood_window_s
        self._flood_id: int | None = None
        # ISA-18.2 shelving: rule -> (until, the alert shelved); a raise of a shelved rule is
        # held back until the shelf expires, and raised then if its condition still holds.
        self._shelved: dict[str, tuple[float, Alert]] = {}
        self._recent: dict[int, Alert] = {}  # the last alerts raised, also once off the list

    def update(
        self, t_s: float, rule: str, values: Mapping[str, float], raise_scale: float = 1.0
    ) -> list[AlertEvent]:
        """Feed one rule's current values at time ``t_s`` (s); returns the transitions.
        ``raise_scale``: :meth:`Rule.update`."""
        r = self.rules[rule]
        change = r.update(t_s, values, raise_scale, self._stage_ready(t_s, r.config))
        events: list[AlertEvent] = []
        if change == "raise" and rule in self._shelved:
            pass  # not annunciated while shelved: raised at expiry if it still holds
        elif change == "raise":
            events.append(self._raise(t_s, r))
        elif change == "clear":
            events += self._clear(t_s, rule)
        elif r.active and rule in self._by_rule:
            alert = self.alerts[self._by_rule[rule]]
            channels = tuple(sorted(set(alert.channels) | set(r.channels_beyond())))
            if channels != alert.channels:
                alert.channels = channels
                alert.values.update(r.peak)
                events.append(self._event(t_s, "updated", alert, "more channels joined"))
        self._record(events, t_s)
        return events

    def _stage_ready(self, t_s: float, c: RuleConfig) -> bool:
        """Whether the rule ``c`` follows has been active for ``c.stage_s`` at ``t_s`` (its
        state, so a shelved warning still stages the alarm); True for a rule with no stage."""
        if not c.stage_after:
            return True
        lead = self.rules[c.stage_after]
        # a nanosecond of slack, as for the holds: 0.1 s ticks add up exactly
        return lead.active and t_s - lead.raised_s + 1e-9 >= c.stage_s

    def _raise(self, t_s: float, r: Rule) -> AlertEvent:
        c = r.config
        alert = Alert(
            self._next_id,
            c.name,
            c.severity,
            r.onset_s,
            values=dict(r.peak),
            channels=r.channels_beyond(),
        )
        self._next_id += 1
        self.alerts[alert.alert_id] = alert
        self._recent[alert.alert_id] = alert
        if len(self._recent) > 1000:
            del self._recent[next(iter(self._recent))]
        self._by_rule[c.name] = alert.alert_id
        event = self._event(t_s, "raised", alert, c.description)
        if c.severity == Severity.ALARM:
            self._count_alarm(t_s)
        return event

    def _clear(self, t_s: float, rule: str) -> list[AlertEvent]:
        alert_id = self._by_rule.pop(rule, None)
        if alert_id is None:
            return []
        alert = self.alerts[alert_id]
        alert.active = False
        alert.cleared_s = t_s
        if not alert.on_list:
            del self.alerts[alert_id]
        return [self._event(t_s, "cleared", alert, "")]

    def acknowledge(
        self, t_s: float, alert_id: int | None = None, who: str = ""
    ) -> list[AlertEvent]:
        """Acknowledge one alert (or all with ``None``); returns the transitions."""
        ids = [alert_id] if alert_id is not None else list(self.alerts)
        events = []
        for i in ids:
            alert = self.alerts.get(i)
            if alert is None or alert.acknowledged:
                continue
            alert.acknowledged = True
            events.append(self._event(t_s, "acknowledged", alert, who))
            if not alert.on_list:
                del self.alerts[i]
        self._record(events, t_s)
        return events

    def shelve(
        self, t_s: float, alert_id: int, duration_s: float, who: str = ""
    ) -> list[AlertEvent]:
        """Shelve an alert's rule for ``duration_s`` (ISA-18.2: an operator suppresses a
        nuisance alarm for a limited time; it unshelves by itself at expiry, and is raised then
        if its condition still holds). Returns the ``shelved`` transition, or nothing for an
        unknown alert, a non-positive duration or the flood alert. A recent alert that is
        off the list already (cleared and acknowledged) can be shelved: its rule chatters."""
        alert = self.alerts.get(alert_id) or self._recent.get(alert_id)
        if alert is None or not duration_s > 0 or alert.rule == FLOOD_RULE:
            return []
        until = t_s + duration_s
        self._shelved[alert.rule] = (until, alert)
        events = [self._event(t_s, "shelved", alert, f"{who} until {until:.1f} s".strip())]
        self._record(events, t_s)
        return events

    def shelved(self) -> dict[str, float]:
        """Shelved rules and when their shelf expires (s)."""
        return {rule: until for rule, (until, _) in self._shelved.items()}

    def _unshelve_due(self, t_s: float) -> list[AlertEvent]:
        events: list[AlertEvent] = []
        for rule, (until, alert) in list(self._shelved.items()):
            if t_s < until:
                continue
            del self._shelved[rule]
            events.append(self._event(t_s, "unshelved", alert, "shelf expired"))
            r = self.rules.get(rule)
            if r is not None and r.active and rule not in self._by_rule:
                events.append(self._raise(t_s, r))
        return events

    def _count_alarm(self, t_s: float) -> None:
        self._alarm_times.append(t_s)

    def _flood_check(self, t_s: float) -> list[AlertEvent]:
        while self._alarm_times and self._alarm_times[0] < t_s - self.flood_window_s:
            self._alarm_times.popleft()
        n = len(self._alarm_times)
        if self._flood_id is None and n > self.flood_count:
            alert = Alert(
                self._next_id,
                FLOOD_RULE,
                Severity.WARNING,
                t_s,
                values={"alarms_in_window": float(n)},
            )
            self._next_id += 1
            self.alerts[alert.alert_id] = alert
            self._flood_id = alert.alert_id
            return [
                self._event(
                    t_s, "raised", alert, f"{n} alarms in {self.flood_window_s:g} s: alarm flood"
                )
            ]
        if self._flood_id is not None and n <= self.flood_count // 2:
            alert = self.alerts.pop(self._flood_id)
            alert.active = False
            self._flood_id = None
            return [self._event(t_s, "cleared", alert, "alarm rate back to normal")]
        return []

    def _record(self, events: list[AlertEvent], t_s: float) -> None:
        if self._shelved:
            events += self._unshelve_due(t_s)
        events += self._flood_check(t_s)  # every update, so a flood also clears on time
        self.journal.extend(events)

    def _event(self, t_s: float, kind: str, alert: Alert, message: str) -> AlertEvent:
        return AlertEvent(
            t_s=t_s,
            kind=kind,
            rule=alert.rule,
            severity=alert.severity,
            alert_id=alert.alert_id,
            onset_s=alert.onset_s,
            values=dict(alert.values),
            channels=alert.channels,
            message=message,
        )

    def active_alerts(self) -> list[Alert]:
        return sorted((a for a in self.alerts.values() if a.on_list), key=lambda a: a.alert_id)
