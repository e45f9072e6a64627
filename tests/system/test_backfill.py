"""Backfill with zenoh.ext (issue 16, item 2): drivers' advanced publishers keep a bounded cache,
the agent's and the recorder's advanced subscribers get back what they missed, and what could
not be recovered is counted. Real Zenoh sessions on loopback; the router is a real process."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from agent.monitor.config import AgentConfig
from agent.service.runtime import AgentRuntime
from drivers import wire
from drivers.publisher import BlockPublisher
from drivers.sim_drivers import SimulatedDrivers
from drivers.transport import PayloadSubscription, ZenohOptions, free_port, open_session
from tests.service.test_agent import START_NS
from tests.system.test_faults import procs, wait_until  # noqa: F401 - procs: a fixture


def _block(seq: int) -> wire.Block:
    return wire.Block(
        "tlo1", "ni", "NI-9234-1", "SN1", "accel", 2048.0, START_NS + seq * 10**8, seq,
        np.full(205, float(seq), np.float32),
    )  # fmt: skip


def _seqs(sub: PayloadSubscription) -> list[int]:
    return [wire.decode_block(r.payload).seq for r in sub.drain()]


@pytest.mark.timeout(120)
@pytest.mark.parametrize("backfill_s", [30.0, 0.2])
def test_router_outage_is_recovered_from_the_cache_or_counted(procs, backfill_s):  # noqa: F811
    """A subscriber declared throughout, the router killed for 1.5 s while the driver goes on
    (50 blocks/s of 0.1 s reads). With a 30 s cache every block comes back, in order; with a
    0.2 s cache (2 blocks) the subscriber counts exactly the blocks that never came."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs.start("router", "router", "--listen", endpoint)
    procs.wait_text("router", "listening on")
    client = ZenohOptions(mode="client", connect=[endpoint])
    with open_session(client, wait_s=30) as pub_s, open_session(client, wait_s=30) as sub_s:
        pub = BlockPublisher(pub_s, wire.RunInfo("tlo1"), backfill_s=backfill_s)
        sub = PayloadSubscription(sub_s, "silo/tlo1/**")
        got: list[int] = []
        seq = 0

        def publish(n: int) -> None:
            nonlocal seq
            for _ in range(n):
                pub.put(_block(seq))
                seq += 1
                time.sleep(0.02)
                got.extend(_seqs(sub))

        time.sleep(0.5)
        publish(50)
        assert got == list(range(50))
        procs.kill("router")
        publish(75)  # 1.5 s: lost on the way, kept in the cache
        procs.start("router2", "router", "--listen", endpoint)
        procs.wait_text("router2", "listening on")
        wait_until(lambda: (publish(5), got and got[-1] >= seq - 2)[1], 60, "blocks again")
        publish(50)  # past the heartbeat and the recovery queries
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(got) + sub.missed < seq:
            got.extend(_seqs(sub))
            time.sleep(0.1)
        sub.close()
        pub.close()
    assert got == sorted(got) and len(set(got)) == len(got)  # in order, each once
    never = seq - len(got)
    if backfill_s == 30.0:
        assert got == list(range(seq)) and sub.missed == 0
    else:
        assert never > 50 and sub.missed == never, (never, sub.missed)


@pytest.mark.timeout(180)
def test_agent_restarted_after_an_outage_processes_what_it_missed():
    """An agent stopped after 3 s of data and a new one started 2 s later: the new one gets the
    drivers' cached blocks (history) and processes the run from its first block, without a
    gap, in acquisition order: the outage's data is covered by its results."""
    drivers = SimulatedDrivers("model-400", seed=2, start_ns=START_NS)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohOptions(mode="client", connect=[endpoint])
    sent = []
    with open_session(ZenohOptions(listen=[endpoint])) as pub_s:
        with open_session(client, wait_s=10) as s1:
            first = AgentRuntime(s1, "tlo1", AgentConfig(), hht=False, resume=False)
            worker = threading.Thread(target=first.run, kwargs=dict(idle_timeout_s=60.0))
            worker.start()
            pub = BlockPublisher(pub_s, drivers.run_info())
            probe = pub_s.declare_publisher("silo/tlo1/ni/accel/SN44328")
            wait_until(lambda: probe.matching_status.matching, 30, "the agent's subscription")
            probe.undeclare()
            batches = drivers.blocks(8.0)
            for batch in batches:
                for b in batch:
                    pub.put(b)
                    sent.append(b)
                time.sleep(0.02)
                if sent[-1].end_ns - START_NS >= 3 * 10**9:
                    break
            wait_until(lambda: first.summary.blocks > 0, 60, "the first agent's blocks")
            first.stop()
            worker.join(60)
        for batch in batches:  # no agent: 2 s of data only in the drivers' caches
            for b in batch:
                pub.put(b)
                sent.append(b)
            time.sleep(0.02)
            if sent[-1].end_ns - START_NS >= 5 * 10**9:
                break
        with open_session(client, wait_s=10) as s2:
            second = AgentRuntime(s2, "tlo1", AgentConfig(), hht=False, resume=False)
            worker = threading.Thread(target=second.run, kwargs=dict(idle_timeout_s=3.0))
            worker.start()
            wait_until(lambda: second.pipeline is not None, 60, "the second agent's pipeline")
            for batch in batches:
                for b in batch:
                    pub.put(b)
                    sent.append(b)
                time.sleep(0.02)
            worker.join(120)
        pub.close()
    s = second.summary
    assert s.refused.total == 0, s.refused.summary()
    assert s.unrecovered == 0
    assert s.blocks == len(sent), (s.blocks, len(sent))
    cont = second.pipeline.continuity.channels
    assert all(c.missing_blocks == 0 and c.out_of_order == 0 for c in cont.values())
    assert not [q for q in s.quality if "-> gap" in q or "-> clock" in q], list(s.quality)
    # results from the run's start, across the outage, to its end
    assert s.start_ns == START_NS and s.latest
