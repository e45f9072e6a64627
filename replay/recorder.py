"""Record wire payloads into MCAP: from Zenoh (``siloquake record``) or straight from the simulator.

:class:`RecordingSink` is the core both paths share: it peeks at each payload's block header,
tracks continuity (lost / out-of-order blocks from the sequence numbers), writes the message with
log time = receive time and publish time = acquisition time of the block's first sample, rotates
files (``split_every_s``) and, at close, writes the continuity report and why recording stopped.

:class:`ZenohRecorder` feeds it from a subscription and fetches channel metadata and run context
from the publishers' queryables, at start and again whenever a channel without metadata appears;
its subscription is a ``zenoh.ext`` advanced one, so a restarted recorder gets the drivers'
cached history and a short outage is recovered (what could not be is ``unrecovered_blocks``).
:func:`record_from_sim` feeds it from :class:`drivers.sim_drivers.SimulatedDrivers` without any
network, with log time = publish time = block ``t0_ns`` and size-only chunking, so the same
arguments give the same file, byte for byte.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers import wire
from drivers.continuity import ContinuityTracker
from drivers.outputs import commit, partial_path
from drivers.publisher import fetch_metadata
from drivers.transport import PayloadSubscription
from replay import metadata as md
from replay.blocks import peek_block
from replay.keys import KeyFilter
from replay.mcap_reader import Recording
from replay.mcap_writer import (
    DEFAULT_CHUNK_BYTES,
    DEFAULT_FLUSH_EVERY_S,
    RecordingError,
    RecordingWriter,
)

HISTORY_KEPT = 10_000  # alert records retained per bin by --serve-history


class RecordingWriteError(RecordingError):
    """The output stopped taking data (disk full, file size limit, I/O error)."""


# Fixed acquisition-clock origin of the reproducible sample recordings: 2024-01-01T00:00:00Z.
SAMPLE_START_NS = 1_704_067_200_000_000_000


def part_path(path: str, index: int) -> str:
    """``run.mcap`` -> ``run_000.mcap``, ``run_001.mcap``, ... for ``--split-every``."""
    stem, ext = os.path.splitext(path)
    return f"{stem}_{index:03d}{ext or '.mcap'}"


def continuity_metadata(tracker: ContinuityTracker, scope: str) -> dict[str, str]:
    chans = tracker.channels.values()
    return {
        "scope": scope,
        "clean": "true" if all(c.clean for c in chans) else "false",
        "channels": str(len(tracker.channels)),
        "blocks": str(sum(c.blocks for c in chans)),
        "dropped_blocks": str(sum(c.missing_blocks for c in chans)),
        "out_of_order": str(sum(c.out_of_order for c in chans)),
        "duplicates": str(sum(c.duplicates for c in chans)),
        "timing_breaks": str(sum(c.timing_breaks for c in chans)),
        "restarts": str(sum(c.restarts for c in chans)),
        "summary": "\n".join(tracker.summary_lines()),
        "report_json": json.dumps(tracker.to_dict(), sort_keys=True),
    }


@dataclass
class SinkStats:
    messages: int = 0
    payload_bytes: int = 0
    bad_payloads: dict[str, str] = field(default_factory=dict)  # key -> first error
    raw_messages: int = 0
    paths: list[str] = field(default_factory=list)
    file_bytes: int = 0
    write_error: str = ""  # set when the output failed; nothing more is written after it
    durable_messages: int = 0  # messages in complete chunks of the failed file
    not_written: int = 0  # payloads received after the output failed
    not_renamed: list[str] = field(default_factory=list)  # parts left under their .partial
    unrecovered: int = 0  # samples missed that Zenoh's backfill (publishers' caches) lacked


class RecordingSink:
    """Received payloads -> one MCAP file, or a series of them with ``split_every_s``.

    Parameters
    ----------
    out_path : output file; with ``split_every_s`` the parts are ``<stem>_000<ext>``, ...
    split_every_s : start a new part every this many seconds of log time (None: one file)
    mode : ``"zenoh"`` (log time = receive time) or ``"offline-sim"`` (log time = block t0)
    selector : the key expression recorded (stored in the file's metadata)
    writer_options : compression, chunk_size, flush_every_s, fsync, clock for RecordingWriter
    wall_clock_metadata : store start/stop wall times (off for reproducible files)
    partial : write each part as ``<part>.partial`` and rename it to ``<part>`` when it is
        closed cleanly (a killed or failed recorder leaves the ``.partial``, which ``siloquake
        info`` and ``repair`` read); ``force``: that rename may replace an existing file
    """

    def __init__(
        self,
        out_path: str,
        *,
        split_every_s: float | None = None,
        mode: str = "zenoh",
        selector: str = "silo/**",
        compression: str = "zstd",
        chunk_size: int = DEFAULT_CHUNK_BYTES,
        flush_every_s: float | None = DEFAULT_FLUSH_EVERY_S,
        fsync: bool = True,
        clock: Callable[[], float] = time.monotonic,
        wall_clock_metadata: bool = True,
        partial: bool = False,
        force: bool = False,
    ) -> None:
        if split_every_s is not None and not split_every_s > 0:
            raise RecordingError(f"split_every_s must be positive, got {split_every_s}")
        self.out_path = os.fspath(out_path)
        self.split_every_ns = None if split_every_s is None else round(split_every_s * 1e9)
        self.mode = mode
        self.selector = selector
        self._writer_kw = dict(
            compression=compression,
            chunk_size=chunk_size,
            flush_every_s=flush_every_s,
            fsync=fsync,
            clock=clock,
        )
        self.wall_clock_metadata = wall_clock_metadata
        self.partial = partial
        self.force = force
        self.series = ContinuityTracker()
        self.part = ContinuityTracker()
        self.stats = SinkStats()
        self.runs: dict[str, wire.RunInfo] = {}
        self.infos: dict[str, wire.ChannelInfo] = {}
        self._stale: dict[str, float] = {}  # key -> its blocks' rate, not the metadata's
        self._part_index = -1
        self._part_start_ns: int | None = None
        self.writer: RecordingWriter | None = None
        self._open_part()

    # ------------------------------------------------------------------ parts
    def _open_part(self) -> None:
        self._part_index += 1
        path = (
            self.out_path
            if self.split_every_ns is None
            else part_path(self.out_path, self._part_index)
        )
        recording = {
            "recorder": "siloquake record",
            "software_version": wire.software_version(),
            "mode": self.mode,
            "selector": self.selector,
            "part_index": str(self._part_index),
            "split_every_s": "" if self.split_every_ns is None else repr(self.split_every_ns / 1e9),
            "previous_part": os.path.basename(self.stats.paths[-1]) if self.stats.paths else "",
        }
        if self.wall_clock_metadata:
            recording["started_at_ns"] = str(time.time_ns())
            recording["host"] = socket.gethostname()
        target = partial_path(path) if self.partial else path
        self.writer = RecordingWriter(target, recording=recording, **self._writer_kw)
        self.stats.paths.append(path)
        # One file: the file's report is the series report (observing twice would cost ~15 %).
        self.part = ContinuityTracker() if self.split_every_ns is not None else self.series
        for run in self.runs.values():
            self.writer.add_run(run)
        for info in self.infos.values():
            self.writer.add_channel_info(info)

    def _close_part(self, reason: str, next_path: str = "") -> None:
        w = self.writer
        assert w is not None
        end = {
            "reason": reason,
            "messages": str(w.messages),
            "payload_bytes": str(w.payload_bytes),
            "first_log_time_ns": str(w.first_log_time_ns or 0),
            "last_log_time_ns": str(w.last_log_time_ns or 0),
            "bad_payload_keys": str(len(self.stats.bad_payloads)),
            "next_part": next_path,
        }
        if self.mode == "zenoh":  # Zenoh's count of what its backfill could not get back
            end["unrecovered_blocks"] = str(self.stats.unrecovered)
        if self.wall_clock_metadata:
            end["stopped_at_ns"] = str(time.time_ns())
        records = [(md.CONTINUITY, continuity_metadata(self.part, "file"))]
        if self.split_every_ns is not None:
            records.append((md.CONTINUITY_SERIES, continuity_metadata(self.series, "series")))
        records.append((md.RECORDING_END, end))
        w.close(records)
        path = w.path
        if self.partial and path:
            final = self.stats.paths[-1]
            try:
                commit(path, final, self.force)
                path = w.path = final
            except FileExistsError:  # appeared while recording: never replaced without force
                self.stats.paths[-1] = path
                self.stats.not_renamed.append(f"{final} appeared meanwhile: kept {path}")
        self.stats.file_bytes += os.path.getsize(path) if path else 0

    # ------------------------------------------------------------------ metadata
    def add_run(self, run: wire.RunInfo) -> None:
        key = f"{run.bin_id}/{run.scenario}/{run.seed}/{run.start_ns}"
        if key in self.runs:
            return
        self.runs[key] = run
        if not self.failed:
            self._guarded(self.writer.add_run, run)
        for info in run.channels:
            self.add_channel_info(info)

    def add_channel_info(self, info: wire.ChannelInfo) -> None:
        self.infos[info.key] = info
        if self._stale.get(info.key) == info.sample_rate_hz:
            del self._stale[info.key]
        if not self.failed:
            self._guarded(self.writer.add_channel_info, info)

    # ------------------------------------------------------------------ write failures
    @property
    def failed(self) -> bool:
        return bool(self.stats.write_error)

    def _guarded(self, fn, *args):
        """Run a writer call; an OS error (disk full, EFBIG, EIO) fails the sink for good."""
        try:
            return fn(*args)
        except OSError as exc:
            w = self.writer
            self.stats.write_error = f"cannot write {w.path if w else self.out_path}: {exc}"
            self.stats.durable_messages = w.durable_messages if w else 0
            raise RecordingWriteError(self.stats.write_error) from None

    def has_channel_info(self, key: str) -> bool:
        """Whether ``key``'s metadata is known and agrees with its blocks' rate (a re-rated
        channel's driver serves new metadata: the recorder asks for it again)."""
        return key in self.infos and key not in self._stale

    # ------------------------------------------------------------------ data
    def receive(self, key: str, payload: bytes, log_time_ns: int) -> str | None:
        """Write one payload; returns a continuity note (lost / out-of-order block) or None.

        Raises :class:`RecordingWriteError` when the output fails (then and on every later
        call nothing is written: the payloads are only counted in ``stats.not_written``).
        """
        if self.failed:
            self.stats.not_written += 1
            raise RecordingWriteError(self.stats.write_error)
        try:
            return self._receive(key, payload, log_time_ns)
        except OSError as exc:
            self._guarded(_raise, exc)

    def _receive(self, key: str, payload: bytes, log_time_ns: int) -> str | None:
        if self.split_every_ns is not None:
            if self._part_start_ns is None:
                self._part_start_ns = log_time_ns
            elif log_time_ns - self._part_start_ns >= self.split_every_ns:
                steps = (log_time_ns - self._part_start_ns) // self.split_every_ns
                self._part_start_ns += steps * self.split_every_ns
                self._close_part(
                    "split", os.path.basename(part_path(self.out_path, self._part_index + 1))
                )
                self._open_part()
        record_type = wire.record_type_for_key(key)
        try:
            if record_type is not None:
                # An agent record (alert, health, spectrum): checked, stored with its schema.
                wire.RECORD_DECODERS[record_type](payload)
                self.writer.write_record(key, payload, log_time_ns, record_type, durable=False)
                self.stats.messages += 1
                self.stats.payload_bytes += len(payload)
                return None
            block = peek_block(payload)
        except wire.WireError as exc:
            block = None
            note = None
            if key not in self.stats.bad_payloads:
                self.stats.bad_payloads[key] = str(exc)
                note = f"{key}: payload is not a SampleBlock ({exc}); kept as raw bytes"
            self.stats.raw_messages += 1
            self.writer.write(key, payload, log_time_ns, log_time_ns, 0, None)
        else:
            self.writer.write(key, payload, log_time_ns, block.t0_ns, block.seq, block)
            info = self.infos.get(key)
            if info is not None and block.sample_rate_hz != info.sample_rate_hz:
                self._stale[key] = block.sample_rate_hz
            note = self.series.observe(block)
            if self.part is not self.series:
                self.part.observe(block)
        self.stats.messages += 1
        self.stats.payload_bytes += len(payload)
        return note

    def flush_due(self) -> None:
        """Apply ``flush_every_s`` while no message arrives (raises like :meth:`receive`)."""
        if not self.failed and self.writer is not None:
            self._guarded(self.writer.flush_due)

    def close(self, reason: str) -> SinkStats:
        if self.failed:
            self._abandon()
        elif self.writer is not None and not self.writer.closed:
            try:
                self._close_part(reason)
            except OSError as exc:
                try:
                    self._guarded(_raise, exc)
                except RecordingWriteError:
                    self._abandon()
        return self.stats

    def _abandon(self) -> None:
        """After a write failure: let go of the file as it is (its complete chunks are
        readable; ``siloquake repair`` restores index and footer), never write into it again."""
        w = self.writer
        if w is None or w.closed:
            return
        w.closed = True
        if w.path and self.stats.paths:
            self.stats.paths[-1] = w.path  # the .partial stays: it is what there is
        stream = getattr(w, "_stream", None)
        if stream is not None:
            try:
                stream.close()
            except OSError:
                pass  # the buffered tail could not be written either: it is lost
            if w.path:
                try:
                    self.stats.file_bytes += os.path.getsize(w.path)
                except OSError:
                    pass


class _MetadataFetcher:
    """Runs ``fetch_metadata`` queries on a worker thread; results wait in :attr:`results`."""

    def __init__(self, session, timeout_s: float) -> None:
        self.session = session
        self.timeout_s = timeout_s
        self.requests: queue.Queue[str | None] = queue.Queue()
        self.results: queue.Queue[tuple] = queue.Queue()
        self.busy = threading.Event()
        self._thread = threading.Thread(target=self._run, name="siloquake-record-meta", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (bin_id := self.requests.get()) is not None:
            self.busy.set()
            try:
                self.results.put(fetch_metadata(self.session, bin_id, self.timeout_s))
            except Exception as exc:  # noqa: BLE001 - a failed query must not stop recording
                self.results.put(([], [], [f"metadata query for bin {bin_id!r} failed: {exc}"]))
            finally:
                self.busy.clear()

    def request(self, bin_id: str) -> None:
        self.requests.put(bin_id)

    def stop(self, wait_s: float) -> None:
        self.requests.put(None)
        self._thread.join(wait_s)


def read_alert_history(paths: list[str]) -> list[tuple[str, bytes]]:
    """(key, payload) of the alert records in earlier recordings, in file order (a killed
    recorder's file too), for a restarted ``--serve-history`` recorder."""
    out = []
    for path in paths:
        with Recording(path) as rec:
            if rec.recovery.status == "not-mcap":
                raise RecordingError(f"{path} is not an MCAP file: no alert history in it")
            for m in rec.messages(keys=["silo/*/agent/alert/event"], include_raw=False):
                out.append((m.key, bytes(m.payload)))
    return out


class ZenohRecorder:
    """Subscribe to ``selector`` and write everything into ``sink`` until stopped.

    Channel metadata and run context are asked for at start, and again (at most every
    ``retry_s`` per bin, up to ``max_tries`` times per new channel) while a recorded channel has
    none, so channels of a driver that starts later still get their sensor table entry.
    """

    def __init__(
        self,
        session,
        sink: RecordingSink,
        selector: str = "silo/**",
        metadata_timeout_s: float = 2.0,
        retry_s: float = 2.0,
        max_tries: int = 5,
        console: Callable[[str], None] | None = None,
        max_notes: int = 50,
        serve_history: bool = False,
        on_error: Callable[[str], None] | None = None,
        history: list[tuple[str, bytes]] = (),
    ) -> None:
        self.session = session
        self.serve_history = serve_history
        self._alerts: dict[str, deque[bytes]] = {}  # bin -> alert records seen (serve_history)
        self._alerts_lock = threading.Lock()
        for key, payload in history:  # of earlier recordings (read_alert_history)
            self._retain_alert(key, payload)
        self.sink = sink
        self.selector = selector
        self.console = console or (lambda line: None)
        self.on_error = on_error or self.console  # a write failure: said loudly, once
        self.metadata_timeout_s = metadata_timeout_s
        self.retry_s = retry_s
        self.max_tries = max_tries
        self.max_notes = max_notes
        self.notes = 0
        self.stop_event = threading.Event()
        self.stop_reason = "stopped"
        self._missing: dict[str, int] = {}  # key without channel info -> tries so far
        self._last_request: dict[str, float] = {}
        self.metadata_problems: list[str] = []

    def stop(self, reason: str = "stopped") -> None:
        self.stop_reason = reason
        self.stop_event.set()

    def run(
        self,
        duration_s: float | None = None,
        idle_timeout_s: float | None = None,
        on_ready: Callable[[], None] | None = None,
        status_every_s: float | None = None,
    ) -> SinkStats:
        """Record until :meth:`stop`, ``duration_s`` (wall clock) or ``idle_timeout_s`` without
        data (counted from the first block); then close the file(s) and return the totals.
        ``on_ready`` is called once the subscription is declared."""
        sub = PayloadSubscription(self.session, self.selector)
        history_q = None
        if self.serve_history:
            history_q = self.session.declare_queryable(
                "silo/*/agent/alert/history", self._on_history
            )
        fetcher = _MetadataFetcher(self.session, self.metadata_timeout_s)
        fetcher.request("*")
        self._last_request["*"] = time.monotonic()
        if on_ready is not None:
            on_ready()
        t_start = t_status = time.monotonic()
        t_last_data = None
        try:
            while not self.stop_event.is_set():
                batch = sub.drain()
                if not batch:
                    rec = sub.poll(0.05)
                    batch = [rec] if rec is not None else []
                for rec in batch:
                    self._receive(rec.key, rec.payload, rec.receive_ns)
                self.sink.stats.unrecovered = sub.missed
                now = time.monotonic()
                if batch:
                    t_last_data = now
                try:
                    self.sink.flush_due()  # the tail of a stream that went idle too
                except RecordingWriteError as exc:
                    self._write_failed(exc)
                self._metadata(fetcher, now)
                if status_every_s and now - t_status >= status_every_s:
                    t_status = now
                    self.console(self.status_line(now - t_start))
                if duration_s is not None and now - t_start >= duration_s:
                    self.stop("duration reached")
                elif (
                    idle_timeout_s is not None
                    and t_last_data is not None
                    and now - t_last_data >= idle_timeout_s
                ):
                    self.stop(f"no data for {idle_timeout_s:g} s")
            for rec in sub.drain():  # what already arrived is kept
                self._receive(rec.key, rec.payload, rec.receive_ns)
            self.sink.stats.unrecovered = sub.missed
        finally:
            sub.close()
            if history_q is not None:
                history_q.undeclare()
            if fetcher.busy.is_set() or not fetcher.results.empty():
                fetcher.stop(self.metadata_timeout_s + 0.5)
            else:
                fetcher.stop(0.5)
            self._metadata(fetcher, time.monotonic(), request=False)
            stats = self.sink.close(self.stop_reason)
        return stats

    def status_line(self, elapsed_s: float) -> str:
        s, chans = self.sink.stats, self.sink.series.channels.values()
        return (
            f"  {elapsed_s:7.1f} s: {s.messages} blocks, {s.payload_bytes / 1e6:.1f} MB, "
            f"{len(chans)} channels, {sum(c.missing_blocks for c in chans)} lost"
            + (f" ({s.unrecovered} not recovered from the caches)" if s.unrecovered else "")
        )

    def _on_history(self, query) -> None:
        """Answer an alert-history query from the alert records recorded (a Zenoh thread:
        only a copy under a lock here). Stands in for the agent while it is down."""
        with self._alerts_lock:
            answers = [(b, list(recs)) for b, recs in self._alerts.items()]
        for bin_id, records in answers:
            key = wire.alert_history_key(bin_id)
            if query.key_expr.intersects(key):
                for rec in records:
                    query.reply(key, rec, encoding=wire.ENCODINGS[wire.ALERT_RECORD_TYPE])

    def _retain_alert(self, key: str, payload: bytes) -> None:
        parts = key.split("/")
        if len(parts) != 5 or parts[2:] != ["agent", "alert", "event"]:
            return
        try:
            wire.decode_alert(payload)
        except wire.WireError:
            return
        with self._alerts_lock:
            self._alerts.setdefault(parts[1], deque(maxlen=HISTORY_KEPT)).append(payload)

    def _receive(self, key: str, payload: bytes, receive_ns: int) -> None:
        if self.serve_history:
            self._retain_alert(key, payload)
        if self.sink.failed:
            self.sink.stats.not_written += 1
            return
        try:
            note = self.sink.receive(key, payload, receive_ns)
        except RecordingWriteError as exc:
            self._write_failed(exc)
            return
        if note is not None:
            self.notes += 1
            if self.notes <= self.max_notes:
                self.console(note)
            elif self.notes == self.max_notes + 1:
                self.console("(more continuity notes suppressed; see the summary at the end)")
        if key not in self._missing and not self.sink.has_channel_info(key):
            self._missing[key] = 0

    def _write_failed(self, exc: RecordingWriteError) -> None:
        self.on_error(
            f"RECORDING FAILED: {exc}; stopped after {self.sink.stats.messages} messages "
            f"({self.sink.stats.durable_messages} in complete chunks, readable)"
        )
        self.stop(f"write failed: {exc}")

    def _metadata(self, fetcher: _MetadataFetcher, now: float, request: bool = True) -> None:
        while True:
            try:
                runs, channels, problems = fetcher.results.get_nowait()
            except queue.Empty:
                break
            try:
                for run in runs:
                    self.sink.add_run(run)
                for info in channels:
                    self.sink.add_channel_info(info)
            except RecordingWriteError as exc:
                if not self.stop_event.is_set():
                    self._write_failed(exc)
            for p in problems:
                if p not in self.metadata_problems:
                    self.metadata_problems.append(p)
                    self.console(p)
        for key in [k for k in self._missing if self.sink.has_channel_info(k)]:
            del self._missing[key]
        if not request or fetcher.busy.is_set() or not fetcher.requests.empty():
            return
        bins = {}
        for key, tries in self._missing.items():
            if tries < self.max_tries:
                try:
                    bins.setdefault(wire.parse_data_key(key).bin_id, []).append(key)
                except wire.WireError:
                    self._missing[key] = self.max_tries
        for bin_id, keys in bins.items():
            if now - self._last_request.get(bin_id, -1e9) >= self.retry_s:
                self._last_request[bin_id] = now
                for k in keys:
                    self._missing[k] += 1
                fetcher.request(bin_id)
                break


@dataclass
class OfflineResult:
    stats: SinkStats
    summary: list[str]
    sink: RecordingSink | None = None


def record_from_sim(
    out_path: str,
    scenario: str = "model-400",
    seed: int = 0,
    duration_s: float | None = None,
    *,
    skip_s: float = 0.0,
    bin_id: str = "tlo1",
    accel_rate_hz: float | None = None,
    block_s: float = 0.1,
    start_ns: int = SAMPLE_START_NS,
    truth: bool = False,
    keys: list[str] | None = None,
    compression: str = "zstd",
    chunk_size: int = DEFAULT_CHUNK_BYTES,
    split_every_s: float | None = None,
    force: bool = False,
) -> OfflineResult:
    """Write a recording of a simulated run without Zenoh, reproducibly.

    Log time = publish time = the block's ``t0_ns``; chunks close by size only; no wall-clock or
    host name in the metadata. Same arguments and same software versions give the same bytes.
    ``skip_s``: simulate from 0 but record only blocks starting at or after ``skip_s`` (to keep
    the interesting end of a long scenario without its beginning); ``duration_s`` counts from 0.
    """
    if skip_s < 0:
        raise ValueError(f"skip_s must not be negative, got {skip_s}")
    if duration_s is not None and not duration_s > skip_s:
        raise ValueError(f"duration ({duration_s} s) must be longer than skip ({skip_s} s)")
    from drivers.sim_drivers import SimulatedDrivers  # the simulator only when asked for

    accept = KeyFilter(keys)
    drivers = SimulatedDrivers(
        scenario,
        seed=seed,
        bin_id=bin_id,
        accel_rate_hz=accel_rate_hz,
        block_s=block_s,
        start_ns=start_ns,
        truth=truth,
    )
    sink = RecordingSink(
        out_path,
        split_every_s=split_every_s,
        mode="offline-sim",
        selector=" ".join(keys) if keys else "silo/**",
        compression=compression,
        chunk_size=chunk_size,
        flush_every_s=None,
        fsync=False,
        wall_clock_metadata=False,
        partial=True,
        force=force,
    )
    reason = "end of simulated run"
    try:
        run = drivers.run_info()
        run.channels = [c for c in run.channels if accept(c.key)]
        sink.add_run(run)
        first_ns = start_ns + round(skip_s * 1e9)
        for batch in drivers.blocks(duration_s):
            for block in batch:
                key = block.key
                if block.t0_ns >= first_ns and accept(key):
                    sink.receive(key, wire.encode_block(block), block.t0_ns)
    except BaseException:
        reason = "interrupted"
        raise
    finally:
        stats = sink.close(reason)
    return OfflineResult(stats, sink.series.summary_lines(), sink)


def _raise(exc: BaseException):
    raise exc
