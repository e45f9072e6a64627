"""Rewrite a truncated or damaged recording into a valid, indexed MCAP file.

Everything the reader can still recover (every message of every intact chunk, every metadata
record, the channel and schema definitions) is written, bytes and timestamps unchanged, into a new
file with summary, index and footer, plus a ``siloquake.repair`` record that says what was lost and
a continuity report recomputed from the recovered blocks. The new file is written beside the
target and moved into place only when complete, so a crash during repair never leaves a half file.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

from drivers import wire
from drivers.continuity import ContinuityTracker
from replay import metadata as md
from replay.blocks import peek_block
from replay.mcap_reader import Recording, Recovery
from replay.mcap_writer import DEFAULT_CHUNK_BYTES, RecordingError, RecordingWriter
from replay.recorder import continuity_metadata
from replay.recovery import RecoveryReport, build_report, format_report

_WRITER_FIELDS = (
    "format_version",
    "library",
    "compression",
    "chunk_size_bytes",
    "flush_every_s",
    "fsync",
)


class RepairError(RecordingError):
    """Repair refused or impossible (nothing readable, output exists, input is already fine)."""


@dataclass
class RepairResult:
    source: str
    output: str
    recovery: Recovery
    messages: int
    metadata_records: int
    summary: list[str]
    report: RecoveryReport  # what the source held and lost (the same account ``info`` gives)


def default_output(path: str) -> str:
    stem, ext = os.path.splitext(path)
    return f"{stem}.repaired{ext or '.mcap'}"


def repair(
    src: str,
    dst: str | None = None,
    *,
    compression: str = "zstd",
    chunk_size: int = DEFAULT_CHUNK_BYTES,
    force: bool = False,
    overwrite: bool = False,
) -> RepairResult:
    """Write the recoverable content of ``src`` into ``dst`` (default ``<stem>.repaired.mcap``).

    ``dst == src`` repairs in place (the original is replaced only after the new file is
    complete). A complete file is rewritten only with ``force``; an existing ``dst`` other than
    ``src`` is replaced only with ``overwrite``.
    """
    dst = default_output(src) if dst is None else dst
    in_place = os.path.abspath(dst) == os.path.abspath(src)
    if os.path.exists(dst) and not (in_place or overwrite):
        raise RepairError(f"{dst} exists; choose another output or allow overwriting")
    tmp = f"{dst}.tmp-{os.getpid()}"
    stale = remove_stale_temporaries(dst)
    with Recording(src) as rec:
        if rec.recovery.status == "not-mcap":
            raise RepairError(f"{src} is not an MCAP file: nothing to repair")
        # A chunk that fails its CRC is found only when inflated: check them all first, so a
        # file with an intact footer but a bad chunk is salvaged, not called valid.
        rec.verify()
        if rec.recovery.status == "complete" and not force:
            raise RepairError(
                f"{src} is intact (footer, summary and every chunk CRC check out): nothing to "
                "repair (use force to rewrite it anyway)"
            )
        original = dict(next(iter(rec.metadata_named(md.RECORDING)), {}))
        recording = {k: v for k, v in original.items() if k not in _WRITER_FIELDS}
        recording["repaired_from"] = os.path.basename(src)
        tracker = ContinuityTracker()
        counts: dict[str, int] = {}
        n = 0
        try:
            writer = RecordingWriter(
                tmp,
                compression=compression,
                chunk_size=chunk_size,
                flush_every_s=None,
                fsync=True,
                recording=recording,
            )
            n_meta = 0
            for name, data in rec.metadata:
                if name != md.RECORDING:
                    writer.add_metadata(name, data)
                    n_meta += 1
            for m in rec.messages():
                block = None
                if not m.raw:
                    try:
                        block = peek_block(m.payload)
                    except wire.WireError:
                        block = None
                if block is not None:
                    tracker.observe(block)
                if block is None and not m.raw and (rt := rec.record_type(m.channel_id)):
                    writer.write_record(m.key, m.payload, m.log_time_ns, rt, durable=False)
                else:
                    writer.write(
                        m.key, m.payload, m.log_time_ns, m.publish_time_ns, m.sequence, block
                    )
                counts[m.key] = counts.get(m.key, 0) + 1
                n += 1
            r = rec.recovery
            report = build_report(rec, counts, tracker)
            lost = report.channels_with_losses
            repair_record = {
                "source": os.path.basename(src),
                "source_status": r.status,
                "source_bytes": str(r.file_bytes),
                "readable_bytes": str(r.valid_bytes - r.skipped_bytes),
                "lost_bytes": str(r.lost_bytes),
                "intact_chunks": str(r.chunks - r.bad_chunks),
                "bad_chunks": str(r.bad_chunks),
                "recovered_messages": str(n),
                "listed_messages": ""
                if report.messages_listed is None
                else str(report.messages_listed),
                "lost_messages": "" if report.messages_lost is None else str(report.messages_lost),
                "blocks_lost": str(report.blocks_lost),
                "blocks_lost_per_channel": json.dumps({c.key: c.lost for c in lost}),
                "report": format_report(report, start_ns=rec.start_ns),
                "problems": "\n".join(r.problems),
                "software_version": wire.software_version(),
            }
            writer.close(
                [
                    (md.CONTINUITY, continuity_metadata(tracker, "repaired")),
                    (md.REPAIR, repair_record),
                ]
            )
        except BaseException:
            if os.path.exists(tmp):
                os.remove(tmp)
            raise
        recovery = rec.recovery
    os.replace(tmp, dst)
    lines = tracker.summary_lines()
    lines += [f"removed {t}, left by a repair that was killed" for t in stale]
    return RepairResult(src, dst, recovery, n, n_meta, lines, report)


def remove_stale_temporaries(dst: str) -> list[str]:
    """Remove ``<dst>.tmp-<pid>`` files whose repair process no longer runs (it was killed:
    SIGKILL leaves no chance to clean up). Our own partial output, never the user's data."""
    folder = os.path.dirname(os.path.abspath(dst))
    prefix = os.path.basename(dst) + ".tmp-"
    removed = []
    for name in os.listdir(folder):
        pid = name[len(prefix) :]
        if not name.startswith(prefix) or not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
            continue  # that repair is still running
        except ProcessLookupError:
            pass
        except PermissionError:
            continue  # a live process of another user
        path = os.path.join(folder, name)
        os.remove(path)
        removed.append(path)
    return removed
