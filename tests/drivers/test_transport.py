"""Transport defaults (loopback only, no multicast), metadata for late joiners, continuity."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from drivers import wire
from drivers.continuity import ContinuityTracker
from drivers.publisher import BlockPublisher, fetch_metadata, paced, parse_speed
from drivers.transport import (
    DEFAULT_ENDPOINT,
    PayloadSubscription,
    TransportError,
    ZenohOptions,
    loopback_pair,
    open_session,
)


def test_default_config_is_loopback_without_multicast():
    cfg = ZenohOptions(listen=[DEFAULT_ENDPOINT]).config()
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == [DEFAULT_ENDPOINT]
    assert json.loads(cfg.get_json("mode")) == "peer"


@pytest.mark.parametrize("endpoint", ["tcp/0.0.0.0:7447", "tcp/192.168.1.5:7447", "tcp/[::]:7447"])
def test_listening_beyond_loopback_needs_an_explicit_option(endpoint):
    with pytest.raises(TransportError, match="--allow-network"):
        ZenohOptions(listen=[endpoint]).config()
    ZenohOptions(listen=[endpoint], allow_network=True).check()


def test_malformed_endpoint_is_refused_clearly():
    with pytest.raises(TransportError, match="PROTO/HOST:PORT"):
        ZenohOptions(connect=["127.0.0.1"]).check()
    with pytest.raises(TransportError, match="client mode"):
        ZenohOptions(mode="client").check()


def _block(seq, t0_ns, n=10, rate=100.0):
    return wire.Block("b", "ni", "d", "c", "accel", rate, t0_ns, seq, np.zeros(n, np.float32))


def test_continuity_tracker_names_what_was_lost():
    tr = ContinuityTracker()
    period_ns = round(10 * 1e9 / 100.0)
    for seq in (0, 1, 2, 5, 6, 4, 6):
        assert tr.observe(_block(seq, seq * period_ns)) is None or seq in (5, 4, 6)
    ch = tr.channels["silo/b/ni/accel/c"]
    # 3 and 4 went missing, then 4 arrived late: only 3 is lost.
    assert ch.missing_blocks == 1 and ch.gaps[0].seq_before == 2 and ch.gaps[0].seq_after == 5
    assert ch.out_of_order == 1 and ch.duplicates == 1
    assert ch.blocks == 6
    assert "1 block(s) dropped, 1 out of order, 1 duplicated" in tr.summary_lines()[0]


def test_continuity_tracker_flags_timing_breaks_and_says_when_clean():
    tr = ContinuityTracker()
    period_ns = round(10 * 1e9 / 100.0)
    for seq in range(3):
        tr.observe(_block(seq, seq * period_ns))
    assert tr.summary_lines()[0].startswith("all 1 channels contiguous")
    note = tr.observe(_block(3, 3 * period_ns + 50_000_000))
    assert note and "timing break" in note


def test_speed_parsing_and_pacing():
    assert parse_speed("max") is None and parse_speed("2.5") == 2.5
    for bad in ("0", "-1", "fast"):
        with pytest.raises(ValueError):
            parse_speed(bad)
    t = time.monotonic()
    out = list(paced([(0.0, "a"), (0.1, "b"), (0.2, "c")], speed=2.0))
    elapsed = time.monotonic() - t
    assert out == ["a", "b", "c"]
    assert 0.09 <= elapsed < 0.5


def test_late_joiner_gets_channel_metadata_and_run_context():
    info = wire.ChannelInfo(
        "tlo9",
        "hbm",
        "MX840A-1",
        "LC1",
        "force",
        2400.0,
        sensor_model="HBM RSCC3/5T",
        range_min=0.0,
        range_max=49033.0,
    )
    run = wire.RunInfo("tlo9", scenario="model-400", seed=3, channels=[info])
    listen, connect = loopback_pair()
    with open_session(listen) as a, BlockPublisher(a, run):
        with open_session(connect) as b:
            runs, channels, problems = [], [], []
            for _ in range(50):  # the connect completes asynchronously
                runs, channels, problems = fetch_metadata(b, "tlo9", timeout_s=1.0)
                if runs:
                    break
                time.sleep(0.1)
    assert problems == []
    assert [r.scenario for r in runs] == ["model-400"] and runs[0].channels == [info]
    assert channels == [info]


def test_subscription_delivers_every_payload_in_order():
    listen, connect = loopback_pair()
    n = 2000
    with open_session(listen) as a, BlockPublisher(a, wire.RunInfo("tlo8")) as pub:
        with open_session(connect) as b, PayloadSubscription(b, "silo/tlo8/**") as sub:
            block = _block(0, 0)
            block.bin_id = "tlo8"
            deadline = time.monotonic() + 10
            # Wait until the subscriber is matched, so nothing is published to no one.
            probe = a.declare_publisher(block.key)
            while not probe.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.02)
            probe.undeclare()
            for seq in range(n):
                block.seq = seq
                pub.put(block)
            got = []
            while len(got) < n and time.monotonic() < deadline:
                rec = sub.poll(0.2)
                if rec is not None:
                    got.append(wire.decode_block(rec.payload).seq)
    assert got == list(range(n))


def test_secure_example_configs_are_valid_zenoh_configs():
    from pathlib import Path

    import zenoh

    folder = Path(__file__).resolve().parents[2] / "docs" / "zenoh-secure"
    files = sorted(folder.glob("*.json5"))
    assert {f.stem for f in files} >= {"router", "driver", "agent", "operator", "viewer"}
    for f in files:
        cfg = zenoh.Config.from_file(str(f))  # zenoh rejects unknown keys, so typos fail here
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False, f.name
        assert json.loads(cfg.get_json("transport/link/tls/enable_mtls")) is True, f.name
    text = (folder.parent / "security.md").read_text()
    assert all(f"zenoh-secure/{f.name}" in text for f in files), "security.md names every file"


def test_each_message_type_goes_out_under_its_own_encoding():
    """Blocks, a replay's agent records and the metadata carry their ``wire.ENCODINGS`` entry,
    so a reader knows which schema decodes a payload without looking at the key."""
    info = wire.ChannelInfo("tlo6", "ni", "NI-9234-M1", "SN1", "accel", 2400.0)
    run = wire.RunInfo("tlo6", channels=[info])
    block = _block(0, 0)
    block.bin_id = "tlo6"
    alert_key = wire.alert_key("tlo6")
    listen, connect = loopback_pair()
    got: dict[str, str] = {}
    with open_session(listen) as a, BlockPublisher(a, run) as pub, open_session(connect) as b:
        sub = b.declare_subscriber(
            "silo/tlo6/**", lambda s: got.update({str(s.key_expr): str(s.encoding)})
        )
        probe = a.declare_publisher(block.key)
        deadline = time.monotonic() + 10
        while not probe.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        pub.put(block)
        pub.put_payload(alert_key, b"")  # as the replayer republishes a recorded record
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        meta = {str(r.ok.key_expr): str(r.ok.encoding) for r in b.get(wire.meta_selector("tlo6"))}
        sub.undeclare()
    assert got == {
        block.key: "application/protobuf;siloquake.v1.SampleBlock",
        alert_key: "application/protobuf;siloquake.v1.AlertRecord",
    }
    assert meta == {
        wire.run_key("tlo6"): wire.ENCODINGS[wire.RUN_INFO_TYPE],
        info.meta_key: wire.ENCODINGS[wire.CHANNEL_INFO_TYPE],
    }
