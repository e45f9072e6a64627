"""``siloquake agent --from-recording``: the live agent on recorded files, at full speed, no Zenoh.

The payloads of the files go, in the order they were received, through the same
:class:`agent.service.runtime.AgentRuntime` code as live (``_begin`` makes the pipeline, ``_handle``
decodes and ingests, ``_emit`` builds the alert records and writes the journal), on a runtime that
has no Zenoh session: nothing is declared, nothing is published, no socket is opened. The channel
metadata and run clock are those a replay would serve (:func:`replay.player.replay_run_info`), so
the journal is the one a live agent writes while the files are replayed into it.

Several files: sorted by their first log time, files whose run context names the same run
(same bin and ``start_ns``: the parts of a split recording, ``siloquake record --split-every``)
continue each other and are one run (one pipeline); any other file starts a new run with a new
pipeline, as an agent started afresh for it would. All runs write into the one journal, in time
order; as in a live journal kept across runs, alert ids start again at 1 in each run.

As live, blocks on keys the files' metadata does not announce are refused by admission. One
difference: a file with no channel metadata at all gets its channels from its first 2 s of
blocks (a live agent would wait for drivers that a file cannot give).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from agent.monitor.alerts import AlertEvent
from agent.monitor.config import AgentConfig
from agent.monitor.pipeline import Step
from agent.service.resume import open_journal
from agent.service.runtime import AgentRuntime, AgentSummary, _is_input
from drivers import wire
from drivers.continuity import ContinuityTracker
from drivers.outputs import commit, partial_path
from replay.blocks import peek_block
from replay.mcap_reader import RecordedMessage, Recording
from replay.player import replay_run_info
from replay.recovery import RecoveryReport, build_report, is_block_message, note_message

# Log time read before the pipeline starts, as the live agent's first batch (what arrived before
# the metadata answered): tells a run joined mid-way, and gives the channel list of files
# without channel metadata.
HEAD_S = 2.0


@dataclass
class OfflineRun:
    """One run: the files that continue each other, and what the agent saw in them."""

    index: int
    files: list[str]
    start_ns: int
    summary: AgentSummary


@dataclass
class OfflineResult:
    runs: list[OfflineRun] = field(default_factory=list)
    reports: list[RecoveryReport] = field(default_factory=list)  # one per file, in run order

    @property
    def blocks(self) -> int:
        return sum(r.summary.blocks for r in self.runs)

    @property
    def data_lost(self) -> list[RecoveryReport]:
        return [r for r in self.reports if r.data_lost]


def plan_runs(recordings: list[Recording], bin_id: str) -> list[list[Recording]]:
    """Group the files into runs (see the module docstring): time order, same run context."""
    ordered = sorted(recordings, key=lambda r: (r.start_ns is None, r.start_ns or 0))
    groups: list[list[Recording]] = []
    previous = None
    for rec in ordered:
        run = next((x for x in rec.runs() if x.bin_id == bin_id), None)
        key = run.start_ns if run is not None and run.start_ns else None
        if groups and key is not None and key == previous:
            groups[-1].append(rec)
        else:
            groups.append([rec])
        previous = key
    return groups


def _bin_input(bin_id: str) -> Callable[[str], bool]:
    prefix = f"silo/{bin_id}/"
    return lambda key: key.startswith(prefix) and _is_input(key)


def run_recordings(
    recordings: list[Recording],
    bin_id: str,
    config: AgentConfig,
    journal: str | Path | None = None,
    *,
    force: bool = False,
    hht: bool = True,
    on_step: Callable[[OfflineRun, Step], None] | None = None,
    console: Callable[[str], None] | None = None,
    stop: Callable[[], bool] = lambda: False,
    bin_source: str | None = None,
) -> OfflineResult:
    """Run the agent over ``recordings`` (opened) for ``bin_id``; the journal is written as
    ``journal.partial`` and renamed to ``journal`` when complete (replacing one only with
    ``force``). ``on_step(run, step)`` sees every step, with the alerts as journaled;
    ``bin_source`` as :class:`AgentRuntime` (the recorded ``RunInfo.bin``)."""
    result = OfflineResult()
    writer = None
    tmp = None
    if journal is not None:
        tmp = partial_path(journal)
        writer = open_journal(Path(tmp), [])
    accept = _bin_input(bin_id)
    try:
        for index, group in enumerate(plan_runs(recordings, bin_id)):
            if stop():
                break
            run = replay_run_info(group, bin_id)
            runtime = AgentRuntime(None, bin_id, config, hht=hht, publish=False, resume=False,
                                   console=console, bin_source=bin_source)  # fmt: skip
            runtime._journal = writer  # every run into the one journal; closed here, not there
            off = OfflineRun(index, [r.source for r in group], run.start_ns, runtime.summary)
            result.runs.append(off)
            step_cb = None if on_step is None else (lambda step, o=off: on_step(o, step))
            messages = _messages(group, accept, result.reports)
            t = time.process_time()
            first = _head(messages, run, runtime)
            if first is None:
                continue  # nothing of this bin in these files
            off.start_ns = runtime.summary.start_ns
            for m, block in first:
                runtime._handle(m.key, m.payload, step_cb, block)
            for m, block in messages:
                if stop():
                    break
                runtime._handle(m.key, m.payload, step_cb, block)
            runtime._release_held(step_cb, everything=True)
            runtime.summary.processing_s += time.process_time() - t
            runtime._journal = None
            runtime.close()
    except BaseException:
        if writer is not None:
            writer.close()
            os.unlink(tmp)  # an interrupted or failed run leaves no journal behind
        raise
    if writer is not None:
        writer.close()
        if stop():
            os.unlink(tmp)  # interrupted: a journal of part of the files would mislead
        else:
            commit(tmp, journal, force=force)
    return result


Input = tuple[RecordedMessage, wire.Block | None]


def _messages(
    group: list[Recording], accept: Callable[[str], bool], reports: list[RecoveryReport]
) -> Iterator[Input]:
    """The bin's input payloads of ``group`` in file order, each with its decoded block (None
    if it does not decode: the agent reports it); after each file, its recovery report (from
    this same pass over every message) is appended to ``reports``. A block is decoded once,
    for the report's continuity and for the agent."""
    for rec in group:
        counts: dict[str, int] = {}
        tracker = ContinuityTracker()
        for m in rec.messages():
            if not accept(m.key):
                note_message(rec, m, counts, tracker)
                continue
            block = None
            if is_block_message(rec, m):
                try:
                    block = wire.decode_block(m.payload)
                except wire.WireError:
                    pass
            note_message(rec, m, counts, tracker, block)
            yield m, block
        reports.append(build_report(rec, counts, tracker))


def _head(messages: Iterator[Input], run: wire.RunInfo, runtime: AgentRuntime) -> list | None:
    """Start the pipeline from the run context (channels, clock) and the first messages, as
    the live agent does once the metadata has answered; returns those messages to feed."""
    first: list[Input] = []
    for m, block in messages:
        first.append((m, block))
        if m.log_time_ns - first[0][0].log_time_ns > HEAD_S * 1e9:
            break
    if not first:
        return None
    received = [m for m, _ in first]
    channels = list(run.channels) or _infos_from_blocks(received)
    t0s = []
    for m in received:
        try:
            t0s.append(peek_block(m.payload).t0_ns)
        except wire.WireError:
            continue
    start_ns = run.start_ns or (min(t0s) if t0s else received[0].log_time_ns)
    # the live agent's admission of the announced channels (agent.monitor.admission)
    runtime._begin(runtime._admissible(channels), start_ns, received, run)
    return first


def _infos_from_blocks(received: list[RecordedMessage]) -> list[wire.ChannelInfo]:
    """Minimal channel metadata from the first blocks, for a file that holds none (a live agent
    would wait for the drivers' metadata, which a file without it can never give)."""
    infos: dict[str, wire.ChannelInfo] = {}
    for m in received:
        if not _is_input(m.key):
            continue
        try:
            b = wire.decode_block(m.payload)
        except wire.WireError:
            continue
        infos.setdefault(b.key, wire.ChannelInfo(b.bin_id, b.source, b.device_id, b.channel_id,
                                                 b.quantity, b.sample_rate_hz))  # fmt: skip
    return list(infos.values())


def alert_json(run: int, start_ns: int, e: AlertEvent, config: AgentConfig) -> dict:
    """One ``--json`` line of an alert transition: what the journal record says, readable."""
    rule = next((r for r in config.rules if r.name == e.rule), None)
    finite = [v for v in e.values.values() if math.isfinite(v)]
    above = rule.above if rule is not None else True
    value = (max(finite) if above else min(finite)) if finite else None
    return {
        "type": "alert",
        "run": run,
        "t_s": round(e.t_s, 6),
        "t_ns": start_ns + round(e.t_s * 1e9),
        "state": e.kind,
        "rule": e.rule,
        "severity": e.severity.name.lower(),
        "id": e.alert_id,
        "value": value,
        "values": {k: float(v) for k, v in sorted(e.values.items())},
        "channels": list(e.channels),
        "onset_s": round(e.onset_s, 6) if math.isfinite(e.onset_s) else None,
        "message": e.message,
    }


__all__ = ["OfflineResult", "OfflineRun", "alert_json", "plan_runs", "run_recordings"]
