"""The wire contract: the one place that defines key expressions and payloads.

Everything that publishes, subscribes, records or replays goes through this module.

Key expressions (Zenoh)
-----------------------
``silo/<bin_id>/<source>/<quantity>/<channel>``, for example ``silo/tlo1/ni/accel/SN44328``,
``silo/tlo1/hbm/force/LC1`` or ``silo/tlo1/hbm/tray_mass/TRAY``; so ``silo/tlo1/**`` selects a
bin and ``silo/*/ni/accel/*`` every accelerometer. Reserved sources: ``truth`` (simulator ground
truth), ``agent`` (derived results), ``meta`` (queryable channel metadata and run context, never
put).

Payloads
--------
Protocol Buffers, package ``siloquake.v1`` (``docs/siloquake.proto`` is the ``.proto`` text). The
schema is built here as a ``FileDescriptorProto`` so no code generation step is needed; the
serialized ``FileDescriptorSet`` is what recordings embed, so any protobuf reader can decode them
without us.

* ``SampleBlock``: one block of samples of one channel, as one device read produces it.
* ``ChannelInfo``: what a channel is (sensor, location, direction, sensitivity, range, DAQ slot,
  instrument response). Served to late joiners by a queryable on ``silo/<bin>/meta/...``.
* ``RunInfo``: run context (scenario, seed, software version, replay marker, injected events,
  the bin described as the agent's ``[bin]``: ``BinDescription``).
"""

from __future__ import annotations

import functools
import hashlib
import math
import re
from dataclasses import dataclass, field
from importlib import metadata as _metadata

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError

from drivers.errors import SiloquakeError

SCHEMA_VERSION = 1
PACKAGE = "siloquake.v1"
KEY_ROOT = "silo"

# Per-block quality flags (bit mask in SampleBlock.quality).
SATURATED = 1  # at least one sample at the sensor/DAQ clipping level
OVER_RANGE = 2  # at least one sample beyond the sensor's rated range
SENSOR_FAULT = 4  # sensor reported faulty (open circuit, dropout: samples are NaN)
QUALITY_BITS = {"saturated": SATURATED, "over_range": OVER_RANGE, "sensor_fault": SENSOR_FAULT}

# SI unit of every quantity that may appear on the wire. Adding a quantity means adding it here.
QUANTITY_UNITS: dict[str, str] = {
    "accel": "m/s^2",
    "vel": "m/s",
    "disp": "m",
    "force": "N",
    "tray_mass": "kg",
    "mass": "kg",
    "flow": "kg/s",
    "freq": "Hz",
    "stiffness": "N/m",
    "angle": "rad",
    "ratio": "1",
    # A sensor output published without its sensitivity (an unmapped device signal); the agent
    # does not use it.
    "voltage": "V",
}

_NAME = re.compile(r"[A-Za-z0-9_.\-]+")  # fullmatch: "$" would let a final newline through
# Bounds on what a payload may claim, so that times computed from it stay int64 nanoseconds
# (a rate of 1e-300 Hz would make a block last longer than the age of the universe).
MIN_SAMPLE_RATE_HZ = 1e-3
MAX_SAMPLE_RATE_HZ = 1e7
MAX_T_NS = 2**63 - 1


class WireError(SiloquakeError, ValueError):
    """A payload or key expression that does not follow the wire contract."""


# --------------------------------------------------------------------------------------------
# Schema, built once from a FileDescriptorProto.
# --------------------------------------------------------------------------------------------
_F = descriptor_pb2.FieldDescriptorProto
_TYPES = {
    "uint32": _F.TYPE_UINT32,
    "uint64": _F.TYPE_UINT64,
    "int64": _F.TYPE_INT64,
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "string": _F.TYPE_STRING,
    "bool": _F.TYPE_BOOL,
    "bytes": _F.TYPE_BYTES,
}

# (name, number, type, repeated) per message; a message-typed field names its message.
_MESSAGES: dict[str, list[tuple[str, int, str, bool]]] = {
    "SampleBlock": [
        ("schema_version", 1, "uint32", False),
        ("bin_id", 2, "string", False),
        ("source", 3, "string", False),
        ("device_id", 4, "string", False),
        ("channel_id", 5, "string", False),
        ("quantity", 6, "string", False),
        ("unit", 7, "string", False),
        ("sample_rate_hz", 8, "double", False),
        ("t0_ns", 9, "int64", False),
        ("seq", 10, "uint64", False),
        ("first_sample_index", 11, "uint64", False),
        ("quality", 12, "uint32", False),
        ("samples_f32", 13, "float", True),
        ("samples_f64", 14, "double", True),
    ],
    "ChannelInfo": [
        ("schema_version", 1, "uint32", False),
        ("bin_id", 2, "string", False),
        ("source", 3, "string", False),
        ("device_id", 4, "string", False),
        ("channel_id", 5, "string", False),
        ("quantity", 6, "string", False),
        ("unit", 7, "string", False),
        ("sample_rate_hz", 8, "double", False),
        ("sensor_model", 9, "string", False),
        ("sensor_serial", 10, "string", False),
        ("location", 11, "string", False),
        ("position_m", 12, "double", True),
        ("direction", 13, "string", False),
        ("sensitivity", 14, "double", False),
        ("sensitivity_unit", 15, "string", False),
        ("range_min", 16, "double", False),
        ("range_max", 17, "double", False),
        ("daq_module", 18, "string", False),
        ("daq_slot", 19, "uint32", False),
        ("daq_channel", 20, "uint32", False),
        ("highpass_corners_hz", 21, "double", True),
        ("noise_rms", 22, "double", False),
        ("beside_load_cell", 23, "string", False),
    ],
    "Event": [
        ("kind", 1, "string", False),
        ("t_start_s", 2, "double", False),
        ("t_end_s", 3, "double", False),
        ("has_end", 4, "bool", False),
        ("detail", 5, "string", False),
    ],
    # The bin the drivers serve (RunInfo.bin): what an agent without its own configuration
    # takes its [bin] from. SI units; field names as the agent's [bin] section.
    "BinDescription": [
        ("label", 1, "string", False),
        ("capacity_kg", 2, "double", False),
        ("stationary_mass_kg", 3, "double", False),
        ("stiffness_n_per_m", 4, "double", False),
        ("damping_ratio", 5, "double", False),
        ("lateral_stiffness_ratio", 6, "double", False),
        ("rated_outflow_kg_s", 7, "double", False),
        ("feed_rate_kg_s", 8, "double", False),
        ("has_tray", 9, "bool", False),
        ("load_cell_rated_kg", 10, "double", False),
        ("bulk_density_kg_m3", 11, "double", False),
        ("outlet_diameter_m", 12, "double", False),
        ("fall_height_m", 13, "double", False),
    ],
    "RunInfo": [
        ("schema_version", 1, "uint32", False),
        ("bin_id", 2, "string", False),
        ("scenario", 3, "string", False),
        ("seed", 4, "uint64", False),
        ("software_version", 5, "string", False),
        ("start_ns", 6, "int64", False),
        ("is_replay", 7, "bool", False),
        ("replay_source", 8, "string", False),
        ("events", 9, "Event", True),
        ("channels", 10, "ChannelInfo", True),
        ("description", 11, "string", False),
        # added after the first recordings: absent (None) in files and from drivers without it
        ("bin", 12, "BinDescription", False),
    ],
    # Agent results that are not sample series (see "Agent records" below).
    "AlertRecord": [
        ("schema_version", 1, "uint32", False),
        ("bin_id", 2, "string", False),
        ("t_ns", 3, "int64", False),
        ("kind", 4, "string", False),
        ("rule", 5, "string", False),
        ("severity", 6, "string", False),
        ("alert_id", 7, "uint64", False),
        ("onset_ns", 8, "int64", False),
        ("value_names", 9, "string", True),
        ("values", 10, "double", True),
        ("channels", 11, "string", True),
        ("message", 12, "string", False),
        # SHA-256 of the previous record of the journal as stored (empty for the first): a
        # removed or altered record breaks the chain at the next one (verify_chain).
        ("prev_sha256", 13, "bytes", False),
    ],
    "QualityRecord": [
        ("schema_version", 1, "uint32", False),
        ("bin_id", 2, "string", False),
        ("t_ns", 3, "int64", False),
        ("key", 4, "string", False),
        ("state", 5, "string", False),
        ("previous", 6, "string", False),
        ("detail", 7, "string", False),
    ],
    "SpectrumRecord": [
        ("schema_version", 1, "uint32", False),
        ("bin_id", 2, "string", False),
        ("channel_id", 3, "string", False),
        ("t_start_ns", 4, "int64", False),
        ("t_end_ns", 5, "int64", False),
        ("freq_edges_hz", 6, "double", True),
        ("marginal", 7, "double", True),
        ("dominant_freq_hz", 8, "double", False),
        ("band_amplitude", 9, "double", False),
        ("n_imfs", 10, "uint32", False),
    ],
    "Ack": [
        ("schema_version", 1, "uint32", False),
        ("alert_id", 2, "uint64", False),  # 0 acknowledges every alert on the list
        ("who", 3, "string", False),
        ("t_ns", 4, "int64", False),
        ("note", 5, "string", False),  # the operator's words, journaled with the transition
        ("action", 6, "string", False),  # "" or "ack": acknowledge; "shelve": see duration_s
        ("duration_s", 7, "double", False),  # shelve: how long (ISA-18.2 shelving), s
    ],
    # A bin's state as its agent sees it, answered by the agent's queryable (fleet view).
    "BinStatus": [
        ("schema_version", 1, "uint32", False),
        ("bin_id", 2, "string", False),
        ("t_ns", 3, "int64", False),  # acquisition time of the newest data processed (0: none)
        ("wall_ns", 4, "int64", False),  # agent's wall clock when the status was made
        ("state", 5, "string", False),  # waiting|idle|filling|discharging[_filling]|unknown
        ("ore_mass_kg", 6, "double", False),  # NaN: not estimated (yet)
        ("ore_mass_sigma_kg", 7, "double", False),
        ("flow_kg_s", 8, "double", False),  # outflow, kg/s (negative while filling)
        ("flow_sigma_kg_s", 9, "double", False),
        ("active_alerts", 10, "AlertRecord", True),  # kind "active" or "latched" (unacked)
        ("channels", 11, "uint32", False),  # input channels the agent processes
        ("channels_bad", 12, "uint32", False),  # of them, in a bad data-quality state
        ("blocks", 13, "uint64", False),  # input blocks processed since the agent started
        ("last_data_wall_ns", 14, "int64", False),  # wall clock of the newest input block
        ("agent_started_ns", 15, "int64", False),  # wall clock of the agent's start
        ("software_version", 16, "string", False),
        ("natural_freq_hz", 17, "double", False),  # identified vertical natural frequency
        ("mass_t_ns", 18, "int64", False),  # acquisition time of ore_mass_kg / flow_kg_s
    ],
}


def _build_file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(
        name="siloquake/v1/siloquake.proto", package=PACKAGE, syntax="proto3"
    )
    for msg_name, fields in _MESSAGES.items():
        msg = fdp.message_type.add(name=msg_name)
        for name, number, type_name, repeated in fields:
            f = msg.field.add(name=name, number=number)
            f.label = _F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL
            if type_name in _TYPES:
                f.type = _TYPES[type_name]
            else:
                f.type = _F.TYPE_MESSAGE
                f.type_name = f".{PACKAGE}.{type_name}"
    return fdp


FILE_DESCRIPTOR = _build_file_descriptor()
_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(FILE_DESCRIPTOR)


def _message_class(name: str):
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"{PACKAGE}.{name}"))


SampleBlockMsg = _message_class("SampleBlock")
ChannelInfoMsg = _message_class("ChannelInfo")
RunInfoMsg = _message_class("RunInfo")
BinDescriptionMsg = _message_class("BinDescription")
AlertRecordMsg = _message_class("AlertRecord")
QualityRecordMsg = _message_class("QualityRecord")
SpectrumRecordMsg = _message_class("SpectrumRecord")
AckMsg = _message_class("Ack")
BinStatusMsg = _message_class("BinStatus")

SAMPLE_BLOCK_TYPE = f"{PACKAGE}.SampleBlock"
CHANNEL_INFO_TYPE = f"{PACKAGE}.ChannelInfo"
RUN_INFO_TYPE = f"{PACKAGE}.RunInfo"
ALERT_RECORD_TYPE = f"{PACKAGE}.AlertRecord"
QUALITY_RECORD_TYPE = f"{PACKAGE}.QualityRecord"
SPECTRUM_RECORD_TYPE = f"{PACKAGE}.SpectrumRecord"
ACK_TYPE = f"{PACKAGE}.Ack"
BIN_STATUS_TYPE = f"{PACKAGE}.BinStatus"

# The Zenoh encoding of each message type: Zenoh's application/protobuf with the type as schema.
# Kept as text (Zenoh takes the string as it is) so that this module needs no zenoh.
ENCODINGS: dict[str, str] = {
    t: f"application/protobuf;{t}"
    for t in (
        SAMPLE_BLOCK_TYPE,
        CHANNEL_INFO_TYPE,
        RUN_INFO_TYPE,
        ALERT_RECORD_TYPE,
        QUALITY_RECORD_TYPE,
        SPECTRUM_RECORD_TYPE,
        ACK_TYPE,
        BIN_STATUS_TYPE,
    )
}


def file_descriptor_set() -> bytes:
    """Serialized ``FileDescriptorSet`` of the schema: what MCAP's protobuf profile embeds."""
    return descriptor_pb2.FileDescriptorSet(file=[FILE_DESCRIPTOR]).SerializeToString()


def software_version() -> str:
    try:
        return _metadata.version("siloquake")
    except _metadata.PackageNotFoundError:  # running from a source tree that is not installed
        return "0+unknown"


# --------------------------------------------------------------------------------------------
# Key expressions.
# --------------------------------------------------------------------------------------------
def check_name(what: str, value: str) -> str:
    """Return ``value`` if it is usable as one key-expression segment, else raise WireError."""
    if value in _GOOD_NAMES:
        return value
    if not value or not isinstance(value, str) or not _NAME.fullmatch(value):
        raise WireError(f"{what} {value!r} must be non-empty and use only letters, digits, _ . -")
    if len(_GOOD_NAMES) < _GOOD_NAMES_MAX:
        _GOOD_NAMES.add(value)
    return value


# Names already checked: every block decoded and every result published checks the same few
# names (three regex matches per decode, four per key); bounded, so a flood of distinct names
# costs the regex again, never memory.
_GOOD_NAMES: set[str] = set()
_GOOD_NAMES_MAX = 4096


def data_key(bin_id: str, source: str, quantity: str, channel_id: str) -> str:
    """``silo/<bin_id>/<source>/<quantity>/<channel>``."""
    names = (bin_id, source, quantity, channel_id)
    try:
        return _KEYS[names]  # every decoded block asks for one of the same few keys
    except (KeyError, TypeError):  # new, or not names at all (refused just below)
        pass
    parts = (
        ("bin_id", bin_id),
        ("source", source),
        ("quantity", quantity),
        ("channel", channel_id),
    )
    key = "/".join([KEY_ROOT, *(check_name(w, v) for w, v in parts)])
    if len(_KEYS) < _GOOD_NAMES_MAX:  # bounded like _GOOD_NAMES
        _KEYS[names] = key
    return key


_KEYS: dict[tuple[str, str, str, str], str] = {}


def meta_key(bin_id: str, source: str, quantity: str, channel_id: str) -> str:
    """Key under which a channel's ``ChannelInfo`` is served: ``silo/<bin>/meta/<src>/<q>/<ch>``."""
    return f"{KEY_ROOT}/{check_name('bin_id', bin_id)}/meta/{source}/{quantity}/{channel_id}"


def run_key(bin_id: str) -> str:
    """Key under which the run's ``RunInfo`` is served."""
    return f"{KEY_ROOT}/{check_name('bin_id', bin_id)}/meta/run"


def meta_selector(bin_id: str = "*") -> str:
    return f"{KEY_ROOT}/{bin_id}/meta/**"


@dataclass(frozen=True)
class KeyParts:
    bin_id: str
    source: str
    quantity: str
    channel_id: str


def parse_data_key(key: str) -> KeyParts:
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != KEY_ROOT or not all(parts):
        raise WireError(f"key {key!r} is not silo/<bin_id>/<source>/<quantity>/<channel>")
    return KeyParts(*parts[1:])


# --------------------------------------------------------------------------------------------
# Sample blocks.
# --------------------------------------------------------------------------------------------
@dataclass
class Block:
    """One block of samples of one channel.

    ``samples`` is a 1-D float32 or float64 array in the SI ``unit`` of ``quantity``; sample ``i``
    was taken at ``t0_ns + round(i * 1e9 / sample_rate_hz)`` on the acquisition clock. ``seq``
    counts blocks per channel from 0 (monotonic: a jump is a lost block); ``first_sample_index``
    counts samples per channel since the stream started.
    """

    bin_id: str
    source: str
    device_id: str
    channel_id: str
    quantity: str
    sample_rate_hz: float
    t0_ns: int
    seq: int
    samples: np.ndarray
    first_sample_index: int = 0
    quality: int = 0
    unit: str = ""
    schema_version: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if not self.unit:
            self.unit = QUANTITY_UNITS.get(self.quantity, "")

    @functools.cached_property
    def key(self) -> str:
        # Cached: every consumer asks for it, and the names never change after decoding.
        return data_key(self.bin_id, self.source, self.quantity, self.channel_id)

    @property
    def n(self) -> int:
        return int(self.samples.shape[0])

    @property
    def duration_ns(self) -> int:
        return round(self.n * 1e9 / self.sample_rate_hz)

    @property
    def end_ns(self) -> int:
        """Time the sample after the last one would be taken: the next block's ``t0_ns``."""
        return self.t0_ns + self.duration_ns

    def flag_names(self) -> list[str]:
        return [name for name, bit in QUALITY_BITS.items() if self.quality & bit]


def _validate_fields(
    bin_id: str, source: str, channel_id: str, quantity: str, unit: str, rate: float
) -> None:
    check_name("bin_id", bin_id)
    check_name("source", source)
    check_name("channel_id", channel_id)
    if quantity not in QUANTITY_UNITS:
        raise WireError(f"unknown quantity {quantity!r}; known: {', '.join(QUANTITY_UNITS)}")
    if unit != QUANTITY_UNITS[quantity]:
        raise WireError(
            f"quantity {quantity!r} must be in {QUANTITY_UNITS[quantity]!r}, not {unit!r}"
        )
    if not (math.isfinite(rate) and MIN_SAMPLE_RATE_HZ <= rate <= MAX_SAMPLE_RATE_HZ):
        raise WireError(
            f"sample_rate_hz must be a finite number in [{MIN_SAMPLE_RATE_HZ:g}, "
            f"{MAX_SAMPLE_RATE_HZ:g}] Hz, got {rate!r}"
        )


def encode_block(block: Block) -> bytes:
    """Serialize a block: float32 samples stay float32 on the wire, anything else is float64."""
    _validate_fields(
        block.bin_id,
        block.source,
        block.channel_id,
        block.quantity,
        block.unit,
        block.sample_rate_hz,
    )
    samples = np.asarray(block.samples)
    if samples.ndim != 1 or samples.size == 0:
        raise WireError(f"samples must be a non-empty 1-D array, got shape {samples.shape}")
    msg = SampleBlockMsg(
        schema_version=block.schema_version,
        bin_id=block.bin_id,
        source=block.source,
        device_id=block.device_id,
        channel_id=block.channel_id,
        quantity=block.quantity,
        unit=block.unit,
        sample_rate_hz=float(block.sample_rate_hz),
        t0_ns=int(block.t0_ns),
        seq=int(block.seq),
        first_sample_index=int(block.first_sample_index),
        quality=int(block.quality),
    )
    return _with_samples(msg.SerializeToString(), samples)


def _with_samples(head: bytes, samples: np.ndarray) -> bytes:
    # Appending the packed field ourselves is valid protobuf (a message is the concatenation of its
    # fields) and avoids a per-sample Python conversion on the publishing hot path.
    if samples.dtype == np.float32:
        tag, raw = 13, samples.astype("<f4", copy=False).tobytes()
    else:
        tag, raw = 14, samples.astype("<f8", copy=False).tobytes()
    return head + _varint((tag << 3) | 2) + _varint(len(raw)) + raw


class StreamEncoder:
    """:func:`encode_block` for the successive blocks of one stream (same names, quantity and
    rate; quality 0, first_sample_index 0): the fields are validated and its key built once,
    and each block costs a serialisation of its clock fields (the agent publishes ~20 result
    series per monitor update). Same bytes as :func:`encode_block` of the same block."""

    def __init__(
        self, bin_id: str, source: str, device_id: str, channel_id: str, quantity: str,
        sample_rate_hz: float,
    ) -> None:  # fmt: skip
        unit = QUANTITY_UNITS.get(quantity, "")
        _validate_fields(bin_id, source, channel_id, quantity, unit, sample_rate_hz)
        self.key = data_key(bin_id, source, quantity, channel_id)
        self._msg = SampleBlockMsg(
            schema_version=SCHEMA_VERSION, bin_id=bin_id, source=source, device_id=device_id,
            channel_id=channel_id, quantity=quantity, unit=unit,
            sample_rate_hz=float(sample_rate_hz),
        )  # fmt: skip

    def encode(self, t0_ns: int, seq: int, samples: np.ndarray) -> bytes:
        """One block of float64 (or float32) ``samples`` starting at ``t0_ns``, number ``seq``."""
        samples = np.asarray(samples)
        if samples.ndim != 1 or samples.size == 0:
            raise WireError(f"samples must be a non-empty 1-D array, got shape {samples.shape}")
        self._msg.t0_ns = int(t0_ns)
        self._msg.seq = int(seq)
        return _with_samples(self._msg.SerializeToString(), samples)


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        bits = value & 0x7F
        value >>= 7
        if value:
            out.append(bits | 0x80)
        else:
            out.append(bits)
            return bytes(out)


def decode_block(payload: bytes | bytearray | memoryview, *, with_samples: bool = True) -> Block:
    """Parse and validate a ``SampleBlock``; raises :class:`WireError` naming what is wrong.

    ``with_samples=False`` skips converting the samples (the recorder and the player need only
    the header): ``samples`` is then an uninitialised array of the right length and dtype, good
    for ``n`` and ``end_ns``, never for values.
    """
    data = bytes(payload)
    if not data:
        raise WireError("empty payload")
    msg = SampleBlockMsg()
    try:
        msg.ParseFromString(data)
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise WireError(f"payload is not a SampleBlock ({len(data)} bytes): {exc}") from None
    if msg.schema_version != SCHEMA_VERSION:
        raise WireError(
            f"SampleBlock schema version {msg.schema_version} is not supported (expected "
            f"{SCHEMA_VERSION})"
        )
    _validate_fields(
        msg.bin_id, msg.source, msg.channel_id, msg.quantity, msg.unit, msg.sample_rate_hz
    )
    n32, n64 = len(msg.samples_f32), len(msg.samples_f64)
    if n32 and n64:
        raise WireError("SampleBlock carries both float32 and float64 samples")
    if not (n32 or n64):
        raise WireError("SampleBlock carries no samples")
    dtype = np.float32 if n32 else np.float64
    if with_samples:
        samples = np.array(msg.samples_f32 if n32 else msg.samples_f64, dtype=dtype)
    else:
        samples = np.empty(n32 or n64, dtype=dtype)
    if msg.t0_ns < 0:
        raise WireError(f"t0_ns must not be negative, got {msg.t0_ns}")
    if msg.t0_ns + round(samples.shape[0] * 1e9 / msg.sample_rate_hz) > MAX_T_NS:
        raise WireError(f"block starting at t0_ns={msg.t0_ns} ends beyond the int64 clock")
    return Block(
        bin_id=msg.bin_id,
        source=msg.source,
        device_id=msg.device_id,
        channel_id=msg.channel_id,
        quantity=msg.quantity,
        unit=msg.unit,
        sample_rate_hz=msg.sample_rate_hz,
        t0_ns=msg.t0_ns,
        seq=msg.seq,
        first_sample_index=msg.first_sample_index,
        quality=msg.quality,
        samples=samples,
        schema_version=msg.schema_version,
    )


def sample_time_ns(t_start_ns: int, index: int, sample_rate_hz: float) -> int:
    """Acquisition time of sample ``index`` of a stream that started at ``t_start_ns``.

    Computed from the index, never accumulated, so block timestamps do not drift.
    """
    return int(t_start_ns) + round(int(index) * 1e9 / sample_rate_hz)


# --------------------------------------------------------------------------------------------
# Channel metadata and run context.
# --------------------------------------------------------------------------------------------
@dataclass
class ChannelInfo:
    """What a channel is: sensor, mounting, calibration, range, DAQ slot, instrument response."""

    bin_id: str
    source: str
    device_id: str
    channel_id: str
    quantity: str
    sample_rate_hz: float
    sensor_model: str = ""
    sensor_serial: str = ""
    location: str = ""
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    direction: str = ""
    sensitivity: float = 0.0
    sensitivity_unit: str = ""
    range_min: float = -math.inf
    range_max: float = math.inf
    daq_module: str = ""
    daq_slot: int = 0
    daq_channel: int = 0
    highpass_corners_hz: tuple[float, ...] = ()
    noise_rms: float = 0.0
    beside_load_cell: str = ""
    unit: str = ""

    def __post_init__(self) -> None:
        if not self.unit:
            self.unit = QUANTITY_UNITS.get(self.quantity, "")
        self.position_m = tuple(float(v) for v in self.position_m)
        self.highpass_corners_hz = tuple(float(v) for v in self.highpass_corners_hz)

    @property
    def key(self) -> str:
        return data_key(self.bin_id, self.source, self.quantity, self.channel_id)

    @property
    def meta_key(self) -> str:
        return meta_key(self.bin_id, self.source, self.quantity, self.channel_id)

    def to_msg(self):  # -> ChannelInfoMsg
        _validate_fields(
            self.bin_id,
            self.source,
            self.channel_id,
            self.quantity,
            self.unit,
            self.sample_rate_hz,
        )
        values = {k: getattr(self, k) for k in _field_names("ChannelInfo") if k != "schema_version"}
        return ChannelInfoMsg(schema_version=SCHEMA_VERSION, **values)

    @classmethod
    def from_msg(cls, msg) -> ChannelInfo:
        if msg.schema_version != SCHEMA_VERSION:
            raise WireError(f"ChannelInfo schema version {msg.schema_version} is not supported")
        values = {k: getattr(msg, k) for k in _field_names("ChannelInfo") if k != "schema_version"}
        values["position_m"] = tuple(values["position_m"]) or (0.0, 0.0, 0.0)
        values["highpass_corners_hz"] = tuple(values["highpass_corners_hz"])
        info = cls(**values)
        _validate_fields(
            info.bin_id,
            info.source,
            info.channel_id,
            info.quantity,
            info.unit,
            info.sample_rate_hz,
        )
        return info


def _field_names(message: str) -> list[str]:
    return [f[0] for f in _MESSAGES[message]]


def encode_channel_info(info: ChannelInfo) -> bytes:
    return info.to_msg().SerializeToString()


def decode_channel_info(payload: bytes | bytearray | memoryview) -> ChannelInfo:
    msg = ChannelInfoMsg()
    try:
        msg.ParseFromString(bytes(payload))
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise WireError(f"payload is not a ChannelInfo: {exc}") from None
    return ChannelInfo.from_msg(msg)


@dataclass
class Event:
    """Something that happens in a run at a known time (scenario truth or operator action)."""

    kind: str
    t_start_s: float
    t_end_s: float | None = None
    detail: str = ""


@dataclass
class BinDescription:
    """The bin as its drivers know it (fields and units as the agent's ``[bin]`` section,
    ``agent.monitor.config.BinConfig``): capacity, stationary mass, vertical support stiffness,
    damping ratio, lateral / vertical stiffness, rated outflow with the gate open, conveyor feed
    (0: none), tray beams or not, rating of each load cell, ore bulk density, outlet diameter,
    outlet-to-receiver fall height. Not validated here: the agent checks it as a config."""

    capacity_kg: float
    stationary_mass_kg: float
    stiffness_n_per_m: float
    damping_ratio: float = 0.02
    lateral_stiffness_ratio: float = 0.1
    rated_outflow_kg_s: float = 0.0
    feed_rate_kg_s: float = 0.0
    has_tray: bool = False
    load_cell_rated_kg: float = 0.0
    bulk_density_kg_m3: float = 0.0
    outlet_diameter_m: float = 0.0
    fall_height_m: float = 0.0
    label: str = ""


@dataclass
class RunInfo:
    """Context of one run: where the data come from and what was injected into it; ``bin``
    the bin the drivers serve (None: they do not say, as in recordings made before it)."""

    bin_id: str
    scenario: str = ""
    seed: int = 0
    software_version: str = field(default_factory=software_version)
    start_ns: int = 0
    is_replay: bool = False
    replay_source: str = ""
    description: str = ""
    events: list[Event] = field(default_factory=list)
    channels: list[ChannelInfo] = field(default_factory=list)
    bin: BinDescription | None = None


def encode_run_info(run: RunInfo) -> bytes:
    check_name("bin_id", run.bin_id)
    msg = RunInfoMsg(
        schema_version=SCHEMA_VERSION,
        bin_id=run.bin_id,
        scenario=run.scenario,
        seed=int(run.seed),
        software_version=run.software_version,
        start_ns=int(run.start_ns),
        is_replay=run.is_replay,
        replay_source=run.replay_source,
        description=run.description,
    )
    for ev in run.events:
        msg.events.add(
            kind=ev.kind,
            t_start_s=ev.t_start_s,
            t_end_s=ev.t_end_s if ev.t_end_s is not None else 0.0,
            has_end=ev.t_end_s is not None,
            detail=ev.detail,
        )
    msg.channels.extend(ch.to_msg() for ch in run.channels)
    if run.bin is not None:
        msg.bin.CopyFrom(BinDescriptionMsg(**vars(run.bin)))
    return msg.SerializeToString()


def decode_run_info(payload: bytes | bytearray | memoryview) -> RunInfo:
    msg = RunInfoMsg()
    try:
        msg.ParseFromString(bytes(payload))
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise WireError(f"payload is not a RunInfo: {exc}") from None
    if msg.schema_version != SCHEMA_VERSION:
        raise WireError(f"RunInfo schema version {msg.schema_version} is not supported")
    return RunInfo(
        bin_id=msg.bin_id,
        scenario=msg.scenario,
        seed=msg.seed,
        software_version=msg.software_version,
        start_ns=msg.start_ns,
        is_replay=msg.is_replay,
        replay_source=msg.replay_source,
        description=msg.description,
        events=[
            Event(e.kind, e.t_start_s, e.t_end_s if e.has_end else None, e.detail)
            for e in msg.events
        ],
        channels=[ChannelInfo.from_msg(c) for c in msg.channels],
        bin=(
            BinDescription(**{f[0]: getattr(msg.bin, f[0]) for f in _MESSAGES["BinDescription"]})
            if msg.HasField("bin")
            else None
        ),
    )


# --------------------------------------------------------------------------------------------
# Agent records: keys under silo/<bin>/agent/..., and the messages that are not sample series.
# --------------------------------------------------------------------------------------------
def agent_series_key(bin_id: str, quantity: str, name: str) -> str:
    """Key of a regularly sampled agent result, e.g. ``silo/tlo1/agent/mass/ore_mass``."""
    return data_key(bin_id, "agent", quantity, name)


def alert_key(bin_id: str) -> str:
    """Alert transitions are put here (``AlertRecord``)."""
    return f"{KEY_ROOT}/{check_name('bin_id', bin_id)}/agent/alert/event"


def alert_history_key(bin_id: str) -> str:
    """Queryable: the alert journal, one ``AlertRecord`` reply per transition, oldest first."""
    return f"{KEY_ROOT}/{check_name('bin_id', bin_id)}/agent/alert/history"


def ack_key(bin_id: str) -> str:
    """Operators acknowledge alerts by a put (or a query with payload) of an ``Ack`` here."""
    return f"{KEY_ROOT}/{check_name('bin_id', bin_id)}/agent/alert/ack"


def user_ack_key(bin_id: str, user: str) -> str:
    """An operator's own ack key: the access control lets only that user write it, so the agent
    journals the user from the key, not the ``who`` of the payload (docs/security.md)."""
    return f"{ack_key(bin_id)}/{check_name('user', user)}"


def health_key(bin_id: str, channel_key: str) -> str:
    """Data-quality state of one input channel (``QualityRecord``)."""
    parts = parse_data_key(channel_key)
    name = f"{parts.source}.{parts.quantity}.{parts.channel_id}"
    return f"{KEY_ROOT}/{check_name('bin_id', bin_id)}/agent/health/{name}"


def status_key(bin_id: str = "*") -> str:
    """Queryable: the bin's ``BinStatus`` from its agent; ``status_key("*")`` asks every bin."""
    bid = bin_id if bin_id == "*" else check_name("bin_id", bin_id)
    return f"{KEY_ROOT}/{bid}/agent/status"


def spectrum_key(bin_id: str, channel_id: str) -> str:
    """Window summary of the sliding Hilbert-Huang spectrum of one channel (``SpectrumRecord``)."""
    channel = check_name("channel", channel_id)
    return f"{KEY_ROOT}/{check_name('bin_id', bin_id)}/agent/spectrum/{channel}"


_RECORD_KEYS = {
    ("alert", "event"): ALERT_RECORD_TYPE,
    ("alert", "ack"): ACK_TYPE,
    ("health", None): QUALITY_RECORD_TYPE,
    ("spectrum", None): SPECTRUM_RECORD_TYPE,
}


def record_type_for_key(key: str) -> str | None:
    """The agent record message type published on ``key``, or None if it carries no record."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != KEY_ROOT or parts[2] != "agent":
        return None
    return _RECORD_KEYS.get((parts[3], parts[4])) or _RECORD_KEYS.get((parts[3], None))


def _parse(cls, payload: bytes | bytearray | memoryview, what: str):
    msg = cls()
    try:
        msg.ParseFromString(bytes(payload))
    except (DecodeError, RuntimeError, ValueError) as exc:
        raise WireError(f"payload is not a {what}: {exc}") from None
    if msg.schema_version != SCHEMA_VERSION:
        raise WireError(f"{what} schema version {msg.schema_version} is not supported")
    return msg


def encode_record(msg) -> bytes:
    """Serialize an agent record message (``AlertRecordMsg(...)`` etc.), stamping the version."""
    msg.schema_version = SCHEMA_VERSION
    return msg.SerializeToString()


def decode_alert(payload: bytes | bytearray | memoryview):
    msg = _parse(AlertRecordMsg, payload, "AlertRecord")
    if len(msg.value_names) != len(msg.values):
        raise WireError("AlertRecord value_names and values differ in length")
    return msg


def decode_quality(payload: bytes | bytearray | memoryview):
    return _parse(QualityRecordMsg, payload, "QualityRecord")


def decode_spectrum(payload: bytes | bytearray | memoryview):
    msg = _parse(SpectrumRecordMsg, payload, "SpectrumRecord")
    if len(msg.freq_edges_hz) != len(msg.marginal) + 1:
        raise WireError("SpectrumRecord needs one more frequency edge than spectrum values")
    return msg


ACK_ACTIONS = ("", "ack", "shelve")
MAX_SHELVE_S = 7 * 86400.0  # a shelf longer than a week is a mistake (ISA-18.2: time-limited)


def decode_ack(payload: bytes | bytearray | memoryview):
    msg = _parse(AckMsg, payload, "Ack")
    if msg.action not in ACK_ACTIONS:
        raise WireError(f"Ack action {msg.action!r} is not one of {ACK_ACTIONS[1:]}")
    if msg.action == "shelve" and not (0 < msg.duration_s <= MAX_SHELVE_S):
        raise WireError(f"shelve duration_s must be in (0, {MAX_SHELVE_S:g}], got {msg.duration_s}")
    if len(msg.who) > 200 or len(msg.note) > 2000:
        raise WireError("Ack who or note too long (200 / 2000 characters at most)")
    return msg


def decode_bin_status(payload: bytes | bytearray | memoryview):
    msg = _parse(BinStatusMsg, payload, "BinStatus")
    check_name("bin_id", msg.bin_id)
    for a in msg.active_alerts:
        if len(a.value_names) != len(a.values):
            raise WireError("BinStatus alert value_names and values differ in length")
    return msg


RECORD_DECODERS = {
    ALERT_RECORD_TYPE: decode_alert,
    QUALITY_RECORD_TYPE: decode_quality,
    SPECTRUM_RECORD_TYPE: decode_spectrum,
    ACK_TYPE: decode_ack,
    BIN_STATUS_TYPE: decode_bin_status,
}


def proto_text() -> str:
    """The schema as ``.proto`` source, for code generation in other languages.

    ``docs/siloquake.proto`` is this text; a test keeps the two equal.
    """
    names = {v: k for k, v in _TYPES.items()}
    lines = ['syntax = "proto3";', "", f"package {PACKAGE};", ""]
    for msg in FILE_DESCRIPTOR.message_type:
        lines.append(f"message {msg.name} {{")
        for f in msg.field:
            label = "repeated " if f.label == _F.LABEL_REPEATED else ""
            type_name = (
                f.type_name.rsplit(".", 1)[-1] if f.type == _F.TYPE_MESSAGE else names[f.type]
            )
            lines.append(f"  {label}{type_name} {f.name} = {f.number};")
        lines += ["}", ""]
    return "\n".join(lines)


JOURNAL_END = "siloquake.journal_end"  # metadata record closing a journal: records, head hash


def chain_hash(payload: bytes) -> bytes:
    """What the next journal record's ``prev_sha256`` holds: SHA-256 of this record's bytes."""
    return hashlib.sha256(payload).digest()


def verify_chain(payloads: list[bytes]) -> tuple[int, list[str]]:
    """Check a journal's hash chain (``AlertRecord`` payloads in journal order).

    Returns (records checked, problems); each problem names the first record after a removed,
    inserted or altered one. A journal whose records carry no hash at all was written before
    the chain existed: one problem says it cannot be verified.
    """
    problems: list[str] = []
    prev: bytes | None = None
    legacy = 0  # records so far without any hash
    for i, p in enumerate(payloads):
        try:
            rec = decode_alert(p)
        except WireError as exc:
            problems.append(f"record {i}: not an AlertRecord ({exc})")
            prev = p
            continue
        expected = b"" if prev is None else chain_hash(prev)
        if not rec.prev_sha256 and legacy == i:
            legacy += 1
        elif rec.prev_sha256 != expected:
            problems.append(
                f"record {i} (alert {rec.alert_id} {rec.kind} {rec.rule}, t_ns {rec.t_ns}) does "
                "not follow the record before it: a record was removed, inserted or altered"
            )
        prev = p
    if legacy > 1 and legacy == len(payloads):
        problems.append("no hash chain (written by an older agent): cannot be verified")
    return len(payloads), problems
