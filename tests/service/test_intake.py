"""The agent loop's intake: a backlog is taken in bounded portions, in arrival order."""

from __future__ import annotations

import time

import numpy as np

from agent.service.runtime import DRAIN_MAX, _take
from drivers import wire
from drivers.publisher import BlockPublisher, wait_for_subscriber
from drivers.transport import PayloadSubscription, loopback_pair, open_session


def test_a_backlog_is_taken_at_most_drain_max_at_a_time_in_order():
    n = 2 * DRAIN_MAX + 37
    listen, connect = loopback_pair()
    with open_session(listen) as a, BlockPublisher(a, wire.RunInfo("tlo7")) as pub:
        with open_session(connect) as b, PayloadSubscription(b, "silo/tlo7/**") as sub:
            block = wire.Block(
                "tlo7", "ni", "d", "c", "accel", 100.0, 0, 0, np.zeros(10, np.float32)
            )
            assert wait_for_subscriber(a, block.key, 10.0)  # nothing published to no one
            deadline = time.monotonic() + 10
            for seq in range(n):
                block.seq = seq
                pub.put(block)
            time.sleep(0.5)  # the backlog arrives while the agent would be busy
            portions: list[list[int]] = []
            while sum(map(len, portions)) < n and time.monotonic() < deadline:
                got = [wire.decode_block(r.payload).seq for r in _take(sub, DRAIN_MAX)]
                if got:
                    portions.append(got)
                else:
                    time.sleep(0.02)
    assert [s for p in portions for s in p] == list(range(n))
    assert max(map(len, portions)) == DRAIN_MAX  # a backlog existed and was bounded
