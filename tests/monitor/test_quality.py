"""Per-channel data-quality states: each reported once per change, on the acquisition clock."""

from __future__ import annotations

import numpy as np
import pytest

from agent.monitor.quality import QualityMonitor
from drivers import wire
from drivers.continuity import ContinuityTracker

RATE = 100.0
N = 10


def blocks(channel, n_blocks, make=None, start_seq=0, quality=0):
    rng = np.random.default_rng(hash(channel) % 2**32)
    for seq in range(start_seq, start_seq + n_blocks):
        x = make(seq) if make else rng.normal(size=N)
        yield wire.Block(
            "b",
            "ni",
            "d",
            channel,
            "accel",
            RATE,
            seq * round(N * 1e9 / RATE),
            seq,
            np.asarray(x, np.float32),
            quality=quality,
        )


def feed(mon, tracker, stream):
    changes = []
    for b in stream:
        changes += mon.observe(b, b.t0_ns / 1e9, tracker.observe(b))
        changes += mon.tick()
    return changes


def test_nan_flat_and_saturation_each_reported_once():
    mon, tr = QualityMonitor(), ContinuityTracker()

    def make(seq):
        if 10 <= seq < 30:
            return np.full(N, np.nan)
        if 40 <= seq < 70:
            return np.full(N, 0.25)
        return np.random.default_rng(seq).normal(size=N)

    changes = feed(mon, tr, blocks("c", 100, make))
    states = [c.state for c in changes]
    assert states == ["fault", "ok", "flat", "ok"]
    flat = changes[2]
    assert flat.t_s >= 4.0 + 1.0 - 1e-9  # flat only after flat_after_s of no variation
    sat = feed(mon, tr, blocks("c", 5, start_seq=100, quality=wire.SATURATED))
    assert [c.state for c in sat] == ["saturated"]


def test_lost_blocks_and_restarts_are_sticky_then_clear():
    mon, tr = QualityMonitor(sticky_s=1.0), ContinuityTracker()
    stream = [b for b in blocks("c", 50) if b.seq not in (20, 21)]
    changes = feed(mon, tr, stream)
    assert [c.state for c in changes] == ["gap", "ok"]
    assert "2 block(s) lost" in changes[0].detail
    assert changes[1].t_s - changes[0].t_s >= 1.0
    restart = feed(mon, tr, blocks("c", 30))
    assert [c.state for c in restart][:1] == ["restarted"]


def test_a_channel_that_stops_is_silent_while_others_go_on_and_recovers():
    mon, tr = QualityMonitor(silent_after_s=2.0), ContinuityTracker()
    a = list(blocks("a", 100))
    b = [blk for blk in blocks("b", 100) if not 30 <= blk.seq < 70]
    merged = sorted(a + b, key=lambda blk: (blk.t0_ns, blk.channel_id))
    changes = [c for c in feed(mon, tr, merged) if c.key.endswith("/b")]
    assert [c.state for c in changes] == ["silent", "gap", "ok"]
    assert changes[0].t_s >= 3.0 + 2.0 - 1e-9
    assert mon.bad_channels() == []


def test_malformed_payload_reported_once_per_key():
    mon = QualityMonitor()
    first = mon.observe_malformed(1.0, "silo/b/ni/accel/x", "bad bytes")
    again = mon.observe_malformed(1.1, "silo/b/ni/accel/x", "bad bytes")
    assert [c.state for c in first] == ["malformed"] and again == []
    assert mon.bad_channels() == ["silo/b/ni/accel/x"]


def test_joining_mid_run_flags_nothing_while_the_channels_catch_up():
    """An agent started 40 s into a run knows every channel from the metadata before any data;
    the drivers' caches then deliver them in acquisition order. No channel is a clock fault (the
    run's "now" is that of the channels that delivered, not 0 s); one announced channel that
    never delivers is silent from the first block on, and says so."""
    mon, tr = QualityMonitor(silent_after_s=2.0), ContinuityTracker()
    names = [f"c{i}" for i in range(7)]
    for name in names:
        mon.configure(wire.ChannelInfo(bin_id="b", source="ni", device_id="d", channel_id=name,
                                       quantity="accel", sample_rate_hz=RATE))  # fmt: skip
    first = {name: 400 if name < "c2" else 401 for name in names}  # in blocks of 0.1 s
    merged = sorted(
        (b for name in names[:-1] for b in blocks(name, 520 - first[name], start_seq=first[name])),
        key=lambda b: (b.t0_ns, b.channel_id),
    )
    changes = feed(mon, tr, merged)
    assert [(c.key[-2:], c.state, c.detail) for c in changes] == [
        ("c6", "silent", "no data since the start")
    ]
    assert changes[0].t_s == pytest.approx(42.1, abs=0.15)
