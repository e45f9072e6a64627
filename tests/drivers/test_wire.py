"""Wire contract: round trips, validation, independent decoding and fuzzing of the decoder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import wire

ROOT = Path(__file__).resolve().parents[2]


def make_block(dtype=np.float32, n=205, **kw) -> wire.Block:
    rng = np.random.default_rng(1)
    args = dict(
        bin_id="tlo1",
        source="ni",
        device_id="NI-9234-M1",
        channel_id="SN44328",
        quantity="accel",
        sample_rate_hz=2048.0,
        t0_ns=1_700_000_000_123_456_789,
        seq=42,
        samples=rng.normal(size=n).astype(dtype),
        first_sample_index=42 * n,
        quality=wire.SATURATED,
    )
    args.update(kw)
    return wire.Block(**args)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_block_round_trip_keeps_every_field_and_dtype(dtype):
    block = make_block(dtype)
    back = wire.decode_block(wire.encode_block(block))
    assert back.samples.dtype == dtype
    np.testing.assert_array_equal(back.samples, block.samples)
    for name in (
        "bin_id",
        "source",
        "device_id",
        "channel_id",
        "quantity",
        "unit",
        "sample_rate_hz",
        "t0_ns",
        "seq",
        "first_sample_index",
        "quality",
    ):
        assert getattr(back, name) == getattr(block, name), name
    assert back.unit == "m/s^2"
    assert back.flag_names() == ["saturated"]
    assert back.key == "silo/tlo1/ni/accel/SN44328"


def test_hand_packed_samples_equal_protobuf_serialization():
    # encode_block appends the packed sample field by hand; a plain protobuf encoder must agree.
    block = make_block(np.float64, n=7)
    msg = wire.SampleBlockMsg()
    msg.ParseFromString(wire.encode_block(block))
    assert msg.SerializeToString() == wire.encode_block(block)


def test_decodes_with_nothing_but_the_embedded_descriptor_set():
    # What an MCAP reader in another program does: build classes from the FileDescriptorSet.
    fds = descriptor_pb2.FileDescriptorSet.FromString(wire.file_descriptor_set())
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(wire.SAMPLE_BLOCK_TYPE))
    block = make_block()
    msg = cls.FromString(wire.encode_block(block))
    assert msg.channel_id == "SN44328" and msg.seq == 42
    np.testing.assert_array_equal(np.array(msg.samples_f32, dtype=np.float32), block.samples)


def test_proto_file_in_docs_matches_schema():
    assert (ROOT / "docs" / "siloquake.proto").read_text() == wire.proto_text()


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(schema_version=2), "schema version 2"),
        (dict(quantity="speed"), "unknown quantity"),
        (dict(unit="g"), "must be in 'm/s\\^2', not 'g'"),
        (dict(sample_rate_hz=0.0), "sample_rate_hz"),
        (dict(sample_rate_hz=float("nan")), "sample_rate_hz"),
        (dict(channel_id=""), "channel_id"),
        (dict(bin_id="a/b"), "bin_id"),
        (dict(t0_ns=-5), "t0_ns"),
    ],
)
def test_decoder_rejects_invalid_blocks_with_clear_message(change, message):
    msg = wire.SampleBlockMsg()
    msg.ParseFromString(wire.encode_block(make_block()))
    for k, v in change.items():
        setattr(msg, k, v)
    with pytest.raises(wire.WireError, match=message):
        wire.decode_block(msg.SerializeToString())


def test_decoder_rejects_empty_and_sample_less_payloads():
    with pytest.raises(wire.WireError, match="empty"):
        wire.decode_block(b"")
    msg = wire.SampleBlockMsg()
    msg.ParseFromString(wire.encode_block(make_block()))
    msg.ClearField("samples_f32")
    with pytest.raises(wire.WireError, match="no samples"):
        wire.decode_block(msg.SerializeToString())
    msg.samples_f32.append(1.0)
    msg.samples_f64.append(1.0)
    with pytest.raises(wire.WireError, match="both"):
        wire.decode_block(msg.SerializeToString())


def test_stream_encoder_gives_the_bytes_of_encode_block_block_after_block():
    # the agent's result series: one encoder per series, t0 and seq changing (0 included:
    # a proto3 default field is left out, by both)
    enc = wire.StreamEncoder("tlo1", "agent", "siloquake-agent", "total_mass", "mass", 50.0)
    rng = np.random.default_rng(2)
    for seq, t0_ns in ((0, 0), (1, 20_000_000), (7, 1_700_000_000_123_456_789)):
        for dtype in (np.float64, np.float32):
            x = rng.normal(size=seq + 1).astype(dtype)
            block = wire.Block(bin_id="tlo1", source="agent", device_id="siloquake-agent",
                               channel_id="total_mass", quantity="mass", sample_rate_hz=50.0,
                               t0_ns=t0_ns, seq=seq, samples=x)  # fmt: skip
            assert enc.encode(t0_ns, seq, x) == wire.encode_block(block)
            assert enc.key == block.key
    with pytest.raises(wire.WireError):
        enc.encode(0, 0, np.zeros(0))
    with pytest.raises(wire.WireError):
        wire.StreamEncoder("tlo1", "agent", "x", "bad/name", "mass", 50.0)
    with pytest.raises(wire.WireError):
        wire.StreamEncoder("tlo1", "agent", "x", "total_mass", "mass", float("nan"))


def test_encoder_refuses_what_the_decoder_would_refuse():
    with pytest.raises(wire.WireError):
        wire.encode_block(make_block(samples=np.zeros((2, 3))))
    with pytest.raises(wire.WireError):
        wire.encode_block(make_block(samples=np.zeros(0)))
    with pytest.raises(wire.WireError):
        wire.encode_block(make_block(quantity="accel", unit="N"))


def test_key_expressions_select_naturally():
    key = wire.data_key("tlo1", "ni", "accel", "SN44328")
    assert key == "silo/tlo1/ni/accel/SN44328"
    assert wire.parse_data_key(key) == wire.KeyParts("tlo1", "ni", "accel", "SN44328")
    ke = zenoh.KeyExpr(key)
    assert zenoh.KeyExpr("silo/tlo1/**").intersects(ke)
    assert zenoh.KeyExpr("silo/*/ni/accel/*").intersects(ke)
    assert not zenoh.KeyExpr("silo/*/hbm/**").intersects(ke)
    meta = zenoh.KeyExpr(wire.meta_key("tlo1", "ni", "accel", "SN44328"))
    assert zenoh.KeyExpr(wire.meta_selector("tlo1")).intersects(meta)
    assert not zenoh.KeyExpr("silo/*/ni/accel/*").intersects(meta)
    for bad in ("silo/tlo1/ni/accel", "x/tlo1/ni/accel/a", "silo//ni/accel/a"):
        with pytest.raises(wire.WireError):
            wire.parse_data_key(bad)


def test_channel_info_and_run_info_round_trip():
    info = wire.ChannelInfo(
        bin_id="tlo1",
        source="ni",
        device_id="NI-9234-M2",
        channel_id="SN44328",
        quantity="accel",
        sample_rate_hz=2048.0,
        sensor_model="PCB 393B04",
        sensor_serial="44328",
        location="hopper",
        position_m=(0.5, -0.2, 1.8),
        direction="z",
        sensitivity=0.102,
        sensitivity_unit="V/(m/s^2)",
        range_min=-49.0,
        range_max=49.0,
        daq_module="NI-9234-M2",
        daq_slot=2,
        daq_channel=1,
        highpass_corners_hz=(0.5, 0.02),
        noise_rms=3e-5,
        beside_load_cell="LC2",
    )
    assert wire.decode_channel_info(wire.encode_channel_info(info)) == info
    run = wire.RunInfo(
        bin_id="tlo1",
        scenario="model-400-quake",
        seed=7,
        start_ns=123,
        events=[wire.Event("quake", 12.0, 18.5, "lateral lock-in"), wire.Event("gate_open", 1.0)],
        channels=[info],
    )
    back = wire.decode_run_info(wire.encode_run_info(run))
    assert back == run
    assert back.events[1].t_end_s is None


# ----------------------------------------------------------------------------- fuzzing
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _check_decoded(block: wire.Block) -> None:
    # Whatever the decoder accepts must satisfy the contract.
    assert block.schema_version == wire.SCHEMA_VERSION
    assert block.unit == wire.QUANTITY_UNITS[block.quantity]
    assert block.sample_rate_hz > 0 and np.isfinite(block.sample_rate_hz)
    assert block.samples.ndim == 1 and block.samples.size > 0
    assert block.t0_ns >= 0
    wire.parse_data_key(block.key)


@FUZZ
@given(st.binary(max_size=2048))
def test_fuzz_random_bytes_never_crash_the_decoder(data):
    try:
        block = wire.decode_block(data)
    except wire.WireError:
        return
    _check_decoded(block)


VALID = wire.encode_block(make_block(n=32))


@FUZZ
@given(
    st.lists(st.tuples(st.integers(0, len(VALID) - 1), st.integers(0, 255)), max_size=8),
    st.integers(0, len(VALID)),
    st.binary(max_size=16),
)
def test_fuzz_mutated_valid_blocks_never_crash_the_decoder(flips, cut, tail):
    data = bytearray(VALID)
    for pos, value in flips:
        data[pos] = value
    data = bytes(data[:cut]) + tail
    try:
        block = wire.decode_block(data)
    except wire.WireError:
        return
    _check_decoded(block)


@FUZZ
@given(st.binary(max_size=512))
def test_fuzz_metadata_decoders_never_crash(data):
    for decode in (wire.decode_channel_info, wire.decode_run_info):
        try:
            decode(data)
        except wire.WireError:
            pass


@pytest.mark.parametrize("bad", ["LC1\n", "LC1\r\n", "\nLC1", "LC 1", "LC1/x", "", "LC1*"])
def test_a_name_with_a_line_break_or_separator_is_refused(bad):
    with pytest.raises(wire.WireError, match="must be non-empty"):
        wire.check_name("channel", bad)
