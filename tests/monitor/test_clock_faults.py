"""Clock problems: timestamps that jump backwards or forwards, duplicated and out-of-order blocks.

Each is detected and reported (data-quality state ``clock`` with a detail naming it) and never
mixed into a window: spies on the level trackers, the HHT streams and the support monitor check
that every input they were given continues the previous one on the acquisition clock (or starts
afresh). Once in the pipeline and once through the AgentRuntime over a real loopback Zenoh
session, with crafted blocks put by a zenoh publisher.
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict

import pytest

from agent.monitor import pipeline, residual
from agent.monitor.config import AgentConfig, parse_config
from agent.monitor.hht import stream as hht_stream
from agent.monitor.pipeline import BinPipeline
from agent.service.runtime import AgentRuntime
from drivers import wire
from drivers.publisher import BlockPublisher
from drivers.sim_drivers import SimulatedDrivers
from drivers.transport import ZenohOptions, free_port, open_session

START_NS = 1_760_000_000_000_000_000
S = 10**9
BLOCK_NS = S // 10  # 0.1 s reads


def _shift(block: wire.Block, dt_ns: int) -> wire.Block:
    block.t0_ns += dt_ns
    return block


def faulty_stream(duration_s: float, seed: int = 1):
    """Simulator blocks with clock faults on seven channels (see FAULTS)."""
    drivers = SimulatedDrivers("model-400", seed=seed, start_ns=START_NS)
    infos = drivers.channel_infos()
    held: dict[str, wire.Block] = {}

    def gen():
        for batch in drivers.blocks(duration_s):
            out = []
            for b in batch:
                cid, seq = b.channel_id, b.seq
                if cid == "SN44328" and seq >= 40:
                    out.append(_shift(b, 5 * S))  # clock jumps 5 s forward and stays there
                elif cid == "SN44329" and seq >= 50:
                    out.append(_shift(b, -3 * S))  # clock steps 3 s back and stays there
                elif cid == "SN44330" and seq == 60:
                    out.append(_shift(b, 3600 * S))  # one block stamped an hour ahead
                elif cid == "SN44331" and 30 <= seq < 40:
                    fields = {k: v for k, v in b.__dict__.items() if k != "key"}
                    out += [b, wire.Block(**{**fields, "samples": b.samples.copy()})]
                elif cid == "SN44337" and seq in (70, 71):
                    if seq == 70:
                        held[cid] = b  # 70 is sent after 71
                    else:
                        out += [b, held.pop(cid)]
                elif cid == "LC1" and seq >= 80:
                    out.append(_shift(b, -S // 2))  # load-cell clock steps 0.5 s back
                else:
                    out.append(b)
            yield out

    return infos, gen()


FAULTS = {
    "SN44328": ("timing break of 5000", 4.0),
    "SN44329": ("went back", 5.0),
    "SN44330": ("timing break", 6.0),
    "SN44331": ("duplicate", 3.0),
    "SN44337": ("out of order", 7.0),
    "LC1": ("went back", 8.0),
}


class Spies:
    """Record every input given to the level trackers, HHT streams and support monitors."""

    def __init__(self, monkeypatch):
        self.levels = defaultdict(list)  # id -> [(t_end_s, n, contiguous)]
        self.hht = defaultdict(list)  # id -> [(t0_ns, rate, n)]
        self.monitor = defaultdict(list)  # id -> [("lc"|"acc", t0_s, n)]
        # the pipeline feeds its level trackers a read at a time (levels.update_many)
        lv, hh = pipeline.update_many, hht_stream.HHTStream.update
        mon = residual.SupportMonitor.update
        spies = self

        def lv_update(trackers, t_end_s, samples, contiguous):
            for args in zip(trackers, t_end_s, samples, contiguous, strict=True):
                spies.levels[id(args[0])].append((args[1], len(args[2]), args[3]))
            return lv(trackers, t_end_s, samples, contiguous)

        def hht_update(self, t0_ns, rate, samples, seq=None):
            spies.hht[id(self)].append((t0_ns, rate, len(samples)))
            return hh(self, t0_ns, rate, samples, seq)

        def mon_update(self, lc, lc_t0, acc, acc_t0, *args, **kw):
            if len(lc):
                spies.monitor[id(self)].append(("lc", lc_t0, len(lc)))
            if len(acc):
                spies.monitor[id(self)].append(("acc", acc_t0, len(acc)))
            return mon(self, lc, lc_t0, acc, acc_t0, *args, **kw)

        monkeypatch.setattr(pipeline, "update_many", lv_update)
        monkeypatch.setattr(hht_stream.HHTStream, "update", hht_update)
        monkeypatch.setattr(residual.SupportMonitor, "update", mon_update)

    def check_contiguous(self, accel_rate_hz=2048.0, lc_rate_hz=2400.0, acc_eom_hz=2048.0):
        """Every contiguous input continues the previous one exactly; no clock ever goes back."""
        for calls in self.levels.values():
            for (t_prev, _, _), (t, n, cont) in zip(calls, calls[1:], strict=False):
                if cont:
                    assert abs(t - n / accel_rate_hz - t_prev) < 1e-6, (t_prev, t, n)
        for calls in self.hht.values():
            for (t0p, rate, n_prev), (t0, _, _) in zip(calls, calls[1:], strict=False):
                assert t0 >= t0p + n_prev * 1e9 / rate - 1e3, (t0p, t0)  # never backwards
        for calls in self.monitor.values():
            nxt = {}
            for what, t0, n in calls:
                if what in nxt:
                    assert abs(t0 - nxt[what]) < 1e-6, (what, nxt[what], t0)
                nxt[what] = t0 + n / (lc_rate_hz if what == "lc" else acc_eom_hz)


def _first_clock(changes, channel):
    # (a block sent late first opens a gap: 71 before 70 is "1 lost", then 70 is out of order)
    for c in changes:
        if c.key.endswith("/" + channel) and c.state == "clock":
            return c
    return None


@pytest.mark.timeout(240)
def test_clock_faults_are_reported_and_never_enter_a_window(monkeypatch):
    spies = Spies(monkeypatch)
    cfg = parse_config({"hht": {"max_channels": 6, "window_s": 4.0, "hop_s": 1.0}})
    infos, stream = faulty_stream(14.0)
    pipe = BinPipeline(cfg, infos, start_ns=START_NS, hht=True)
    changes, raised = [], []
    for batch in stream:
        for b in batch:
            step = pipe.ingest(b)
            changes += step.quality
            raised += [e for e in step.alerts if e.kind == "raised"]
    for channel, (words, t_s) in FAULTS.items():
        c = _first_clock(changes, channel)
        assert c is not None, channel
        assert c.state == "clock" and words in c.detail, (channel, c)
        assert t_s - 0.2 <= c.t_s <= t_s + 0.3, (channel, c.t_s)
    # Permanent offsets stay reported; a one-block glitch and a small step clear again.
    state = {k.rsplit("/", 1)[-1]: ch.state for k, ch in pipe.quality.channels.items()}
    assert state["SN44328"] == "clock" and state["SN44329"] == "clock"
    assert state["SN44330"] == "ok" and state["SN44331"] == "ok" and state["LC1"] == "ok"
    assert pipe.dropped_blocks >= 10 + 1 + 1 + 5  # duplicates, late, glitch, 0.5 s of LC1
    assert any(e.rule == "sensor_health" for e in raised)
    assert not any(e.rule.startswith("quake_level") for e in raised)
    assert pipe.mass_status == 1  # LC1 (0.5 s off) is left out of the sum: reconstructed
    spies.check_contiguous()
    assert sum(len(v) for v in spies.hht.values()) > 0 and len(spies.monitor) >= 1
    assert sum(len(v) for v in spies.levels.values()) > 0
    # Continuity kept counting what happened.
    ch = pipe.continuity.channels
    assert ch["silo/tlo1/ni/accel/SN44331"].duplicates == 10
    assert ch["silo/tlo1/ni/accel/SN44337"].out_of_order == 1


@pytest.mark.timeout(120)
def test_clock_faults_through_the_agent_runtime_over_zenoh(monkeypatch):
    spies = Spies(monkeypatch)
    infos, stream = faulty_stream(10.0, seed=2)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = wire.RunInfo("tlo1", start_ns=START_NS, channels=infos)
    with (
        open_session(ZenohOptions(listen=[endpoint])) as pub_s,
        open_session(ZenohOptions(mode="client", connect=[endpoint]), wait_s=10) as agent_s,
    ):
        pub = BlockPublisher(pub_s, run)
        runtime = AgentRuntime(agent_s, "tlo1", AgentConfig(), hht=False)
        worker = threading.Thread(target=runtime.run, kwargs=dict(idle_timeout_s=60.0))
        worker.start()
        try:
            probe = pub_s.declare_publisher(infos[0].key)
            deadline = time.monotonic() + 30
            while not probe.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.02)
            probe.undeclare()
            # Crafted payloads on the channels' keys: duplicated, late and re-stamped blocks.
            raw = {i.channel_id: pub_s.declare_publisher(i.key) for i in infos}
            for batch in stream:
                for b in batch:
                    raw[b.channel_id].put(wire.encode_block(b))
                time.sleep(0.01)
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                text = "\n".join(runtime.summary.quality)
                if all(c in text for c in ("SN44328", "SN44329", "SN44331", "SN44337")):
                    break
                time.sleep(0.1)
            time.sleep(1.0)
        finally:
            runtime.stop()
            worker.join(timeout=60)
            for p in raw.values():
                p.undeclare()
            pub.close()
    lines = list(runtime.summary.quality)
    for channel, (words, _) in FAULTS.items():
        if channel == "LC1":
            continue
        hit = [q for q in lines if channel in q and "-> clock" in q]
        assert hit and words in hit[0], (channel, lines)
    assert runtime.pipeline.dropped_blocks >= 10
    spies.check_contiguous()


def test_continuity_notes_are_structured_so_channel_names_cannot_confuse_them():
    import numpy as np

    from agent.monitor.quality import QualityMonitor
    from drivers import continuity

    def block(seq, t0_ns, cid="restarted-lost-timing.duplicate"):
        samples = np.random.default_rng(seq).normal(size=64).astype(np.float32)
        return wire.Block("lost", "ni", "d", cid, "accel", 640.0, t0_ns, seq, samples)

    tracker, mon = continuity.ContinuityTracker(), QualityMonitor()
    changes = []
    for seq in range(30):  # perfectly contiguous: every note is None, the state stays ok
        b = block(seq, seq * BLOCK_NS)
        note = tracker.observe(b)
        assert note is None
        changes += mon.observe(b, b.t0_ns / 1e9, note)
    assert changes == []
    kinds = []
    for seq, t0 in ((31, 31 * BLOCK_NS), (31, 31 * BLOCK_NS), (30, 30 * BLOCK_NS), (0, 40 * S)):
        note = tracker.observe(block(seq, t0))
        kinds.append(note.kind)
        assert isinstance(note, str) and note.text == str(note) and block(0, 0).key in note
    assert kinds == [continuity.LOST, continuity.DUPLICATE, continuity.OUT_OF_ORDER,
                     continuity.RESTARTED]  # fmt: skip
    note = tracker.observe(block(1, 50 * S))
    assert note.kind == continuity.TIMING
