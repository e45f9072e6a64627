"""How siloquake recordings describe themselves: MCAP metadata record names and their contents.

MCAP metadata records are ``name -> {str: str}`` maps. Every value here is a string: numbers as
their Python ``repr`` (exact round trip for floats, ``inf`` for unbounded ranges), lists as JSON.
Where an exact round trip matters the record also carries the wire message itself, base64-encoded
protobuf (``RunInfo`` / ``ChannelInfo`` of ``drivers.wire``), so a reader needs no parsing rules of
ours to get the original back; the readable fields are for people and for tools such as Foxglove.

Record names
------------
``siloquake.recording``   how and by what the file was written (recorder, mode, compression, ...)
``siloquake.run/<bin>``   one per run context (scenario, seed, bin, software version, events)
``siloquake.channel/<key>``  one per channel (sensor, location, direction, sensitivity, DAQ slot)
``siloquake.continuity``  dropped / out-of-order blocks of this file, written at clean close
``siloquake.continuity.series``  the same for all parts of a ``--split-every`` series so far
``siloquake.recording_end``  why and when the recorder stopped; absent if it was killed
``siloquake.repair``      written by ``siloquake repair`` into the file it produces

Run and channel records carry the bin / key in their name so that every record name in a file is
unique: tools that index metadata by name (Rerun's MCAP importer merges same-named records, Foxglove
lists them by name) keep them apart. :func:`base_name` gives the kind of a record.
"""

from __future__ import annotations

import base64
import json
from dataclasses import fields

from drivers import wire

RECORDING = "siloquake.recording"
RUN = "siloquake.run"
CHANNEL = "siloquake.channel"
CONTINUITY = "siloquake.continuity"
CONTINUITY_SERIES = "siloquake.continuity.series"
RECORDING_END = "siloquake.recording_end"
REPAIR = "siloquake.repair"

# Schema and encodings of the message channels (MCAP well-known protobuf profile).
SCHEMA_ENCODING = "protobuf"
MESSAGE_ENCODING = "protobuf"
# Payloads that are not a SampleBlock are still kept, on a channel without schema.
RAW_MESSAGE_ENCODING = "application/octet-stream"

FORMAT_VERSION = "1"


def base_name(name: str) -> str:
    """``siloquake.channel/silo/tlo1/ni/accel/SN44328`` -> ``siloquake.channel``."""
    return name.split("/", 1)[0]


def run_record_name(run: wire.RunInfo) -> str:
    return f"{RUN}/{run.bin_id}"


def channel_record_name(info: wire.ChannelInfo) -> str:
    return f"{CHANNEL}/{info.key}"


def _s(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (tuple, list)):
        return json.dumps(list(value))
    return str(value)


def run_to_metadata(run: wire.RunInfo) -> dict[str, str]:
    """``siloquake.run`` record of a run context (the sensor table is in the protobuf field)."""
    return {
        "bin_id": run.bin_id,
        "scenario": run.scenario,
        "seed": _s(int(run.seed)),
        "software_version": run.software_version,
        "start_ns": _s(int(run.start_ns)),
        "is_replay": _s(run.is_replay),
        "replay_source": run.replay_source,
        "description": run.description,
        "events_json": json.dumps(
            [
                {"kind": e.kind, "t_start_s": e.t_start_s, "t_end_s": e.t_end_s, "detail": e.detail}
                for e in run.events
            ]
        ),
        "channel_count": _s(len(run.channels)),
        "channel_keys_json": json.dumps([c.key for c in run.channels]),
        "schema_version": _s(wire.SCHEMA_VERSION),
        "run_info_protobuf_base64": base64.b64encode(wire.encode_run_info(run)).decode("ascii"),
    }


def run_from_metadata(data: dict[str, str]) -> wire.RunInfo:
    """Inverse of :func:`run_to_metadata`; raises :class:`wire.WireError` if it is unreadable."""
    try:
        raw = base64.b64decode(data["run_info_protobuf_base64"], validate=True)
    except (KeyError, ValueError) as exc:
        raise wire.WireError(f"siloquake.run metadata has no readable RunInfo: {exc}") from None
    return wire.decode_run_info(raw)


def channel_to_metadata(info: wire.ChannelInfo) -> dict[str, str]:
    """``siloquake.channel`` record: every ChannelInfo field, readable, plus the exact protobuf."""
    out = {"key": info.key}
    for f in fields(info):
        out[f.name] = _s(getattr(info, f.name))
    out["channel_info_protobuf_base64"] = base64.b64encode(wire.encode_channel_info(info)).decode(
        "ascii"
    )
    return out


def channel_from_metadata(data: dict[str, str]) -> wire.ChannelInfo:
    try:
        raw = base64.b64decode(data["channel_info_protobuf_base64"], validate=True)
    except (KeyError, ValueError) as exc:
        raise wire.WireError(
            f"siloquake.channel metadata has no readable ChannelInfo: {exc}"
        ) from None
    return wire.decode_channel_info(raw)


def block_channel_metadata(block: wire.Block) -> dict[str, str]:
    """Metadata of the MCAP Channel record itself, from the channel's first block.

    Always available (no query needed), so every channel in every file says what it carries.
    """
    return {
        "bin_id": block.bin_id,
        "source": block.source,
        "device_id": block.device_id,
        "channel_id": block.channel_id,
        "quantity": block.quantity,
        "unit": block.unit,
        "sample_rate_hz": _s(float(block.sample_rate_hz)),
    }
