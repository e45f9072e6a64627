"""Read siloquake MCAP recordings, complete or not, and say how much was recovered.

A complete file (footer present) and a file cut short by a crash are read the same way: one pass
over the record framing from the start of the file, which needs neither the footer nor the index.
Every record is bounds-checked before it is parsed, chunk contents are checked against their
CRC-32, and a damaged record is skipped (the reader looks for the next intact chunk) instead of
ending the read, so a truncated or corrupt file never raises: it yields every message that is still
intact and reports, in :class:`Recovery`, where and why the rest was lost.

When the footer is there, the file's own summary (statistics written by the writer) is cross-checked
against what was read, and the official ``mcap`` reader is what the interoperability tests use as
the independent reference.
"""

from __future__ import annotations

import mmap
import os
import struct
import threading
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import BinaryIO

import lz4.frame
import zstandard

from drivers import wire
from drivers.errors import InputError, SiloquakeError
from replay import metadata as md
from replay.blocks import peek_block
from replay.keys import KeyFilter

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT = 0x06, 0x07, 0x08, 0x09
OP_ATTACHMENT_INDEX, OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX = 0x0A, 0x0B, 0x0C, 0x0D
OP_SUMMARY_OFFSET, OP_DATA_END = 0x0E, 0x0F
KNOWN_OPCODES = frozenset(range(0x01, 0x10))

_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
# A chunk never inflates more than this (guards against a corrupt size asking for huge memory).
_MAX_INFLATION = 1024
_MAX_CHUNK_UNCOMPRESSED = 1 << 28  # 256 MiB: far above any chunk our writer makes
# Reused per thread (creating one per chunk costs as much as inflating; not thread-safe).
_LOCAL = threading.local()


def _zstd() -> zstandard.ZstdDecompressor:
    zd = getattr(_LOCAL, "zstd", None)
    if zd is None:
        zd = _LOCAL.zstd = zstandard.ZstdDecompressor()
    return zd


class RecordingReadError(InputError, ValueError):
    """The input cannot be opened at all (missing file, not a file)."""

    template = "cannot open {subject!r}: {reason}"


class _Bad(SiloquakeError):
    """Internal: a record whose contents do not parse."""


@dataclass(slots=True)
class RecordedMessage:
    """One recorded payload. ``raw`` marks a payload that is not a SampleBlock (no schema)."""

    key: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    channel_id: int
    raw: bool = False


@dataclass
class Channel:
    id: int
    topic: str
    message_encoding: str
    schema_id: int
    metadata: dict[str, str]


@dataclass
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class ChunkRef:
    offset: int  # of the record (opcode byte)
    end: int  # one past the record
    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data_start: int
    data_end: int


@dataclass
class Recovery:
    """What a read found: complete, truncated, damaged, and how much of it is usable.

    ``valid_bytes`` is the offset up to which the file's framing was intact (the end of the last
    complete record read); ``lost_bytes`` is what lies after it, unreadable. Message figures are
    filled in as messages are read (``messages_read``) and final after a full pass
    (``full_pass``).
    """

    source: str
    file_bytes: int
    valid_bytes: int = 0
    has_magic: bool = False
    has_data_end: bool = False
    has_footer: bool = False
    chunks: int = 0
    bad_chunks: int = 0
    skipped_bytes: int = 0  # inside the file, skipped over while resynchronising
    problems: list[str] = field(default_factory=list)
    messages_read: int = 0
    unknown_channel_messages: int = 0
    summary_message_count: int | None = None
    # From the file's Statistics record (written at clean close; None without a summary).
    summary_chunk_count: int | None = None
    summary_channel_counts: dict[int, int] | None = None
    # Chunks whose framing was intact but whose contents are not (CRC, size, decompression):
    # (record offset, record end, first and last log time in the chunk header ns, reason).
    bad_chunk_spans: list[tuple[int, int, int, int, str]] = field(default_factory=list)
    full_pass: bool = False

    @property
    def lost_bytes(self) -> int:
        return self.file_bytes - self.valid_bytes + self.skipped_bytes

    @property
    def truncated(self) -> bool:
        return self.has_magic and not self.has_footer

    @property
    def damaged(self) -> bool:
        return self.bad_chunks > 0 or self.skipped_bytes > 0 or not self.has_magic

    @property
    def status(self) -> str:
        """``complete``, ``truncated`` (crash: intact prefix), ``damaged`` or ``not-mcap``."""
        if not self.has_magic:
            return "not-mcap"
        if self.damaged:
            return "damaged"
        if self.truncated:
            return "truncated"
        return "complete"

    def summary_line(self) -> str:
        if self.status == "not-mcap":
            return f"{self.source}: not an MCAP file ({'; '.join(self.problems)})"
        if self.status == "complete":
            return f"{self.source}: complete ({self.file_bytes} bytes, {self.chunks} chunks)"
        what = (
            f"{self.source}: {self.status}, no footer"
            if self.truncated
            else (f"{self.source}: {self.status}")
        )
        counted = f"{self.messages_read} messages" if self.full_pass else "messages"
        data = (
            "all data intact, only the summary is missing"
            if self.has_data_end and not self.bad_chunks and not self.skipped_bytes
            else f"recovered {counted} in {self.chunks - self.bad_chunks} intact chunks"
        )
        return (
            f"{what}: {data}; {self.valid_bytes - self.skipped_bytes} of {self.file_bytes} "
            f"bytes readable, {self.lost_bytes} bytes lost"
            + (f" ({self.bad_chunks} bad chunk(s))" if self.bad_chunks else "")
        )

    def to_dict(self) -> dict:
        return {
            "status": self.status,
            "file_bytes": self.file_bytes,
            "valid_bytes": self.valid_bytes,
            "lost_bytes": self.lost_bytes,
            "has_footer": self.has_footer,
            "has_data_end": self.has_data_end,
            "chunks": self.chunks,
            "bad_chunks": self.bad_chunks,
            "messages_read": self.messages_read,
            "summary_message_count": self.summary_message_count,
            "unknown_channel_messages": self.unknown_channel_messages,
            "problems": list(self.problems),
        }


def _string(buf, pos: int, end: int) -> tuple[str, int]:
    if pos + 4 > end:
        raise _Bad("string length past end of record")
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > end:
        raise _Bad("string past end of record")
    try:
        return str(bytes(buf[pos : pos + n]), "utf-8"), pos + n
    except UnicodeDecodeError as exc:
        raise _Bad(f"string is not UTF-8: {exc}") from None


def _string_map(buf, pos: int, end: int) -> tuple[dict[str, str], int]:
    if pos + 4 > end:
        raise _Bad("map length past end of record")
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    stop = pos + n
    if stop > end:
        raise _Bad("map past end of record")
    out: dict[str, str] = {}
    while pos < stop:
        k, pos = _string(buf, pos, stop)
        v, pos = _string(buf, pos, stop)
        out[k] = v
    return out, pos


def _parse_schema(buf, pos: int, end: int) -> Schema:
    if pos + 2 > end:
        raise _Bad("schema too short")
    (sid,) = _U16.unpack_from(buf, pos)
    name, pos = _string(buf, pos + 2, end)
    enc, pos = _string(buf, pos, end)
    if pos + 4 > end:
        raise _Bad("schema data length past end")
    (n,) = _U32.unpack_from(buf, pos)
    if pos + 4 + n > end:
        raise _Bad("schema data past end")
    return Schema(sid, name, enc, bytes(buf[pos + 4 : pos + 4 + n]))


def _parse_channel(buf, pos: int, end: int) -> Channel:
    if pos + 4 > end:
        raise _Bad("channel too short")
    cid, sid = struct.unpack_from("<HH", buf, pos)
    topic, pos = _string(buf, pos + 4, end)
    enc, pos = _string(buf, pos, end)
    meta, pos = _string_map(buf, pos, end)
    return Channel(cid, topic, enc, sid, meta)


def _parse_metadata(buf, pos: int, end: int) -> tuple[str, dict[str, str]]:
    name, pos = _string(buf, pos, end)
    meta, _ = _string_map(buf, pos, end)
    return name, meta


def _parse_chunk(buf, offset: int, pos: int, end: int) -> ChunkRef:
    if pos + _CHUNK_HEAD.size > end:
        raise _Bad("chunk header past end of record")
    t_start, t_end, usize, crc, clen = _CHUNK_HEAD.unpack_from(buf, pos)
    pos += _CHUNK_HEAD.size
    if clen > 16 or pos + clen + 8 > end:
        raise _Bad("chunk compression field is corrupt")
    try:
        compression = str(bytes(buf[pos : pos + clen]), "ascii")
    except UnicodeDecodeError:
        raise _Bad("chunk compression name is not ASCII") from None
    pos += clen
    (dlen,) = _U64.unpack_from(buf, pos)
    pos += 8
    if pos + dlen != end:
        raise _Bad("chunk data length does not match the record length")
    if compression not in ("", "zstd", "lz4"):
        raise _Bad(f"unsupported chunk compression {compression!r}")
    if usize > _MAX_CHUNK_UNCOMPRESSED or (compression and usize > _MAX_INFLATION * dlen + 4096):
        raise _Bad(f"implausible uncompressed chunk size {usize}")
    return ChunkRef(offset, end, t_start, t_end, usize, crc, compression, pos, end)


def _statistics(rec: Recovery, buf, pos: int, end: int) -> None:
    """Message, chunk and per-channel message counts of a Statistics record (MCAP spec)."""
    head = struct.Struct("<QHIIIIQQ")
    if pos + head.size + 4 > end:
        if pos + 8 <= end:
            (rec.summary_message_count,) = _U64.unpack_from(buf, pos)
        return
    n_msg, _s, _c, _a, _m, n_chunks, _t0, _t1 = head.unpack_from(buf, pos)
    rec.summary_message_count, rec.summary_chunk_count = n_msg, n_chunks
    pos += head.size
    (n,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + n > end or n % 10:
        return
    counts = {}
    for i in range(n // 10):
        cid, count = struct.unpack_from("<HQ", buf, pos + 10 * i)
        counts[cid] = count
    rec.summary_channel_counts = counts


def _find_chunk(buf, start: int, size: int) -> int | None:
    """Offset of the next chunk record at or after ``start`` whose framing is consistent."""
    best = None
    for name in (b"zstd", b"lz4"):
        pattern = _U32.pack(len(name)) + name
        at = start
        while True:
            hit = buf.find(pattern, at)
            if hit < 0 or (best is not None and hit >= best + 9 + _CHUNK_HEAD.size - 4):
                break
            cand = hit - (9 + _CHUNK_HEAD.size - 4)
            at = hit + 1
            if cand < start or buf[cand] != OP_CHUNK:
                continue
            (length,) = _U64.unpack_from(buf, cand + 1)
            if cand + 9 + length > size:
                continue
            try:
                _parse_chunk(buf, cand, cand + 9, cand + 9 + length)
            except _Bad:
                continue
            best = cand if best is None else min(best, cand)
            break
    return best


class Recording:
    """An MCAP recording opened for reading (complete, truncated or damaged).

    ``source`` is a path, a bytes-like object or a binary stream. Opening scans the record framing
    (cheap: chunk payloads are skipped, not decompressed) and collects metadata, chunk positions
    and the :class:`Recovery` report; messages are decompressed as :meth:`messages` iterates.
    Opening raises only :class:`RecordingReadError` (cannot open the file at all); everything
    wrong inside the file is reported in ``recovery``.
    """

    def __init__(self, source: str | os.PathLike | bytes | bytearray | memoryview | BinaryIO):
        self._file = None
        self._mmap = None
        if isinstance(source, (str, os.PathLike)):
            path = os.fspath(source)
            try:
                self._file = open(path, "rb")  # noqa: SIM115 - closed in close()
            except OSError as exc:
                raise RecordingReadError(str(path), exc) from None
            size = os.fstat(self._file.fileno()).st_size
            buf = b""
            if size:
                try:
                    self._mmap = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
                    buf = self._mmap
                except (OSError, ValueError):  # not mappable (pipe, special file): read it
                    buf = self._file.read()
            name = path
        elif isinstance(source, (bytes, bytearray, memoryview)):
            buf, name = bytes(source) if isinstance(source, memoryview) else source, "<bytes>"
        elif hasattr(source, "read"):
            buf, name = source.read(), getattr(source, "name", "<stream>")
        else:
            raise RecordingReadError(type(source).__name__, "not a path or a readable stream")
        self._buf = buf
        self.source = str(name)
        self.size = len(buf)
        self.recovery = Recovery(self.source, self.size)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._metadata_refs: list[tuple[int, int]] = []  # parsed on first use
        self._metadata: list[tuple[str, dict[str, str]]] | None = None
        self.chunks: list[ChunkRef] = []
        self.header_library = ""
        self._bad_chunk_offsets: set[int] = set()
        self._order: list[ChunkRef | tuple[int, int]] = []
        self._summary_channels = False
        self._scan()

    # ------------------------------------------------------------------ framing pass
    def _scan(self) -> None:
        buf, size, rec = self._buf, self.size, self.recovery
        if size < 8 or bytes(buf[:8]) != MAGIC:
            rec.problems.append("file does not start with the MCAP magic bytes")
            return
        rec.has_magic = True
        pos = rec.valid_bytes = 8
        in_summary = False
        while pos < size:
            if pos + 9 > size:
                rec.problems.append(f"file ends inside a record header at byte {pos}")
                break
            opcode, length = _REC.unpack_from(buf, pos)
            end = pos + 9 + length
            if opcode not in KNOWN_OPCODES or end > size:
                if opcode in KNOWN_OPCODES and not self._more_chunks_after(pos + 1):
                    rec.problems.append(
                        f"file ends inside a record at byte {pos} (opcode 0x{opcode:02x}, "
                        f"{end - size} bytes missing)"
                    )
                    break
                nxt = _find_chunk(buf, pos + 1, size)
                if nxt is None:
                    rec.problems.append(f"unreadable data from byte {pos} to the end")
                    break
                rec.problems.append(f"skipped {nxt - pos} unreadable bytes at byte {pos}")
                rec.skipped_bytes += nxt - pos
                pos = nxt
                continue
            body = pos + 9
            try:
                if opcode == OP_CHUNK:
                    if not in_summary:
                        chunk = _parse_chunk(buf, pos, body, end)
                        self.chunks.append(chunk)
                        self._order.append(chunk)
                        rec.chunks += 1
                elif opcode == OP_METADATA:
                    self._metadata_refs.append((body, end))
                elif opcode == OP_SCHEMA:
                    s = _parse_schema(buf, body, end)
                    self.schemas.setdefault(s.id, s)
                elif opcode == OP_CHANNEL:
                    c = _parse_channel(buf, body, end)
                    self.channels.setdefault(c.id, c)
                    if in_summary:
                        self._summary_channels = True
                elif opcode == OP_MESSAGE and not in_summary:
                    self._order.append((body, end))
                elif opcode == OP_HEADER:
                    _profile, p2 = _string(buf, body, end)
                    self.header_library, _ = _string(buf, p2, end)
                elif opcode == OP_DATA_END:
                    rec.has_data_end = in_summary = True
                elif opcode == OP_STATISTICS:
                    _statistics(rec, buf, body, end)
                elif opcode == OP_FOOTER:
                    if end + 8 <= size and bytes(buf[end : end + 8]) == MAGIC:
                        rec.has_footer = True
                        rec.valid_bytes = end + 8
                    else:
                        rec.problems.append("footer is not followed by the closing magic bytes")
                        rec.valid_bytes = end
                    return
            except _Bad as exc:
                rec.problems.append(f"bad record (opcode 0x{opcode:02x}) at byte {pos}: {exc}")
                if opcode == OP_CHUNK:
                    rec.bad_chunks += 1
                    rec.chunks += 1
                rec.skipped_bytes += end - pos
            pos = end
            rec.valid_bytes = pos
        if rec.has_magic and not rec.has_footer and not rec.problems:
            rec.problems.append(f"file ends at byte {size} without a footer")

    def _more_chunks_after(self, pos: int) -> bool:
        return _find_chunk(self._buf, pos, self.size) is not None

    # ------------------------------------------------------------------ messages
    def messages(
        self,
        keys: Iterable[str] | Callable[[str], bool] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
        include_raw: bool = True,
    ) -> Iterator[RecordedMessage]:
        """Messages in file order (the order they were received), filtered by topic and time.

        ``keys``: key expressions (any includes the topic) or a predicate. ``start_ns`` and
        ``end_ns`` bound the log time (``start <= t < end``). Damaged chunks are skipped and
        reported in ``recovery``; this never raises on bad file contents.
        """
        accept = keys if callable(keys) else KeyFilter(keys)
        rec = self.recovery
        rec.messages_read = 0
        full = start_ns is None and end_ns is None and keys is None
        for item in self._order:
            if isinstance(item, tuple):
                yield from self._records(
                    self._buf,
                    item[0] - 9,
                    item[1],
                    accept,
                    start_ns,
                    end_ns,
                    include_raw,
                    single=True,
                )
                continue
            if self._summary_channels and (
                (start_ns is not None and item.message_end_time < start_ns)
                or (end_ns is not None and item.message_start_time >= end_ns)
            ):
                continue  # every channel is known from the summary: safe to skip the chunk
            data = self._chunk_data(item)
            if data is None:
                continue
            yield from self._records(data, 0, len(data), accept, start_ns, end_ns, include_raw)
        rec.full_pass = full or rec.full_pass

    def _chunk_data(self, chunk: ChunkRef) -> bytes | None:
        raw = self._buf[chunk.data_start : chunk.data_end]
        try:
            if chunk.compression == "zstd":
                # A zstd frame that states its own content size is inflated to that size
                # whatever max_output_size says: check it first (a 50-byte frame can claim GBs).
                claimed = zstandard.frame_content_size(bytes(raw[:18]))
                if claimed >= 0 and claimed != chunk.uncompressed_size:
                    raise _Bad(
                        f"zstd frame says {claimed} bytes, chunk header says "
                        f"{chunk.uncompressed_size}"
                    )
                data = _zstd().decompress(raw, max_output_size=chunk.uncompressed_size)
            elif chunk.compression == "lz4":
                # Bounded by the chunk header's size (itself bounded by the compressed size).
                data = lz4.frame.LZ4FrameDecompressor().decompress(
                    bytes(raw), max_length=chunk.uncompressed_size
                )
            else:
                data = bytes(raw)
            if len(data) != chunk.uncompressed_size:
                raise _Bad(
                    f"chunk inflates to {len(data)} bytes, header says {chunk.uncompressed_size}"
                )
            if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
                raise _Bad("chunk CRC-32 does not match its contents")
        except Exception as exc:  # noqa: BLE001 - any decompressor error means a damaged chunk
            if chunk.offset not in self._bad_chunk_offsets:
                self._bad_chunk_offsets.add(chunk.offset)
                rec = self.recovery
                rec.bad_chunks += 1
                rec.skipped_bytes += chunk.end - chunk.offset  # its data is lost
                rec.bad_chunk_spans.append(
                    (
                        chunk.offset,
                        chunk.end,
                        chunk.message_start_time,
                        chunk.message_end_time,
                        str(exc),
                    )
                )
                rec.problems.append(f"chunk at byte {chunk.offset} is damaged: {exc}")
            return None
        return data

    def verify(self) -> Recovery:
        """Inflate and CRC-check every chunk (messages are not parsed), so that ``recovery``
        knows about damaged chunk contents before anything is read; returns it."""
        for chunk in self.chunks:
            self._chunk_data(chunk)
        return self.recovery

    def _records(self, data, pos, stop, accept, start_ns, end_ns, include_raw, single=False):
        rec = self.recovery
        channels = self.channels
        while pos < stop:
            if pos + 9 > stop:
                rec.problems.append("record header cut short inside a chunk")
                return
            opcode, length = _REC.unpack_from(data, pos)
            body, end = pos + 9, pos + 9 + length
            if end > stop:
                rec.problems.append("record runs past the end of its chunk")
                return
            pos = end
            try:
                if opcode == OP_MESSAGE:
                    if length < _MSG.size:
                        raise _Bad("message record too short")
                    cid, seq, log_t, pub_t = _MSG.unpack_from(data, body)
                    if start_ns is not None and log_t < start_ns:
                        continue
                    if end_ns is not None and log_t >= end_ns:
                        continue
                    ch = channels.get(cid)
                    payload = bytes(data[body + _MSG.size : end])
                    if ch is None:
                        rec.unknown_channel_messages += 1
                        try:
                            topic, raw = peek_block(payload).key, False
                        except wire.WireError:
                            continue
                    else:
                        topic, raw = ch.topic, ch.schema_id == 0
                    if raw and not include_raw:
                        continue
                    if not accept(topic):
                        continue
                    rec.messages_read += 1
                    yield RecordedMessage(topic, payload, log_t, pub_t, seq, cid, raw)
                elif opcode == OP_CHANNEL:
                    c = _parse_channel(data, body, end)
                    channels.setdefault(c.id, c)
                elif opcode == OP_SCHEMA:
                    s = _parse_schema(data, body, end)
                    self.schemas.setdefault(s.id, s)
            except _Bad as exc:
                rec.problems.append(f"bad record inside a chunk: {exc}")
            if single:
                return

    # ------------------------------------------------------------------ helpers
    @property
    def metadata(self) -> list[tuple[str, dict[str, str]]]:
        """Every readable metadata record ``(name, {key: value})`` in file order."""
        if self._metadata is None:
            self._metadata = []
            for body, end in self._metadata_refs:
                try:
                    self._metadata.append(_parse_metadata(self._buf, body, end))
                except _Bad as exc:
                    self.recovery.problems.append(f"bad metadata record at byte {body - 9}: {exc}")
        return self._metadata

    @property
    def start_ns(self) -> int | None:
        """Earliest log time in any intact chunk header (ns), None for an empty recording."""
        times = [c.message_start_time for c in self.chunks]
        return min(times) if times else None

    @property
    def end_ns(self) -> int | None:
        times = [c.message_end_time for c in self.chunks]
        return max(times) if times else None

    def record_type(self, channel_id: int) -> str | None:
        """Schema name of an agent record channel (``siloquake.v1.AlertRecord``, ...); None for
        sample-block channels, raw payloads and unknown channels."""
        ch = self.channels.get(channel_id)
        schema = self.schemas.get(ch.schema_id) if ch is not None else None
        if schema is None or schema.name == wire.SAMPLE_BLOCK_TYPE:
            return None
        return schema.name

    def metadata_named(self, name: str) -> list[dict[str, str]]:
        """Records of one kind: ``name`` itself or ``name/<anything>`` (run and channel records)."""
        return [d for n, d in self.metadata if md.base_name(n) == name]

    def runs(self) -> list[wire.RunInfo]:
        """Run contexts in the file; unreadable records are reported and skipped."""
        out = []
        for data in self.metadata_named(md.RUN):
            try:
                out.append(md.run_from_metadata(data))
            except wire.WireError as exc:
                self.recovery.problems.append(str(exc))
        return out

    def channel_infos(self) -> dict[str, wire.ChannelInfo]:
        """Channel metadata by key (the latest record of a key wins)."""
        out: dict[str, wire.ChannelInfo] = {}
        for data in self.metadata_named(md.CHANNEL):
            try:
                info = md.channel_from_metadata(data)
            except wire.WireError as exc:
                self.recovery.problems.append(str(exc))
                continue
            out[info.key] = info
        return out

    def close(self) -> None:
        if self._mmap is not None:
            self._mmap.close()
            self._mmap = None
        if self._file is not None:
            self._file.close()
            self._file = None
        self._buf = b""

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_all(source, **kwargs) -> tuple[list[RecordedMessage], Recovery]:
    """Every message of a recording and the recovery report (convenience for tools and tests)."""
    with Recording(source) as r:
        msgs = list(r.messages(**kwargs))
        return msgs, r.recovery


__all__ = ["Recording", "RecordedMessage", "Recovery", "RecordingReadError", "read_all"]
