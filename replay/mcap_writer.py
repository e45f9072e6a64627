"""Crash-safe MCAP writer for wire payloads.

One MCAP channel per Zenoh key expression (``topic == key``), message encoding ``protobuf`` with
the wire schema embedded as a serialized ``FileDescriptorSet`` (MCAP protobuf profile), so any MCAP
reader with a protobuf decoder (Foxglove, ``mcap`` CLI, ``mcap-protobuf-support``) can decode the
recording without siloquake. Payload bytes are stored exactly as they arrived.

Crash safety: messages are grouped in small compressed chunks. A chunk is closed and handed to
the operating system when it reaches ``chunk_size`` bytes (uncompressed) or when ``flush_every_s``
seconds (wall clock) have passed since the last one, and ``fsync``-ed if asked (at most once per
``flush_every_s``, and at every time-triggered flush). A process killed
at any moment therefore leaves a file whose every complete chunk is readable; what is lost is the
chunk being filled: at most ``flush_every_s`` of wall time and at most ``chunk_size`` bytes of data.
The summary section (index, statistics) is written by :meth:`RecordingWriter.close` only.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import BinaryIO

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from drivers import wire
from drivers.errors import SiloquakeError
from replay import metadata as md

DEFAULT_CHUNK_BYTES = 128 * 1024  # about 0.75 s of the 16+4-channel live stream (~170 kB/s)
DEFAULT_FLUSH_EVERY_S = 0.5
COMPRESSIONS = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}


class RecordingError(SiloquakeError, ValueError):
    """A recording cannot be written as asked (bad option, unwritable file)."""


def library_identifier() -> str:
    return f"siloquake/{wire.software_version()} {LIBRARY_IDENTIFIER}"


class RecordingWriter:
    """Writes wire payloads into one MCAP file.

    Parameters
    ----------
    output : path or binary stream (a stream is not closed by :meth:`close`)
    compression : ``"zstd"``, ``"lz4"`` or ``"none"`` (per chunk)
    chunk_size : close a chunk once it holds more than this many uncompressed bytes
    flush_every_s : also close the chunk in progress after this many seconds of ``clock``
        (None: only by size; what the reproducible offline recordings use)
    fsync : ``os.fsync`` the file after every chunk (survives power loss, not only a kill)
    clock : monotonic clock in seconds (injectable for tests)
    recording : contents of the ``siloquake.recording`` metadata record written at start
    """

    def __init__(
        self,
        output: str | os.PathLike | BinaryIO,
        *,
        compression: str = "zstd",
        chunk_size: int = DEFAULT_CHUNK_BYTES,
        flush_every_s: float | None = DEFAULT_FLUSH_EVERY_S,
        fsync: bool = True,
        clock: Callable[[], float] = time.monotonic,
        recording: dict[str, str] | None = None,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise RecordingError(
                f"compression must be one of {', '.join(COMPRESSIONS)}, not {compression!r}"
            )
        if not chunk_size > 0:
            raise RecordingError(f"chunk_size must be positive, got {chunk_size}")
        if flush_every_s is not None and not flush_every_s > 0:
            raise RecordingError(f"flush_every_s must be positive, got {flush_every_s}")
        if isinstance(output, (str, os.PathLike)):
            self.path: str | None = os.fspath(output)
            try:
                self._stream: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in close()
            except OSError as exc:
                raise RecordingError(f"cannot create {self.path!r}: {exc}") from None
            self._own_stream = True
        else:
            self.path = None
            self._stream = output
            self._own_stream = False
        self.compression = compression
        self.chunk_size = int(chunk_size)
        self.flush_every_s = flush_every_s
        self.fsync = fsync
        self._clock = clock
        self._writer = Writer(
            self._stream,
            chunk_size=self.chunk_size,
            compression=COMPRESSIONS[compression],
            index_types=IndexType.ALL,
            enable_crcs=True,
        )
        self._writer.start(profile="", library=library_identifier())
        self._schema_id = self._writer.register_schema(
            name=wire.SAMPLE_BLOCK_TYPE,
            encoding=md.SCHEMA_ENCODING,
            data=wire.file_descriptor_set(),
        )
        self._channels: dict[tuple[str, bool | str], int] = {}
        self._record_schemas: dict[str, int] = {}
        self._channel_infos: dict[str, bytes] = {}
        self._last_flush = self._last_sync = clock()
        self._pending = 0  # messages not yet in a complete chunk
        self.messages = 0
        self.payload_bytes = 0
        self.chunks_written = 0
        self.durable_messages = 0
        self.durable_log_time_ns: int | None = None
        self.first_log_time_ns: int | None = None
        self.last_log_time_ns: int | None = None
        self.closed = False
        self.add_metadata(
            md.RECORDING,
            {
                "format_version": md.FORMAT_VERSION,
                "library": library_identifier(),
                "compression": compression,
                "chunk_size_bytes": str(self.chunk_size),
                "flush_every_s": repr(flush_every_s),
                "fsync": "true" if fsync else "false",
                **(recording or {}),
            },
        )

    # ------------------------------------------------------------------ metadata
    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (written at once, between chunks)."""
        self._check_open()
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def add_run(self, run: wire.RunInfo) -> None:
        self.add_metadata(md.run_record_name(run), md.run_to_metadata(run))

    def add_channel_info(self, info: wire.ChannelInfo) -> bool:
        """Record a channel's metadata once (again only if it changed); True if written."""
        encoded = wire.encode_channel_info(info)
        if self._channel_infos.get(info.key) == encoded:
            return False
        self._channel_infos[info.key] = encoded
        self.add_metadata(md.channel_record_name(info), md.channel_to_metadata(info))
        return True

    def has_channel_info(self, key: str) -> bool:
        return key in self._channel_infos

    # ------------------------------------------------------------------ messages
    def write(
        self,
        key: str,
        payload: bytes,
        log_time_ns: int,
        publish_time_ns: int,
        sequence: int = 0,
        block: wire.Block | None = None,
    ) -> None:
        """Append one payload on channel ``key``.

        ``block`` is the payload's header (``replay.blocks.peek_block``); None marks a payload that
        is not a SampleBlock, which goes on a schema-less channel of the same topic so nothing
        received is ever dropped.
        """
        self._check_open()
        raw = block is None
        channel_id = self._channels.get((key, raw))
        if channel_id is None:
            if raw:
                channel_id = self._writer.register_channel(key, md.RAW_MESSAGE_ENCODING, 0, {})
            else:
                channel_id = self._writer.register_channel(
                    key, md.MESSAGE_ENCODING, self._schema_id, md.block_channel_metadata(block)
                )
            self._channels[(key, raw)] = channel_id
        before = self._stream.tell()
        self._writer.add_message(
            channel_id=channel_id,
            log_time=int(log_time_ns),
            data=payload,
            publish_time=int(publish_time_ns),
            sequence=int(sequence) & 0xFFFFFFFF,
        )
        self.messages += 1
        self._pending += 1
        self.payload_bytes += len(payload)
        if self.first_log_time_ns is None:
            self.first_log_time_ns = int(log_time_ns)
        self.last_log_time_ns = int(log_time_ns)
        if self._stream.tell() != before:  # the writer closed a chunk (size limit reached)
            self._chunk_done()
        else:
            self.flush_due()

    def flush_due(self) -> bool:
        """Flush if records wait and ``flush_every_s`` has passed since the last flush; call it
        while nothing arrives too (a stream gone idle), so the crash bound holds for the tail."""
        if (
            self._pending
            and self.flush_every_s is not None
            and self._clock() - self._last_flush >= self.flush_every_s
        ):
            self.flush()
            return True
        return False

    def write_record(
        self, key: str, payload: bytes, log_time_ns: int, type_name: str, durable: bool = True
    ) -> None:
        """Append a non-sample wire record (e.g. ``wire.ALERT_RECORD_TYPE``) with its schema.

        ``durable``: close the chunk at once (the agent's journal: rare and precious records).
        """
        self._check_open()
        channel_id = self._channels.get((key, type_name))
        if channel_id is None:
            schema_id = self._record_schemas.get(type_name)
            if schema_id is None:
                schema_id = self._record_schemas[type_name] = self._writer.register_schema(
                    name=type_name, encoding=md.SCHEMA_ENCODING, data=wire.file_descriptor_set()
                )
            channel_id = self._writer.register_channel(key, md.MESSAGE_ENCODING, schema_id, {})
            self._channels[(key, type_name)] = channel_id
        self._writer.add_message(
            channel_id=channel_id,
            log_time=int(log_time_ns),
            data=payload,
            publish_time=int(log_time_ns),
        )
        self.messages += 1
        self._pending += 1
        self.payload_bytes += len(payload)
        if durable:
            self.flush()
        else:
            self.flush_due()

    def _chunk_done(self, force_sync: bool = False) -> None:
        self.chunks_written += 1
        self.durable_messages = self.messages
        self.durable_log_time_ns = self.last_log_time_ns
        self._pending = 0
        self._last_flush = now = self._clock()
        # Out of Python's buffer in any case (a SIGKILL loses only what is still in-process);
        # onto the disk as well with fsync (power loss), at most once per flush interval so that
        # a fast replay-to-record does not wait for the disk after every chunk.
        self._stream.flush()
        if self.fsync and (
            force_sync or self.flush_every_s is None or now - self._last_sync >= self.flush_every_s
        ):
            self._last_sync = now
            self._sync()

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (and disk, with fsync)."""
        self._check_open()
        pending = self._pending
        self._writer.flush()
        if pending:
            self._chunk_done(force_sync=True)
        else:
            self._last_flush = self._clock()

    def _sync(self) -> None:
        self._stream.flush()
        try:
            os.fsync(self._stream.fileno())
        except (AttributeError, OSError, ValueError):  # BytesIO and other streams without a file
            pass

    @property
    def file_bytes(self) -> int:
        return self._stream.tell()

    @property
    def channel_count(self) -> int:
        return len(self._channels)

    # ------------------------------------------------------------------ close
    def close(self, records: list[tuple[str, dict[str, str]]] = ()) -> None:
        """Write the last chunk, the given metadata records, the summary and the footer."""
        if self.closed:
            return
        self.flush()
        for name, data in records:
            self.add_metadata(name, data)
        self._writer.finish()
        self.closed = True
        self._sync()
        if self._own_stream:
            self._stream.close()

    def _check_open(self) -> None:
        if self.closed:
            raise RecordingError("recording is already closed")

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
