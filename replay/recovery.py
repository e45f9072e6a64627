"""One account of what a damaged (or intact) recording still holds, shared by every command.

``siloquake info``, ``repair``, ``replay``, ``analyze`` and ``export`` read a file with
:class:`replay.mcap_reader.Recording` and describe it with the same :class:`RecoveryReport` and
the same :func:`format_report`, so they cannot disagree: a file is *intact* only when its framing,
every chunk's CRC-32 and its summary all check out, and otherwise the report says how many
messages were recovered, how many blocks each channel lost and which chunks are bad.

Where the figures come from:

* framing, chunk CRCs and decompression: the reader (``Recording.recovery``); a chunk whose
  contents fail is only found once it is inflated, so a report is final only after every chunk
  was read (a full message pass, or :meth:`Recording.verify`; ``checked_chunks`` says so);
* messages the file should hold: the Statistics record of the summary (total and per channel),
  present only in files closed cleanly; ``messages_lost`` is then exact, else ``None`` (unknown:
  a truncated file does not say what it was going to hold);
* blocks lost per channel: sequence gaps in the recovered blocks (``drivers.continuity``),
  which count both blocks lost in the file and blocks the recorder never received; with a
  summary, also the channel's messages that the file lists but that could not be read.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

from drivers import wire
from drivers.continuity import ContinuityTracker
from replay import metadata as md
from replay.mcap_reader import Recording

#: What a file is, from its ``siloquake.recording`` record and its channels.
KIND_RECORDING = "recording"
KIND_JOURNAL = "alert journal"
KIND_AGENT = "recording with agent output"


@dataclass(frozen=True)
class BadChunk:
    """A chunk whose data could not be used: where, which log times it held, and why."""

    offset: int
    size_bytes: int
    log_start_ns: int
    log_end_ns: int
    reason: str


@dataclass(frozen=True)
class ChannelLoss:
    """One topic: messages recovered, messages the summary lists (None: no summary), blocks
    missing by sequence number among the recovered ones (sample channels only)."""

    key: str
    recovered: int
    listed: int | None = None
    missing_blocks: int = 0

    @property
    def unreadable(self) -> int:
        """Messages the file's summary lists on this topic that could not be read."""
        return max(0, self.listed - self.recovered) if self.listed is not None else 0

    @property
    def lost(self) -> int:
        """Blocks (messages) lost on this topic: the larger of the two counts (a block lost in
        a bad chunk is both a sequence gap and an unreadable listed message)."""
        return max(self.missing_blocks, self.unreadable)


@dataclass(frozen=True)
class RecoveryReport:
    """What one file holds and what of it was lost (see the module notes).

    status : ``complete`` (nothing wrong), ``truncated`` (no footer: intact prefix of a killed
        recorder), ``damaged`` (something inside skipped: bad chunk, corrupt record) or
        ``not-mcap``. Byte figures in bytes, times in ns since the Unix epoch.
    """

    source: str
    status: str
    kind: str
    file_bytes: int
    readable_bytes: int
    lost_bytes: int
    chunks: int
    intact_chunks: int
    bad_chunks: tuple[BadChunk, ...]
    bad_records: int
    messages_recovered: int
    messages_listed: int | None
    channels: tuple[ChannelLoss, ...]
    problems: tuple[str, ...]
    checked_chunks: bool
    has_summary: bool
    data_end: bool = False
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def messages_lost(self) -> int | None:
        """Messages listed in the summary but not recovered; None when the file has no summary."""
        if self.messages_listed is None:
            return None
        return max(0, self.messages_listed - self.messages_recovered)

    @property
    def blocks_lost(self) -> int:
        return sum(c.lost for c in self.channels)

    @property
    def channels_with_losses(self) -> tuple[ChannelLoss, ...]:
        return tuple(c for c in self.channels if c.lost)

    @property
    def intact(self) -> bool:
        """Everything the file was meant to hold is readable (footer, summary, every chunk)."""
        return self.status == "complete" and not self.bad_chunks and not self.messages_lost

    @property
    def data_lost(self) -> bool:
        """Some of the file is unreadable: a bad chunk or record, messages its summary lists,
        or bytes after the last intact record (a file cut exactly after a record, e.g. the
        journal of a killed agent, has lost none of what it holds)."""
        return bool(
            self.bad_chunks
            or self.bad_records
            or self.messages_lost
            or self.lost_bytes > 0
            or self.status == "not-mcap"
        )

    def to_dict(self) -> dict:
        """JSON-ready form (``--json`` of the commands, the ``siloquake.repair`` record)."""
        return {
            "source": self.source,
            "status": self.status,
            "kind": self.kind,
            "intact": self.intact,
            "data_lost": self.data_lost,
            "file_bytes": self.file_bytes,
            "readable_bytes": self.readable_bytes,
            "lost_bytes": self.lost_bytes,
            "chunks": self.chunks,
            "intact_chunks": self.intact_chunks,
            "bad_chunks": [
                {
                    "offset": b.offset,
                    "size_bytes": b.size_bytes,
                    "log_start_ns": b.log_start_ns,
                    "log_end_ns": b.log_end_ns,
                    "reason": b.reason,
                }
                for b in self.bad_chunks
            ],
            "bad_records": self.bad_records,
            "messages_recovered": self.messages_recovered,
            "messages_listed": self.messages_listed,
            "messages_lost": self.messages_lost,
            "blocks_lost": self.blocks_lost,
            "channels_with_losses": {
                c.key: {
                    "recovered": c.recovered,
                    "listed": c.listed,
                    "missing_blocks": c.missing_blocks,
                    "lost": c.lost,
                }
                for c in self.channels_with_losses
            },
            "has_summary": self.has_summary,
            "checked_chunks": self.checked_chunks,
            "problems": list(self.problems),
            "notes": list(self.notes),
        }


def file_kind(rec: Recording) -> str:
    """``alert journal`` (the agent's ``--journal``), ``recording with agent output`` (agent
    records beside sample blocks) or ``recording``."""
    content = next(iter(rec.metadata_named(md.RECORDING)), {}).get("content", "")
    names = {
        rec.schemas[c.schema_id].name for c in rec.channels.values() if c.schema_id in rec.schemas
    }
    sample = wire.SAMPLE_BLOCK_TYPE in names
    if "journal" in content or (names and not sample):
        return KIND_JOURNAL
    if sample and len(names) > 1:
        return KIND_AGENT
    return KIND_RECORDING


def build_report(
    rec: Recording,
    counts: Mapping[str, int],
    tracker: ContinuityTracker | None = None,
    *,
    checked_chunks: bool = True,
    accept: Callable[[str], bool] | None = None,
) -> RecoveryReport:
    """The report of ``rec`` after a pass over its messages.

    counts : messages recovered per topic in that pass (all topics for an honest file figure);
    tracker : the continuity of the sample blocks of that pass (sequence gaps), if kept;
    checked_chunks : every chunk was inflated (a full pass or ``rec.verify()``);
    accept : the topics the pass selected (None: all), so that the summary's counts of the
        others are not taken for lost messages.
    """
    r = rec.recovery
    listed: dict[str, int] | None = None
    if r.summary_channel_counts is not None:
        listed = {}
        for cid, n in r.summary_channel_counts.items():
            ch = rec.channels.get(cid)
            topic = ch.topic if ch is not None else f"<channel {cid}>"
            if accept is None or accept(topic):
                listed[topic] = listed.get(topic, 0) + int(n)
    keys = set(counts) | set(listed or ()) | set(tracker.channels if tracker else ())
    channels = tuple(
        ChannelLoss(
            key,
            int(counts.get(key, 0)),
            None if listed is None else listed.get(key, 0),
            tracker.channels[key].missing_blocks if tracker and key in tracker.channels else 0,
        )
        for key in sorted(keys)
    )
    bad = tuple(BadChunk(o, e - o, t0, t1, why) for o, e, t0, t1, why in r.bad_chunk_spans)
    # chunks whose header did not parse are counted by the reader but have no span
    bad_records = max(0, r.bad_chunks - len(bad)) + sum(
        1 for p in r.problems if p.startswith("bad record inside a chunk")
    )
    notes = []
    if r.summary_message_count is not None and listed is None:
        notes.append("the summary gives no per-channel message counts")
    return RecoveryReport(
        source=r.source,
        status=r.status,
        kind=file_kind(rec) if r.has_magic else "",
        file_bytes=r.file_bytes,
        readable_bytes=r.valid_bytes - r.skipped_bytes,
        lost_bytes=r.lost_bytes,
        chunks=r.chunks,
        intact_chunks=r.chunks - r.bad_chunks,
        bad_chunks=bad,
        bad_records=bad_records,
        messages_recovered=int(sum(counts.values())),
        messages_listed=(
            r.summary_message_count if accept is None or listed is None else sum(listed.values())
        ),
        channels=channels,
        problems=tuple(r.problems),
        checked_chunks=checked_chunks,
        has_summary=r.has_data_end and r.summary_message_count is not None,
        data_end=r.has_data_end,
        notes=tuple(notes),
    )


def is_block_message(rec: Recording, m) -> bool:
    """Whether message ``m`` of ``rec`` is recorded as a ``SampleBlock``."""
    return not m.raw and rec.record_type(m.channel_id) is None


def note_message(
    rec: Recording,
    m,
    counts: dict[str, int],
    tracker: ContinuityTracker,
    block: wire.Block | None = None,
) -> None:
    """Count one message of ``rec`` for its report and, for a sample block, follow its
    channel's continuity (what :func:`build_report` needs from a pass over the messages).
    ``block``: the message decoded already by the caller (its header is read otherwise)."""
    from replay.blocks import peek_block

    counts[m.key] = counts.get(m.key, 0) + 1
    if block is not None:
        tracker.observe(block)
    elif is_block_message(rec, m):
        try:
            tracker.observe(peek_block(m.payload))
        except wire.WireError:
            pass


def scan(rec: Recording) -> RecoveryReport:
    """A full pass over every message of ``rec`` (nothing kept): its final report."""
    counts: dict[str, int] = {}
    tracker = ContinuityTracker()
    for m in rec.messages():
        note_message(rec, m, counts, tracker)
    return build_report(rec, counts, tracker)


def check(rec: Recording) -> RecoveryReport | None:
    """None when ``rec`` is intact (footer, summary, every chunk CRC: chunks are inflated but
    no message is parsed, about 1 s per hour of recording), else its full :func:`scan` report."""
    if rec.verify().status == "complete":
        return None
    return scan(rec)


def _span_s(rec_start_ns: int | None, b: BadChunk) -> str:
    if rec_start_ns is None or not b.log_end_ns:
        return ""
    t0, t1 = (b.log_start_ns - rec_start_ns) / 1e9, (b.log_end_ns - rec_start_ns) / 1e9
    return f", log time {t0:.2f}-{t1:.2f} s"


def format_report(
    report: RecoveryReport, *, detail: bool = True, start_ns: int | None = None
) -> str:
    """Readable account: one headline, then (``detail``) what was lost, line by line.

    ``start_ns``: log time of the file's first message, to give bad chunks' times in s.
    """
    r = report
    name = r.source
    if r.status == "not-mcap":
        return f"{name}: not an MCAP file ({'; '.join(r.problems) or 'no magic bytes'})"
    if r.intact:
        head = (
            f"{name}: intact {r.kind}: {r.messages_recovered} messages in {r.chunks} chunks, "
            f"{r.file_bytes} bytes, summary and every chunk CRC check out"
        )
        if not r.checked_chunks:
            head = f"{name}: complete {r.kind} ({r.file_bytes} bytes, {r.chunks} chunks)"
        return head
    what = {
        "complete": "footer intact but data lost",
        "truncated": "truncated (no footer: the writer did not close it)",
        "damaged": "damaged",
    }.get(r.status, r.status)
    if r.status == "truncated" and r.data_end:
        what = "truncated after its last data (only the summary is missing)"
    lost = (
        f"{r.messages_lost} of {r.messages_listed} messages lost"
        if r.messages_lost is not None
        else "how many messages were lost is unknown (no summary)"
    )
    if not r.data_lost:
        lost = "no data in the file lost (only what its writer had not yet flushed)"
    bad = f", {len(r.bad_chunks)} bad chunk(s)" if r.bad_chunks else ""
    if r.bad_records:
        bad += f", {r.bad_records} unreadable record(s)"
    head = (
        f"{name}: {what}: recovered {r.messages_recovered} messages from "
        f"{r.intact_chunks} intact of {r.chunks} chunks{bad}; "
        f"{lost}; {r.readable_bytes} of {r.file_bytes} bytes readable, {r.lost_bytes} lost"
    )
    if not r.checked_chunks:
        head += " (chunk contents not checked yet)"
    if not detail:
        return head
    lines = [head]
    losses = r.channels_with_losses
    if losses:
        lines.append(f"  {r.blocks_lost} block(s) lost on {len(losses)} channel(s):")
        for c in losses[:8]:
            listed = f" of {c.listed} listed" if c.listed is not None else ""
            lines.append(f"    {c.key}: {c.lost} lost ({c.recovered} recovered{listed})")
        if len(losses) > 8:
            lines.append(f"    ... and {len(losses) - 8} more channel(s)")
    for b in r.bad_chunks[:5]:
        lines.append(
            f"  bad chunk at byte {b.offset} ({b.size_bytes} bytes{_span_s(start_ns, b)}): "
            f"{b.reason}"
        )
    others = [p for p in r.problems if "is damaged:" not in p]
    for p in others[:5]:
        lines.append(f"  - {p}")
    lines += [f"  note: {n}" for n in r.notes]
    return "\n".join(lines)


__all__ = [
    "BadChunk",
    "ChannelLoss",
    "KIND_AGENT",
    "KIND_JOURNAL",
    "KIND_RECORDING",
    "RecoveryReport",
    "build_report",
    "check",
    "file_kind",
    "format_report",
    "scan",
]
