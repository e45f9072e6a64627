"""The simulated drivers' publishing loop: a run's blocks paced onto an open Zenoh session.

Shared by ``siloquake sim``, ``siloquake demo`` and ``bench/soak.py``; the CLI stays in
:mod:`drivers.sim_cli`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time

from drivers.publisher import BlockPublisher, paced, wait_for_subscriber
from drivers.sim_drivers import SimulatedDrivers
from drivers.transport import ZenohOptions, open_session


def publish(
    drivers: SimulatedDrivers,
    duration_s: float,
    speed: float | None,
    options: ZenohOptions,
    wait_subscriber_s: float = 0.0,
    watch: bool = False,
    resume_at_s: float = 0.0,
) -> int:
    """Open a session, publish the whole run (from ``resume_at_s``); returns an exit code."""
    with contextlib.ExitStack() as stack:
        session = stack.enter_context(open_session(options))
        watcher = None
        if watch:
            from drivers.watch import Watcher  # consumer side, only when asked for

            endpoints = options.listen or options.connect
            peer = stack.enter_context(open_session(ZenohOptions(connect=endpoints)))
            watcher = Watcher(peer, f"silo/{drivers.bin_id}/**")
        publish_on(
            session,
            drivers,
            duration_s,
            speed,
            wait_subscriber_s,
            watcher=watcher,
            resume_at_s=resume_at_s,
        )
    return 0


def publish_on(
    session,
    drivers: SimulatedDrivers,
    duration_s: float,
    speed: float | None,
    wait_subscriber_s: float = 0.0,
    min_peers: int = 0,
    watcher=None,
    resume_at_s: float = 0.0,
) -> None:
    """Publish the whole run on an open session (metadata served while it runs).

    ``min_peers``: also wait (within ``wait_subscriber_s``) until that many sessions are connected,
    so every one of several subscribers gets the run from its first block.
    ``resume_at_s``: publish like a driver restarted at that simulated time (:func:`resumed`).
    """
    with BlockPublisher(session, drivers.run_info()) as pub:
        if wait_subscriber_s > 0:
            wait_for_subscriber(
                session, drivers.channel_infos()[0].key, wait_subscriber_s, min_peers
            )
        t_wall = last_status = time.monotonic()
        # The simulated span actually sent (an interrupted or resumed run sends less than
        # ``duration_s``): the real-time factor is that span over the wall time.
        first_ns = last_ns = None
        try:
            batches = drivers.blocks(duration_s)
            if resume_at_s > 0:
                batches = resumed(batches, drivers.start_ns + round(resume_at_s * 1e9))
            for batch in paced(timed(batches, drivers.start_ns), speed):
                for block in batch:
                    pub.put(block)
                if first_ns is None:
                    first_ns = min(b.t0_ns for b in batch)
                last_ns = max(b.end_ns for b in batch)
                if watcher is not None and time.monotonic() - last_status > 2.0:
                    last_status = time.monotonic()
                    print("  " + watcher.status_line(), flush=True)
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
        elapsed = time.monotonic() - t_wall
        sent_s = 0.0 if first_ns is None else (last_ns - first_ns) / 1e9
        print(
            f"published {pub.blocks_sent} blocks, {pub.bytes_sent / 1e6:.1f} MB "
            f"({sent_s:.1f} s of the run) in {elapsed:.1f} s "
            f"({sent_s / max(elapsed, 1e-9):.1f}x real time)",
            flush=True,
        )
        if watcher is not None:
            watcher.stop()
            print(watcher.table(), flush=True)


def timed(batches, start_ns: int):
    """Pair each batch with the simulated time at which its last block completes (s)."""
    for batch in batches:
        if batch:
            yield (max(b.end_ns for b in batch) - start_ns) / 1e9, batch


def resumed(batches, first_ns: int):
    """The blocks from acquisition time ``first_ns`` on, as a restarted driver would send them.

    A driver process that restarts knows nothing of its previous life: each channel's sequence
    number and sample index start again at 0, while the acquisition clock has moved on. The
    blocks before ``first_ns`` are simulated (so the physics carries on) but not sent.
    """
    offsets: dict[str, tuple[int, int]] = {}
    for batch in batches:
        out = []
        for b in batch:
            if b.t0_ns < first_ns:
                continue
            seq0, index0 = offsets.setdefault(b.key, (b.seq, b.first_sample_index))
            out.append(
                dataclasses.replace(
                    b, seq=b.seq - seq0, first_sample_index=b.first_sample_index - index0
                )
            )
        if out:
            yield out
