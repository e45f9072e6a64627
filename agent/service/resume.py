"""Taking over after a restart: a previous agent life's alerts, and a warm-up without false raises.

A restarted agent (or one started mid-run) reads back the alerts its previous life left listed
(from its own journal MCAP, or from a retained history such as ``siloquake record
--serve-history``), keeps their ids, and holds back raises while its filters and identification
settle (:class:`ResumeGuard`). Nothing here touches Zenoh; ``agent/service/runtime.py`` wires it in.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from agent.monitor.alerts import AlertEvent, Severity
from drivers import wire

WARMUP_S = 10.0  # acquisition time after a mid-run (re)start in which a raise may be an alert
# of the previous life continuing (adopted under its old id instead of raised again)
HOLD_S = 3.0  # raises held back after a mid-run start: the load shares are still being learnt
# (mass_degraded), and channels not yet heard from counted as silent (sensor_health for ~2.2 s,
# measured, until the data-quality monitor stopped counting them); the level rules cannot rise
# before their filters settle (~4 s) anyway
# Rules fed by the support monitor: its identification, started afresh mid-discharge (and in a
# quake), raised transient stiffness_loss / support_residual alerts lasting up to 12 s (measured).
MONITOR_RULES = frozenset({"stiffness_loss", "support_residual"})
MONITOR_WARMUP_S = 20.0


@dataclass
class RestoredAlert:
    """An alert of a previous agent life, rebuilt from its journal (times in ns, run clock)."""

    alert_id: int
    rule: str
    severity: Severity
    onset_ns: int
    active: bool
    acknowledged: bool
    channels: tuple[str, ...] = ()
    values: dict[str, float] = field(default_factory=dict)

    @property
    def on_list(self) -> bool:
        return self.active or (self.severity == Severity.ALARM and not self.acknowledged)


def restore_alerts(records: list) -> dict[int, RestoredAlert]:
    """The alerts still listed at the end of a journal (decoded ``AlertRecord`` messages).

    Active alerts, and cleared alarms not yet acknowledged (they latch); keyed by alert id.
    """
    alerts: dict[int, RestoredAlert] = {}
    for r in records:
        aid = int(r.alert_id)
        a = alerts.get(aid)
        if a is None:
            try:
                severity = Severity.parse(r.severity)
            except ValueError:
                continue
            a = alerts[aid] = RestoredAlert(aid, r.rule, severity, int(r.onset_ns), True, False)
        if r.kind in ("raised", "updated"):
            a.channels = tuple(r.channels) or a.channels
            a.values.update(dict(zip(r.value_names, r.values, strict=True)))
        elif r.kind == "cleared":
            a.active = False
        elif r.kind == "acknowledged":
            a.acknowledged = True
    return {aid: a for aid, a in alerts.items() if a.on_list}


def read_journal(path: str | Path) -> tuple[list[bytes], str]:
    """Alert records of an existing journal MCAP (also of one whose agent was killed).

    Returns the payloads in file order and a one-line account of what was read.
    """
    from replay.mcap_reader import Recording

    p = Path(path)
    if not p.exists() or p.stat().st_size == 0:
        return [], f"no journal at {p}"
    payloads = []
    with Recording(str(p)) as rec:
        for m in rec.messages(include_raw=False):
            if m.key.endswith("/agent/alert/event"):
                try:
                    wire.decode_alert(m.payload)
                except wire.WireError:
                    continue
                payloads.append(bytes(m.payload))
        status = rec.recovery.summary_line()
    return payloads, f"{len(payloads)} alert records from {p} ({status})"


def dedupe_records(payloads: list[bytes]) -> list[bytes]:
    """Drop repeated records (several retained sources may answer the same history query)."""
    seen: set[bytes] = set()
    out = []
    for p in payloads:
        if p not in seen:
            seen.add(p)
            out.append(p)
    return out


class ResumeGuard:
    """Keeps a restarted (or mid-run started) agent from raising a false alarm burst.

    Two things go wrong when the agent starts in the middle of a run: its filters, levels and
    identification settle from nothing (transient raises), and the conditions of alerts its
    previous life had already raised are seen again as new. Times are acquisition time after
    the first block:

    * a raise within ``hold_s`` (``monitor_warmup_s`` for the rules of the support monitor,
      whose identification settles longer) is held; if it clears again within that time it was
      a start-up transient and is dropped;
    * a raise (held or not) within ``warmup_s`` (``monitor_warmup_s``) whose rule had an alert
      listed before the restart is that alert continuing: adopted (its events carry the old id
      and onset; no new raise; acknowledged already if it was);
    * any other raise goes out: at once after the hold, or at its end, marked as such.

    So a genuinely new alarm is late by at most ``hold_s`` (the level alarms need ~4 s to rise
    from a cold start anyway), not by the whole adoption window. A restored alert whose rule has
    not come back by the end of its window is cleared then. Acknowledgements of restored ids are
    honoured. Pure logic: events in, events out.
    """

    def __init__(
        self,
        restored: dict[int, RestoredAlert],
        start_ns: int,
        first_s: float,
        warmup_s: float = WARMUP_S,
        monitor_warmup_s: float = MONITOR_WARMUP_S,
        hold_s: float = HOLD_S,
    ) -> None:
        self.restored = dict(restored)
        self.start_ns = start_ns
        self.until_s = first_s + warmup_s
        self.hold_until_s = first_s + min(hold_s, warmup_s)
        self.monitor_until_s = first_s + max(monitor_warmup_s, warmup_s)
        self._settled: set[int] = set()  # restored ids whose warm-up has been decided
        self.warming = True
        self.map: dict[int, int] = {}  # new id -> restored id
        self._held: dict[int, list[AlertEvent]] = {}
        self.suppressed = 0  # start-up transients dropped
        self.adopted = 0

    def _onset_s(self, a: RestoredAlert) -> float:
        return (a.onset_ns - self.start_ns) / 1e9 if a.onset_ns else math.nan

    def _translate(self, e: AlertEvent) -> AlertEvent:
        old = self.map.get(e.alert_id)
        if old is None:
            return e
        a = self.restored.get(old)
        onset = self._onset_s(a) if a is not None else e.onset_s
        return dataclasses.replace(e, alert_id=old, onset_s=onset)

    def deadline_s(self, rule: str) -> float:
        """End of the adoption window of ``rule`` (rules of the support monitor settle longer)."""
        return self.monitor_until_s if rule in MONITOR_RULES else self.until_s

    def hold_deadline_s(self, rule: str) -> float:
        """End of the time in which raises of ``rule`` are held back."""
        return self.monitor_until_s if rule in MONITOR_RULES else self.hold_until_s

    def _adopt(self, t_s: float, new_id: int, rule: str, manager) -> bool:
        """Take the raise ``new_id`` as a restored alert of ``rule`` continuing, if one is
        listed and not taken yet."""
        old = next(
            (a for a in self.restored.values() if a.rule == rule and a.on_list
             and a.alert_id not in self.map.values()),
            None,
        )  # fmt: skip
        if old is None:
            return False
        self.map[new_id] = old.alert_id
        old.active = True
        self.adopted += 1
        if old.acknowledged:
            manager.acknowledge(t_s, new_id, who="restored")  # already acknowledged
        return True

    def filter(self, t_s: float, events: list[AlertEvent], manager) -> list[AlertEvent]:
        """Pass ``events`` (of ``manager``, an ``AlertManager``) through; ``t_s``: data time."""
        out: list[AlertEvent] = []
        for e in events:
            held = e.alert_id in self._held
            if held or (e.kind == "raised" and e.t_s < self.hold_deadline_s(e.rule)):
                self._held.setdefault(e.alert_id, []).append(e)
                continue
            if (
                e.kind == "raised"
                and e.t_s < self.deadline_s(e.rule)
                and self._adopt(t_s, e.alert_id, e.rule, manager)
            ):
                continue  # the restored alert goes on under its old id: no new raise
            out.append(self._translate(e))
            if e.kind == "cleared" and e.alert_id in self.map:
                a = self.restored.get(self.map[e.alert_id])
                if a is not None:
                    a.active = False
        if self.warming:
            out += self._decide(t_s, manager)
        return out

    def _decide(self, t_s: float, manager) -> list[AlertEvent]:
        """Settle every held raise and restored alert whose time is up."""
        out: list[AlertEvent] = []
        ready = [i for i, h in self._held.items() if t_s >= self.hold_deadline_s(h[0].rule)]
        for new_id in ready:
            held = self._held.pop(new_id)
            alert = manager.alerts.get(new_id)
            if alert is None or not alert.active:
                self.suppressed += 1
                continue
            if self._adopt(t_s, new_id, alert.rule, manager):
                continue
            raised = held[0]
            out.append(
                dataclasses.replace(
                    raised,
                    t_s=t_s,
                    message=(raised.message + " " if raised.message else "")
                    + "(held back at the start of an agent started mid-run)",
                )
            )
        adopted = set(self.map.values())
        for a in self.restored.values():
            if (
                a.alert_id not in self._settled
                and t_s >= self.deadline_s(a.rule)
                and not any(h[0].rule == a.rule for h in self._held.values())
            ):
                self._settled.add(a.alert_id)
                if a.active and a.alert_id not in adopted:
                    a.active = False
                    out.append(self._restored_event(t_s, a, "cleared", "not active after restart"))
        self.warming = bool(self._held) or t_s < self.monitor_until_s
        return out

    def _restored_event(self, t_s: float, a: RestoredAlert, kind: str, msg: str) -> AlertEvent:
        return AlertEvent(
            t_s=t_s,
            kind=kind,
            rule=a.rule,
            severity=a.severity,
            alert_id=a.alert_id,
            onset_s=self._onset_s(a),
            values=dict(a.values),
            channels=a.channels,
            message=msg,
        )

    def acknowledge(self, t_s: float, alert_id: int | None, who: str, manager) -> list:
        """Route an acknowledgement (None: all) to the new manager and the restored alerts."""
        inverse = {old: new for new, old in self.map.items()}
        if alert_id is not None and alert_id in inverse:
            return [self._translate(e) for e in manager.acknowledge(t_s, inverse[alert_id], who)]
        events: list[AlertEvent] = []
        for a in list(self.restored.values()):
            if a.alert_id in inverse or a.acknowledged or alert_id not in (None, a.alert_id):
                continue
            a.acknowledged = True
            events.append(self._restored_event(t_s, a, "acknowledged", who))
        if alert_id is None or not events:
            events += [self._translate(e) for e in manager.acknowledge(t_s, alert_id, who)]
        return events


JOURNAL_CONTENT = "siloquake agent alert journal"  # the journal's siloquake.recording content


def open_journal(path: Path, previous: list[bytes]):
    """Open the journal MCAP, carrying over ``previous`` records (a restart's earlier life).

    MCAP files cannot be appended to, so the previous records are written into a new file
    beside it which then replaces the old one (atomically; a crash leaves one or the other).
    """
    from replay.mcap_writer import RecordingWriter

    if path.exists() and path.stat().st_size > 0:
        try:
            kept, how = read_journal(path)
        except Exception as exc:  # noqa: BLE001 - not an MCAP at all: still never destroyed
            kept, how = [], f"unreadable: {exc}"
        missing = set(kept) - set(previous)
        if not kept or missing:
            # A corrupt or foreign file, or records this life does not carry over: the user's
            # bytes are kept under a new name, never replaced by an empty journal.
            stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
            aside = path.with_name(f"{path.stem}.{stamp}.{os.getpid()}.aside{path.suffix}")
            os.replace(path, aside)
            print(
                f"agent: the journal {path} was not taken over ({how}; "
                f"{len(missing)} of its records not carried over): moved aside to {aside}; "
                "a new journal is started",
                file=sys.stderr,
                flush=True,
            )
    target = path if not previous else path.with_name(path.name + ".new")
    writer = RecordingWriter(
        str(target), flush_every_s=None, recording={"content": JOURNAL_CONTENT}
    )
    if previous:
        for p in previous:
            rec = wire.decode_alert(p)
            writer.write_record(
                wire.alert_key(rec.bin_id),
                p,
                int(rec.t_ns),
                wire.ALERT_RECORD_TYPE,
                durable=False,
            )
        writer.flush()
        os.replace(target, path)
        writer.path = str(path)
    return writer
