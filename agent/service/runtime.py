"""The agent process: a bin's streams in over Zenoh, the pipeline, results and alerts out.

Everything heavy happens on this module's own loop, never in a Zenoh callback: samples wait in
Zenoh FIFO channels, acknowledgements and history queries are queued or answered from a copy.
Results are published under ``silo/<bin>/agent/...`` in the wire contract's encoding, alert
transitions also go to an MCAP journal, and each :class:`agent.monitor.pipeline.Step` is handed to
an optional viewer that must not block (``submit``).
"""

from __future__ import annotations

import math
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np
import zenoh

from agent.monitor.admission import Admission, Refusals, channel_problem
from agent.monitor.alerts import AlertEvent, Severity
from agent.monitor.config import (
    DESCRIBED_BIN_FIELDS,
    AgentConfig,
    ConfigError,
    bin_differences,
    bin_from_description,
)
from agent.monitor.pipeline import (
    LEVEL_WINDOW_S,
    RULE_TICK_S,
    STRAGGLER_BLOCKS,
    BinPipeline,
    Step,
)
from agent.service.resume import (
    MONITOR_RULES,
    MONITOR_WARMUP_S,
    WARMUP_S,
    ResumeGuard,
    dedupe_records,
    open_journal,
    read_journal,
    restore_alerts,
)
from drivers import wire
from drivers.publisher import declare_cached, fetch_metadata
from drivers.transport import PayloadSubscription, Received, fetch_cached

STATUS_EVERY_S = 0.5  # wall seconds between refreshes of the status answered to queries


JOURNAL_KEPT = 10_000  # alert transitions kept in memory and answered by the history query
MAX_CHANNELS = 512  # channels one bin's agent takes on; announcements beyond are refused
QUARANTINE_S = 10.0  # wall seconds a channel whose block raised an error is not processed
REPORT_EVERY_S = 10.0  # wall seconds between two console summaries of refused input
ALERTS_CACHED = 1000  # alert records the alert stream's publisher keeps for late subscribers
# Results (series, health, spectra) kept per key: a few seconds, enough for a router blip
# (30 s of every result key, HHT spectra included, would hold tens of MB in the agent).
RESULTS_CACHED = 50
# Input payloads taken from the subscription per pass. An agent that lags (catching up after a
# stall, a replay at max speed) would otherwise copy the whole backlog out of Zenoh's bounded
# FIFO into Python at once (the 60 s replay of bench/agent_rtf.py: ~8 MB more peak RSS); at
# real time a pass takes one read's 21 blocks, far fewer.
DRAIN_MAX = 256
OVERLAP_S = 10.0  # wall seconds a live block is checked against the backfill read at start


class Viewer(Protocol):
    def submit(self, step: Step) -> None: ...

    def close(self) -> None: ...


@dataclass
class AgentSummary:
    """What a run of the agent saw: for the console and for tests."""

    blocks: int = 0
    bad_payloads: int = 0
    # Bounded, so a months-long run cannot grow memory; the MCAP journal keeps everything.
    journal: deque[AlertEvent] = field(default_factory=lambda: deque(maxlen=JOURNAL_KEPT))
    quality: deque[str] = field(default_factory=lambda: deque(maxlen=1000))
    peak_quake_rms_m_s2: dict[str, float] = field(default_factory=dict)
    peak_ppv_m_s: dict[str, float] = field(default_factory=dict)
    latest: dict[str, float] = field(default_factory=dict)
    start_ns: int | None = None
    processing_s: float = 0.0
    # Input the admission refused (unknown keys, blocks at odds with their metadata) and errors
    # contained to one channel: counted per key and reason, in bounded state.
    refused: Refusals = field(default_factory=Refusals)
    channel_errors: int = 0
    # Blocks missed that Zenoh's backfill (drivers' caches) could not recover.
    unrecovered: int = 0
    # Errors of the viewer (an .rrd that could not be written, a lost viewer), first 20.
    viewer_errors: list[str] = field(default_factory=list)

    def alarms(self) -> list[AlertEvent]:
        return [e for e in self.journal if e.kind == "raised" and e.severity == Severity.ALARM]


def alert_record(bin_id: str, start_ns: int, e: AlertEvent, prev_sha256: bytes = b"") -> bytes:
    """An alert transition as an ``AlertRecord``, chained to the journal's previous record by
    ``prev_sha256`` (``wire.chain_hash`` of it; empty for the first)."""
    names = sorted(e.values)
    return wire.encode_record(
        wire.AlertRecordMsg(
            bin_id=bin_id,
            t_ns=start_ns + round(e.t_s * 1e9),
            kind=e.kind,
            rule=e.rule,
            severity=e.severity.name.lower(),
            alert_id=e.alert_id,
            onset_ns=start_ns + round(e.onset_s * 1e9) if np.isfinite(e.onset_s) else 0,
            value_names=names,
            values=[float(e.values[n]) for n in names],
            channels=list(e.channels),
            message=e.message,
            prev_sha256=prev_sha256,
        )
    )


class AgentRuntime:
    """Run one bin's agent on a Zenoh session until stopped, idle, or a duration has passed.

    With ``session=None`` nothing of Zenoh is declared and nothing is published: the caller
    feeds the recorded payloads (:mod:`agent.service.offline`), and the same code builds and
    journals the alert records as live.
    """

    def __init__(
        self,
        session: zenoh.Session | None,
        bin_id: str,
        config: AgentConfig,
        make_viewer: Callable[[list[wire.ChannelInfo], int], Viewer] | None = None,
        journal_path: str | Path | None = None,
        hht: bool = True,
        publish: bool = True,
        metadata_timeout_s: float = 10.0,
        resume: bool = True,
        history_timeout_s: float = 2.0,
        console: Callable[[str], None] | None = None,
        bin_source: str | None = None,
    ) -> None:
        self.session = session
        # Where the [bin] comes from: "drivers" (no --config: the drivers' RunInfo.bin where
        # they describe it, else the configured default), "config" (--config: it wins, a
        # drivers' description that differs raises rule bin_description), None: as given.
        if bin_source not in (None, "drivers", "config"):
            raise ValueError(f"bin_source must be None, 'drivers' or 'config', got {bin_source!r}")
        self.bin_source = bin_source
        self.console = console or _to_stderr  # operator messages that are not alerts
        self.bin_id = wire.check_name("bin_id", bin_id)
        self.config = config
        self.make_viewer = make_viewer
        self.viewer: Viewer | None = None
        self.hht = hht
        self.publish = publish
        self.metadata_timeout_s = metadata_timeout_s
        self.summary = AgentSummary()
        self.pipeline: BinPipeline | None = None
        self._stop = threading.Event()
        # (alert id, who, note, action, duration): bounded against a flood of acks
        self._acks: deque[tuple[int, str, str, str, float]] = deque(maxlen=1000)
        self._history: deque[bytes] = deque(maxlen=JOURNAL_KEPT)
        self._history_lock = threading.Lock()
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._seqs: dict[str, int] = {}
        self._encoders: dict[tuple[str, str, float], wire.StreamEncoder] = {}  # per series
        self._unknown = False  # data came on a key whose channel is not known (yet)
        self._refused_meta: set[str] = set()
        # Metadata announced before any data: the data subscription is declared only once some
        # is known, so a publisher waiting for a subscriber (a max-speed replay) cannot send
        # its blocks, and end, before this agent asked for their channels.
        self._announced: list[wire.ChannelInfo] = []
        self._runs: list[wire.RunInfo] = []
        self._meta_waiting_since = time.monotonic()
        self._backfill: list = []  # the drivers' cached blocks, read at the start
        self._overlap: set[bytes] | None = None  # their payloads and the first live ones ...
        self._backfilled: set[bytes] = set()  # ... once processed: a live copy is skipped
        self._backfilled_until = -math.inf
        self._unrecovered_told = -math.inf
        self._meta_told = time.monotonic()
        self.admission = Admission()
        self._by_key: dict[str, wire.ChannelInfo] = {}  # admitted channels by data key
        self._quarantine: dict[str, float] = {}  # key -> monotonic time its processing resumes
        # admitted blocks of the read under way, processed together (_flush_batch)
        self._batch: list[wire.Block] = []
        self._batch_keys: set[str] = set()
        self._reported = -math.inf  # the first refusal is reported at once, then rate-limited
        self._meta_asked = 0.0
        self._meta = _MetadataWorker(session, bin_id, timeout_s=2.0)
        self._closed = False
        self._journal = None
        self.guard: ResumeGuard | None = None
        # A restarted agent takes over the alerts of its previous life: from its own journal,
        # else from whatever retains the history on Zenoh (siloquake record --serve-history).
        previous: list[bytes] = []
        if resume:
            previous, how = self._previous_history(journal_path, history_timeout_s)
            if previous:
                self.summary.quality.append(f"resumed: {how}")
        self.restored = restore_alerts([wire.decode_alert(p) for p in previous])
        self._history.extend(previous)
        if journal_path is not None:
            self._journal = open_journal(Path(journal_path), previous)
        self._sub = self._ack_sub = self._ack_q = self._hist_q = self._status_q = None
        self._user_ack_sub = self._user_ack_q = None
        if session is not None:
            self._ack_sub = session.declare_subscriber(wire.ack_key(self.bin_id), self._on_ack_put)
            self._ack_q = session.declare_queryable(wire.ack_key(self.bin_id), self._on_ack_query)
            users = wire.ack_key(self.bin_id) + "/*"  # operators' own keys (wire.user_ack_key)
            self._user_ack_sub = session.declare_subscriber(users, self._on_ack_put)
            self._user_ack_q = session.declare_queryable(users, self._on_ack_query)
            self._hist_q = session.declare_queryable(
                wire.alert_history_key(self.bin_id), self._on_history
            )
        # Fleet view (siloquake status): a snapshot made on the loop, answered from a copy.
        self._started_ns = time.time_ns()
        self._status_blocks = -1
        self._last_data_wall_ns = 0
        self._status_made = -math.inf
        self._mass_t_s = math.nan
        self._status = self.status_record()
        if session is not None:
            self._status_q = session.declare_queryable(
                wire.status_key(self.bin_id), self._on_status
            )

    # ------------------------------------------------------------ Zenoh callbacks (cheap only)
    def _queue_ack(self, payload: bytes, key: str = "") -> str:
        # On an operator's own key (silo/<bin>/agent/alert/ack/<user>, writable by that user
        # alone under the access control) the user is the key's, whatever the payload says.
        user = key.rsplit("/", 1)[-1] if key.count("/") == 5 else ""
        try:
            ack = wire.decode_ack(payload)
            if user:
                wire.check_name("user", user)
        except wire.WireError as exc:
            return f"refused: {exc}"
        who = ack.who or "operator"
        note = ack.note
        if user:
            note = note if ack.who in ("", user) else f"{note} (payload said {ack.who!r})".strip()
            who = user
        self._acks.append((int(ack.alert_id), who, note, ack.action, float(ack.duration_s)))
        return "queued"

    def _on_ack_put(self, sample: zenoh.Sample) -> None:
        self._queue_ack(sample.payload.to_bytes(), str(sample.key_expr))

    def _on_ack_query(self, query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        query.reply(query.key_expr, self._queue_ack(payload, str(query.key_expr)).encode())

    def _on_history(self, query: zenoh.Query) -> None:
        with self._history_lock:
            records = list(self._history)
        for rec in records:
            query.reply(query.key_expr, rec, encoding=wire.ENCODINGS[wire.ALERT_RECORD_TYPE])

    def _on_status(self, query: zenoh.Query) -> None:
        query.reply(
            wire.status_key(self.bin_id),
            self._status,
            encoding=wire.ENCODINGS[wire.BIN_STATUS_TYPE],
        )

    # ------------------------------------------------------------ fleet status
    def status_record(self) -> bytes:
        """The bin's ``BinStatus`` now (loop thread): state, mass and flow with their 1-sigma,
        listed alerts, channel counts. Mass and flow are NaN until estimated."""
        pipe = self.pipeline
        latest = pipe.latest if pipe is not None else {}
        nan = math.nan
        if self.summary.blocks != self._status_blocks:
            self._status_blocks = self.summary.blocks
            self._last_data_wall_ns = time.time_ns() if self.summary.blocks else 0
        state = "waiting"
        alerts = []
        channels = bad = 0
        t_ns = 0
        if pipe is not None:
            from agent.monitor.mass import STATE_NAMES
            from agent.monitor.quality import BAD_STATES

            code = latest.get("state")
            state = "unknown" if code is None else STATE_NAMES.get(int(code), "unknown")
            start_ns = pipe.start_ns or 0
            t_ns = start_ns + round(self._data_time_s() * 1e9)
            channels = len(pipe.infos)
            bad = sum(pipe.quality.state(i.key) in BAD_STATES for i in pipe.infos.values())
            for a in pipe.alerts.active_alerts():
                names = sorted(a.values)
                alerts.append(
                    wire.AlertRecordMsg(
                        schema_version=wire.SCHEMA_VERSION,
                        bin_id=self.bin_id,
                        t_ns=start_ns + round((a.cleared_s or a.onset_s) * 1e9),
                        kind="active" if a.active else "latched",
                        rule=a.rule,
                        severity=a.severity.name.lower(),
                        alert_id=a.alert_id,
                        onset_ns=start_ns + round(a.onset_s * 1e9),
                        value_names=names,
                        values=[float(a.values[n]) for n in names],
                        channels=list(a.channels),
                    )
                )
        msg = wire.BinStatusMsg(
            bin_id=self.bin_id,
            t_ns=t_ns,
            wall_ns=time.time_ns(),
            state=state,
            ore_mass_kg=latest.get("ore_mass", nan),
            ore_mass_sigma_kg=latest.get("ore_mass_sigma", nan),
            flow_kg_s=latest.get("flow", nan),
            flow_sigma_kg_s=latest.get("flow_sigma", nan),
            channels=channels,
            channels_bad=bad,
            blocks=self.summary.blocks,
            last_data_wall_ns=self._last_data_wall_ns,
            agent_started_ns=self._started_ns,
            software_version=wire.software_version(),
            natural_freq_hz=latest.get("natural_freq", nan),
            mass_t_ns=(pipe.start_ns or 0) + round(self._mass_t_s * 1e9)
            if pipe is not None and math.isfinite(self._mass_t_s)
            else 0,
        )
        msg.active_alerts.extend(alerts)
        return wire.encode_record(msg)

    def _refresh_status(self) -> None:
        if time.monotonic() - self._status_made >= STATUS_EVERY_S:
            self._status_made = time.monotonic()
            self._status = self.status_record()  # one reference swap: safe for the callback
            self._take_viewer_errors()

    def _take_viewer_errors(self) -> None:
        """New errors of the viewer into the summary and onto the console, once each: the
        view is not the data of record (the MCAP files are), so monitoring goes on."""
        errors = list(getattr(self.viewer, "errors", ()))
        seen = self.summary.viewer_errors
        for text in errors[len(seen) :]:
            seen.append(text)
            self.console(f"agent: Rerun view error: {text} (monitoring goes on)")

    # ------------------------------------------------------------ main loop
    def stop(self) -> None:
        self._stop.set()

    def run(
        self, duration_s: float | None = None, idle_timeout_s: float | None = None, on_step=None
    ) -> AgentSummary:
        """Process until :meth:`stop`, ``duration_s`` of data, or ``idle_timeout_s`` of silence.

        The silence is counted from the last data received, once data has come (as the
        recorder does): drivers that take a while to start (a cold numba cache compiling the
        simulator, a driver started later) do not end the agent before it saw anything.
        """
        last_data: float | None = None
        pending: list = []
        try:
            while not self._stop.is_set() and not (self._sub is not None and self._sub.closed):
                if self._sub is None:
                    self._await_metadata()
                    continue
                batch = _take(self._sub, DRAIN_MAX)
                if not batch:
                    rec = self._sub.poll(0.05)
                    batch = [rec] if rec is not None else []
                if batch:
                    last_data = time.monotonic()
                elif (
                    idle_timeout_s is not None
                    and last_data is not None
                    and time.monotonic() - last_data > idle_timeout_s
                ):
                    break
                if self.pipeline is None:
                    pending += batch
                    self._start_pipeline(pending)
                    if self.pipeline is None:
                        del pending[:-20000]  # bounded while waiting for metadata
                        continue
                    batch, pending = pending, []
                t = time.process_time()
                if self._backfilled and time.monotonic() > self._backfilled_until:
                    self._backfilled = set()
                for rec in batch:
                    if self._backfilled and rec.payload in self._backfilled:
                        continue  # read from a driver's cache at the start already
                    self._handle(rec.key, rec.payload, on_step)
                self._flush_batch(on_step)
                if self._overlap is not None:
                    self._backfilled, self._overlap = self._overlap, None
                    self._backfilled_until = time.monotonic() + OVERLAP_S
                self._release_held(on_step)
                self._report_unrecovered()
                self._handle_acks(on_step)
                self._join_late_channels()
                self._refresh_status()
                self.summary.processing_s += time.process_time() - t
                if duration_s is not None and self._data_time_s() >= duration_s:
                    break
            if self.pipeline is not None:
                self._release_held(on_step, everything=True)
        finally:
            self.close()
        return self.summary

    def _data_time_s(self) -> float:
        return self.pipeline.quality.latest_s if self.pipeline is not None else 0.0

    def _previous_history(self, journal_path, timeout_s: float) -> tuple[list[bytes], str]:
        if self.session is None:
            return [], "no Zenoh session"
        if journal_path is not None and Path(journal_path).exists():
            try:
                payloads, how = read_journal(journal_path)
            except Exception as exc:  # noqa: BLE001 - not an MCAP: open_journal moves it aside
                payloads, how = [], f"unreadable journal: {exc}"
            if payloads:
                return payloads, how
        try:
            payloads = fetch_alert_history_payloads(self.session, self.bin_id, timeout_s)
        except zenoh.ZError:
            payloads = []
        return payloads, f"{len(payloads)} alert records from the retained history on Zenoh"

    def _await_metadata(self) -> None:
        """Before any data: ask for the bin's metadata (on the worker thread, each try after
        a longer pause, up to 4 s) until a channel this agent can process is announced, then
        declare the data subscription. Says every ``metadata_timeout_s`` that it waits."""
        result = self._meta.result()
        if result is not None:
            runs, announced = result
            self._runs += runs
            self._announced += self._admissible(announced)
            if self._announced:
                selector = f"silo/{self.bin_id}/**"
                # Live first (it waits in the FIFO), then what the drivers' caches hold (the
                # stretch a restarted agent missed, BACKFILL_S at most), taken in at the start
                # in acquisition order; a block in both is processed once.
                self._sub = PayloadSubscription(
                    self.session, selector, remote_only=True, history=False
                )
                try:
                    self._backfill = fetch_cached(self.session, selector)
                except zenoh.ZError as exc:
                    self.console(f"agent: the drivers' caches could not be read: {exc}")
                return
        now = time.monotonic()
        waited = now - self._meta_waiting_since
        if not self._meta.busy and now - self._meta_asked >= min(4.0, 0.25 + waited / 4):
            self._meta_asked = now
            self._meta.request()
        if now - self._meta_told >= self.metadata_timeout_s:
            self._meta_told = now
            self.console(
                f"agent: waiting for the metadata of bin {self.bin_id}: no driver has announced"
                f" a channel on {wire.meta_selector(self.bin_id)} for {waited:.0f} s"
                + (f" ({self._meta.problem})" if self._meta.problem else "")
            )
        self._refresh_status()
        self._stop.wait(0.05)

    def _start_pipeline(self, pending: list) -> None:
        data = [r for r in pending if _is_input(r.key)]
        if not data:
            return
        # The channels announced before the data, and those of drivers that answer now.
        keys = {c.key for c in self._announced}
        data = [r for r in data if r.key in keys]
        if not data:
            return  # only keys nobody announced so far: never a channel, nor the run's clock
        if self._backfill:
            # The caches' content and the live blocks so far, once each, as they were read.
            seen: set[bytes] = set()
            merged = []
            for rec in (*self._backfill, *pending):
                if rec.payload not in seen:
                    seen.add(rec.payload)
                    merged.append(rec)
            merged.sort(key=_t0_or_last)
            pending[:] = merged
            self._backfill = []
            self._overlap = seen
            data = [r for r in pending if r.key in keys]
        runs, announced, _ = fetch_metadata(self.session, self.bin_id, timeout_s=1.0)
        channels = self._announced + [c for c in self._admissible(announced) if c.key not in keys]
        runs = self._runs + runs
        run = runs[0] if runs else None
        self._begin(channels, run.start_ns if run else _first_t0_ns(data), data, run)

    def _begin(
        self,
        channels: list[wire.ChannelInfo],
        start_ns: int,
        data: list,
        run: wire.RunInfo | None = None,
    ) -> None:
        """Make the pipeline for the admitted ``channels`` on the run clock ``start_ns``;
        ``data`` are the first input records received (``.key``, ``.payload``), which tell a
        mid-run start; ``run`` the drivers' run context (its ``bin``: see ``bin_source``)."""
        self.summary.start_ns = start_ns
        differences = self._bin_from_run(run)
        self.pipeline = BinPipeline(self.config, [], start_ns=start_ns, hht=self.hht)
        self.pipeline.bin_differences = differences
        self._add_channels(channels)
        first_s = (_first_t0_ns(data) - start_ns) / 1e9
        previous = [wire.decode_alert(p) for p in self._history]
        newest_ns = max((r.t_ns for r in previous), default=0)
        if self.restored and start_ns > newest_ns:
            # The history is of an earlier run (this one started after its last record): its
            # alerts do not continue here; the history is still served and journaled.
            self.summary.quality.append("previous alerts are of an earlier run: not taken over")
            self.restored = {}
        # With the drivers' backfill cache a restarted agent processes again up to BACKFILL_S
        # of data that its previous life judged: the warm-up (hold, adoption) runs from that
        # life's newest record, not from the first block, so nothing it journaled is raised
        # again under a new id.
        same_run = bool(previous) and newest_ns >= start_ns
        resume_s = max(first_s, (newest_ns - start_ns) / 1e9) if same_run else first_s
        if self.restored or first_s > 1.0 or same_run:
            # Started mid-run (a restart): hold start-up transients back, adopt the alerts
            # that were listed before. New alerts get ids after the previous life's.
            if same_run:
                alerts = self.pipeline.alerts
                ids = [r.alert_id for r in previous] + list(self.restored)
                alerts._next_id = max(alerts._next_id, max(ids) + 1)
            self.guard = ResumeGuard(self.restored, start_ns, resume_s)
            listed = ", ".join(f"{a.alert_id} {a.rule}" for a in self.restored.values())
            self.summary.quality.append(
                f"{first_s:8.2f} s  started mid-run: alerts held back for a {WARMUP_S:g} s "
                f"warm-up ({MONITOR_WARMUP_S:g} s for {', '.join(sorted(MONITOR_RULES))}); "
                f"listed before: {listed or 'none'}"
            )
        if self.make_viewer is not None:
            self.viewer = self.make_viewer(channels, start_ns)

    def _note(self, text: str) -> None:
        self.console(f"agent: {text}")
        self.summary.quality.append(text)

    def _bin_from_run(self, run: wire.RunInfo | None) -> dict[str, float]:
        """Apply ``bin_source`` to the drivers' bin description (``RunInfo.bin``), saying where
        the bin came from; returns the values of rule ``bin_description`` (empty: no check)."""
        if self.bin_source is None:
            return {}
        b = self.config.bin
        desc = run.bin if run is not None else None
        if desc is None:
            if self.bin_source == "drivers":
                self._note(
                    f"bin {self.bin_id}: the drivers do not describe the bin (RunInfo.bin); "
                    f"assuming the built-in 1:10 model bin ({b.capacity_kg:g} kg capacity, "
                    f"{b.stationary_mass_kg:g} kg stationary); for another bin pass --config"
                )
            return {}
        try:
            # fields the drivers do not describe (tare_from_data, ...) stay as configured
            described = bin_from_description(desc, b.id)
            described = replace(b, **{f: getattr(described, f) for f in DESCRIBED_BIN_FIELDS})
        except ConfigError as exc:
            self._note(f"bin {self.bin_id}: the drivers' bin description is refused ({exc}); "
                       f"using the {'configured' if self.bin_source == 'config' else 'default'} "
                       "bin")  # fmt: skip
            return {}
        label = "".join(c for c in (desc.label or run.scenario)[:100] if c.isprintable())
        where = f"the drivers' RunInfo.bin ({label or 'no label'})"  # network text: bounded
        if self.bin_source == "drivers":
            self.config = replace(self.config, bin=described)
            self._note(
                f"bin {self.bin_id} from {where}: {described.capacity_kg:g} kg capacity, "
                f"{described.stationary_mass_kg:g} kg stationary, "
                f"{described.stiffness_n_per_m:g} N/m, rated outflow "
                f"{described.rated_outflow_kg_s:g} kg/s, feed {described.feed_rate_kg_s:g} kg/s, "
                f"{'a' if described.has_tray else 'no'} tray"
            )
            return {}
        diff = bin_differences(b, described)
        off = [f"{k} {getattr(b, k[4:])!r:.10} vs {getattr(described, k[4:])!r:.10}"
               for k, v in diff.items() if v > 1.0]  # fmt: skip
        if off:
            self._note(f"bin {self.bin_id}: the configured [bin] (it is used) differs from "
                       f"{where}: {'; '.join(off)} (advisory bin_description)")  # fmt: skip
        return diff

    def _handle(self, key: str, payload: bytes, on_step, decoded: wire.Block | None = None) -> None:
        """Admit one payload (see ``agent.monitor.admission``) and process it; whatever it
        holds, an error stays with its channel (state ``fault``), never ends the agent.
        ``decoded``: ``payload`` decoded already (the offline agent's one pass), else None."""
        info = self._by_key.get(key)
        if info is None:
            # Never decoded (a flood of junk costs a dictionary look-up each), never a channel
            # of the run nor of its clock.
            if _is_input(key):
                self._unknown = True
                self._flush_batch(on_step)
                self._refuse(key, "no channel metadata announced")
            return
        if key in self._batch_keys:
            # a new read of this channel: the batch's blocks first (their errors quarantine)
            self._flush_batch(on_step)
        try:
            block = decoded if decoded is not None else wire.decode_block(payload)
        except wire.WireError as exc:
            self.summary.bad_payloads += 1
            self._flush_batch(on_step)
            self._emit(self.pipeline.ingest_malformed(key, str(exc)), on_step)
            return
        if key in self._quarantine:
            if time.monotonic() < self._quarantine[key]:
                self._flush_batch(on_step)  # (a refusal's report says the data time)
                self._refuse(key, "quarantined after an error")
                return
            del self._quarantine[key]
        admitted, refused = self.admission.admit(key, block, info, time.monotonic())
        if refused:
            self._flush_batch(on_step)
        for reason in refused:
            self._refuse(key, reason)
        for b in admitted:
            self._process(b, on_step)

    def _process(self, block: wire.Block, on_step) -> None:
        """Add an admitted block to the batch (one read of the channels: a channel's next
        block starts a new batch), processed by ``_flush_batch`` as one step with the same
        results as block by block (``BinPipeline.ingest_many``). While the resume guard can
        still act, block by block: it settles held alerts, and adopts raises from before its
        deadlines, at the data time of each step (a level tick may come up to the straggler
        limit after its time, hence the margin)."""
        self.summary.blocks += 1
        if block.key in self._batch_keys:
            self._flush_batch(on_step)
        self._batch.append(block)
        self._batch_keys.add(block.key)
        g = self.guard
        if g is not None and (
            g.warming or self._data_time_s() <= g.monitor_until_s + STRAGGLER_BLOCKS * RULE_TICK_S
        ):
            self._flush_batch(on_step)

    def _flush_batch(self, on_step) -> None:
        if not self._batch:
            return
        blocks, self._batch, self._batch_keys = self._batch, [], set()
        self._emit(self.pipeline.ingest_many(blocks, on_error=self._fault_step), on_step)

    def _report_unrecovered(self, final: bool = False) -> None:
        """Blocks Zenoh's backfill could not get back (no longer in a driver's cache, the
        driver gone): counted in the summary, said at once and then every REPORT_EVERY_S.
        The channels concerned go to ``gap`` by their sequence numbers as well."""
        sub = self._sub
        if sub is None or sub.missed == self.summary.unrecovered:
            return
        now = time.monotonic()
        if not final and now - self._unrecovered_told < REPORT_EVERY_S:
            return
        self._unrecovered_told = now
        self.summary.unrecovered = sub.missed
        text = (
            f"backfill: {sub.missed} block(s) missed could not be recovered from the drivers' "
            f"caches ({len(sub.missed_by_source)} publisher(s))"
        )
        self.summary.quality.append(f"{self._data_time_s():8.2f} s  {text}")
        self.console(f"agent: {text}")

    def _release_held(self, on_step, everything: bool = False) -> None:
        """Process the batch, then the short blocks admission held that no block of their seq
        followed (a driver's last, partial read); ``everything`` at the end of the stream."""
        self._flush_batch(on_step)
        if self.admission.held:
            for b in self.admission.due(time.monotonic(), everything):
                self._process(b, on_step)
            self._flush_batch(on_step)

    def _refuse(self, key: str, reason: str) -> None:
        refused = self.summary.refused
        refused.add(key, reason)
        now = time.monotonic()
        if now - self._reported >= REPORT_EVERY_S and refused.total > refused.reported:
            self._reported = now
            refused.reported = refused.total
            text = refused.summary()
            self.summary.quality.append(f"{self._data_time_s():8.2f} s  {text}")
            self.console(f"agent: {text}")

    def _fault_step(self, block: wire.Block, exc: Exception) -> Step:
        """A block whose processing raised: its channel is set aside for QUARANTINE_S and goes
        to state ``fault`` (the step saying so), the agent goes on."""
        key = block.key
        self.summary.channel_errors += 1
        self._quarantine[key] = time.monotonic() + QUARANTINE_S
        detail = f"processing error {type(exc).__name__}: {exc}"[:300]
        self.console(f"agent: {key}: {detail}; channel set aside for {QUARANTINE_S:g} s")
        try:
            return self.pipeline.channel_fault(key, detail)
        except Exception as exc2:  # noqa: BLE001
            self.console(f"agent: {key}: could not report the fault: {exc2}")
            return Step()

    def _admissible(self, announced: list[wire.ChannelInfo]) -> list[wire.ChannelInfo]:
        """The announced channels this agent can process (new ones only), the others
        refused with the reason on the console once each."""
        seen: set[str] = set()
        out = []
        for c in announced:
            if c.key in seen or c.key in self._by_key:
                continue
            seen.add(c.key)
            why = channel_problem(c, self.bin_id, self.config.hht.quake_band_hz, LEVEL_WINDOW_S)
            if why is None and len(self._by_key) + len(out) >= MAX_CHANNELS:
                why = f"more than {MAX_CHANNELS} channels announced"
            if why is None:
                out.append(c)
            elif c.key not in self._refused_meta and len(self._refused_meta) < MAX_CHANNELS:
                self._refused_meta.add(c.key)
                self.console(f"agent: channel {c.key} not taken on: {why}")
                self.summary.quality.append(f"channel {c.key} not taken on: {why}")
        return out

    def _add_channels(self, channels: list[wire.ChannelInfo]) -> list[str]:
        added = []
        for c in channels:
            try:
                added += self.pipeline.add_channels([c])
            except Exception as exc:  # noqa: BLE001 - one channel's metadata, not the agent
                self.pipeline.infos.pop(c.channel_id, None)
                self.pipeline.accels.pop(c.channel_id, None)
                self.console(f"agent: channel {c.key} not taken on: {exc}")
                continue
            self._by_key[c.key] = c
        return added

    def _join_late_channels(self) -> None:
        """Channels of a driver that started after the agent: ask for their metadata (at most
        every 2 s, on a worker thread so a slow query never stalls monitoring) and take on
        what it announces; blocks without metadata are never processed."""
        result = self._meta.result()
        if result is None:
            if self._unknown and not self._meta.busy and time.monotonic() - self._meta_asked > 2.0:
                self._meta_asked = time.monotonic()
                self._unknown = False
                self._meta.request()  # answered on the worker thread, taken on a later pass
            return
        added = self._add_channels(self._admissible(result[1]))
        if added:
            self.summary.quality.append(f"channels joined late: {', '.join(sorted(added))}")

    def _handle_acks(self, on_step) -> None:
        while self._acks:
            alert_id, who, note, action, duration_s = self._acks.popleft()
            t_s = self._data_time_s()
            who = f"{who}: {note}" if note else who
            try:
                if action == "shelve":
                    events = self._shelve(t_s, alert_id, duration_s, who)
                elif self.guard is not None:
                    alerts = self.pipeline.alerts
                    events = self.guard.acknowledge(t_s, alert_id or None, who, alerts)
                else:
                    events = self.pipeline.alerts.acknowledge(t_s, alert_id or None, who=who)
            except Exception as exc:  # noqa: BLE001 - an ack from the network, not the agent
                self.console(f"agent: ack of alert {alert_id} by {who!r} failed: {exc}")
                continue
            self._emit(Step(alerts=events), on_step)

    def _shelve(self, t_s: float, alert_id: int, duration_s: float, who: str) -> list:
        alerts = self.pipeline.alerts
        if self.guard is not None:  # an id of the previous life goes on under a new one
            inverse = {old: new for new, old in self.guard.map.items()}
            return [
                self.guard._translate(e)
                for e in alerts.shelve(t_s, inverse.get(alert_id, alert_id), duration_s, who)
            ]
        return alerts.shelve(t_s, alert_id, duration_s, who)

    def _emit(self, step: Step, on_step) -> None:
        pipe = self.pipeline
        start_ns = pipe.start_ns or 0
        s = self.summary
        for ser in step.series:
            if ser.name == "ore_mass" and len(ser.values):  # time of the status' mass
                self._mass_t_s = ser.t0_s + (len(ser.values) - 1) / ser.rate_hz
        if self.guard is not None:
            warming = self.guard.warming
            step.alerts = self.guard.filter(self._data_time_s(), step.alerts, pipe.alerts)
            if warming and not self.guard.warming:
                g = self.guard
                s.quality.append(
                    f"{self._data_time_s():8.2f} s  warm-up over: {g.suppressed} start-up "
                    f"transient(s) suppressed, {g.adopted} alert(s) taken over from before"
                )
        for cid, lv in step.levels.items():
            if lv.valid:
                s.peak_quake_rms_m_s2[cid] = max(
                    s.peak_quake_rms_m_s2.get(cid, 0.0), lv.quake_rms_m_s2
                )
                s.peak_ppv_m_s[cid] = max(s.peak_ppv_m_s.get(cid, 0.0), lv.ppv_m_s)
        for q in step.quality:
            s.quality.append(f"{q.t_s:8.2f} s  {q.key}: {q.previous} -> {q.state} {q.detail}")
        for e in step.alerts:
            s.journal.append(e)
            prev = wire.chain_hash(self._history[-1]) if self._history else b""
            rec = alert_record(self.bin_id, start_ns, e, prev)
            with self._history_lock:
                self._history.append(rec)
            if self._journal is not None:
                self._journal.write_record(
                    wire.alert_key(self.bin_id),
                    rec,
                    start_ns + round(e.t_s * 1e9),
                    wire.ALERT_RECORD_TYPE,
                )
            self._put(wire.alert_key(self.bin_id), rec, wire.ALERT_RECORD_TYPE)
        if self.publish:
            self._publish(step, start_ns)
        s.latest = dict(pipe.latest)
        if self.viewer is not None:
            self.viewer.submit(step)
        if on_step is not None:
            on_step(step)

    def _publish(self, step: Step, start_ns: int) -> None:
        for ser in step.series:
            enc = self._encoders.get((ser.name, ser.quantity, ser.rate_hz))
            if enc is None:
                enc = self._encoders[(ser.name, ser.quantity, ser.rate_hz)] = wire.StreamEncoder(
                    self.bin_id, "agent", "siloquake-agent", ser.name, ser.quantity, ser.rate_hz
                )
            t0_ns = start_ns + round(ser.t0_s * 1e9)
            values = np.asarray(ser.values, dtype=np.float64)
            self._put(enc.key, enc.encode(t0_ns, self._next_seq(ser.name), values), None)
        for q in step.quality:
            rec = wire.encode_record(
                wire.QualityRecordMsg(
                    bin_id=self.bin_id,
                    t_ns=start_ns + round(q.t_s * 1e9),
                    key=q.key,
                    state=q.state,
                    previous=q.previous,
                    detail=q.detail,
                )
            )
            self._put(wire.health_key(self.bin_id, q.key), rec, wire.QUALITY_RECORD_TYPE)
        for cid, res in step.spectra:
            rec = wire.encode_record(
                wire.SpectrumRecordMsg(
                    bin_id=self.bin_id,
                    channel_id=cid,
                    t_start_ns=res.t_start_ns,
                    t_end_ns=res.t_end_ns,
                    freq_edges_hz=res.freq_edges_hz.tolist(),
                    marginal=res.marginal.tolist(),
                    dominant_freq_hz=res.dominant_freq_hz,
                    band_amplitude=res.band_amplitude,
                    n_imfs=res.n_imfs,
                )
            )
            self._put(wire.spectrum_key(self.bin_id, cid), rec, wire.SPECTRUM_RECORD_TYPE)

    def _next_seq(self, name: str) -> int:
        self._seqs[name] = self._seqs.get(name, -1) + 1
        return self._seqs[name]

    def _put(self, key: str, payload: bytes, type_name: str | None) -> None:
        if self.session is None:
            return
        pub = self._pubs.get(key)
        if pub is None:
            # Reliable and blocking like the drivers': results and alerts wait, never dropped.
            # Cached like the drivers' blocks (the alert stream's last ALERTS_CACHED records,
            # RESULTS_CACHED of the others), so a recorder that missed some gets them back.
            n = ALERTS_CACHED if type_name == wire.ALERT_RECORD_TYPE else RESULTS_CACHED
            pub = self._pubs[key] = declare_cached(
                self.session, key, type_name or wire.SAMPLE_BLOCK_TYPE, n
            )
        pub.put(payload)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        refused = self.summary.refused
        if refused.total > refused.reported:
            refused.reported = refused.total
            self.summary.quality.append(f"{self._data_time_s():8.2f} s  {refused.summary()}")
        self._report_unrecovered(final=True)
        ents = (self._sub, self._ack_sub, self._ack_q, self._hist_q, self._status_q,
                self._user_ack_sub, self._user_ack_q)  # fmt: skip
        for ent in (*ents, *self._pubs.values()):
            if ent is not None:
                (ent.close if hasattr(ent, "close") else ent.undeclare)()
        self._meta.stop()
        if self._journal is not None:
            # The chain's head, so that a verifier also sees records removed at the end.
            head = wire.chain_hash(self._history[-1]).hex() if self._history else ""
            end = {"records": str(self._journal.messages), "head_sha256": head}
            self._journal.close([(wire.JOURNAL_END, end)])
        if self.viewer is not None:
            self.viewer.close()
            self._take_viewer_errors()


def _take(sub: PayloadSubscription, n: int) -> list[Received]:
    """At most ``n`` of the payloads waiting in ``sub``, without blocking."""
    out: list[Received] = []
    while len(out) < n and (rec := sub.poll(0.0)) is not None:
        out.append(rec)
    return out


def _to_stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def replay_into_agent(
    recording: str | Path,
    bin_id: str = "tlo1",
    config: AgentConfig | None = None,
    wait_s: float = 60.0,
    **runtime_kw,
) -> AgentRuntime:
    """Play a recording at max speed (``siloquake replay`` in another process) into an agent.

    Returns the finished runtime (``.summary`` holds the journal). ``runtime_kw`` go to
    :class:`AgentRuntime`, plus ``on_step`` for :meth:`AgentRuntime.run`.
    """
    import subprocess
    import sys

    from drivers.transport import ZenohOptions, free_port, open_session

    on_step = runtime_kw.pop("on_step", None)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    player = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "replay", str(recording), "--speed", "max",
         "--listen", endpoint, "--wait-subscriber", str(wait_s)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        options = ZenohOptions(mode="client", connect=[endpoint])
        with open_session(options, wait_s=wait_s) as session:
            runtime = AgentRuntime(session, bin_id, config or AgentConfig(), **runtime_kw)
            runtime.run(idle_timeout_s=2.0, on_step=on_step)
        out, _ = player.communicate(timeout=600)
    finally:
        if player.poll() is None:
            player.kill()
    if player.returncode != 0:
        raise RuntimeError(f"replay of {recording} failed: {out}")
    return runtime


def fetch_alert_history(session: zenoh.Session, bin_id: str, timeout_s: float = 5.0) -> list:
    """The agent's alert journal, oldest first, as decoded ``AlertRecord`` messages.

    All replies share one key, so consolidation must be off or Zenoh keeps only the last one.
    """
    return [wire.decode_alert(p) for p in fetch_alert_history_payloads(session, bin_id, timeout_s)]


def fetch_alert_history_payloads(
    session: zenoh.Session, bin_id: str, timeout_s: float = 5.0
) -> list[bytes]:
    """The encoded ``AlertRecord`` replies of a history query, oldest first, each once.

    Several sources may answer (the agent and a recorder retaining the history): a record
    given by more than one is kept once; malformed replies are skipped.
    """
    replies = session.get(
        wire.alert_history_key(bin_id),
        timeout=timeout_s,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    payloads = []
    for r in replies:
        if r.ok is None:
            continue
        payload = r.ok.payload.to_bytes()
        try:
            wire.decode_alert(payload)
        except wire.WireError:
            continue
        payloads.append(payload)
    # Each source answers in journal order; the same record from a second source is dropped.
    return dedupe_records(payloads)


def _is_input(key: str) -> bool:
    """Driver data only: the agent's own results and the simulator's truth are not inputs."""
    parts = key.split("/")
    return len(parts) == 5 and parts[2] not in ("agent", "truth", "meta")


def _t0_or_last(rec) -> int:
    """Sort key of a received record: its block's first-sample time; undecodable last."""
    try:
        return wire.decode_block(rec.payload).t0_ns
    except wire.WireError:
        return 2**63


def _first_t0_ns(received: list) -> int:
    """Earliest first-sample time among the decodable blocks (the run clock's origin)."""
    t0s = []
    for rec in received:
        try:
            t0s.append(wire.decode_block(rec.payload).t0_ns)
        except wire.WireError:
            continue
    return min(t0s) if t0s else time.time_ns()


class _MetadataWorker:
    """Runs channel-metadata queries on a worker thread (like the recorder's fetcher)."""

    def __init__(self, session: zenoh.Session, bin_id: str, timeout_s: float) -> None:
        self.session, self.bin_id, self.timeout_s = session, bin_id, timeout_s
        self._requests: queue.Queue[bool] = queue.Queue()
        self._results: queue.Queue[tuple[list[wire.RunInfo], list[wire.ChannelInfo]]] = (
            queue.Queue()
        )
        self.busy = False
        self.problem = ""  # what went wrong with the last query, if anything
        self._thread: threading.Thread | None = None

    def request(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._run, name="siloquake-agent-meta", daemon=True
            )
            self._thread.start()
        self.busy = True
        self._requests.put(True)

    def _run(self) -> None:
        while self._requests.get():
            try:
                runs, channels, problems = fetch_metadata(self.session, self.bin_id, self.timeout_s)
            except Exception as exc:  # noqa: BLE001 - a failed query must not stop monitoring
                runs, channels, problems = [], [], [f"metadata query failed: {exc}"]
            self.problem = "; ".join(problems)[:300]
            self._results.put((runs, channels))
            self.busy = False

    def result(self) -> tuple[list[wire.RunInfo], list[wire.ChannelInfo]] | None:
        try:
            return self._results.get_nowait()
        except queue.Empty:
            return None

    def stop(self) -> None:
        if self._thread is not None:
            self._requests.put(False)
            self._thread.join(self.timeout_s + 1.0)
