"""Publish wire blocks on Zenoh, serve channel metadata to late joiners, and pace by the clock.

Used by the simulated drivers and by the replayer, so a subscriber sees the same thing from both.
Publishers are reliable with blocking congestion control: at ``--speed max`` a slow subscriber slows
the publisher down instead of losing blocks. Blocks go out through ``zenoh.ext`` advanced
publishers: each key keeps its last ``BACKFILL_S`` of blocks in a cache, numbers its samples and
sends a heartbeat, so an advanced subscriber (agent, recorder) that missed some (a short outage,
a restart) gets them back from the cache, and is told what could not be (``docs/reliability.md``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

import zenoh
import zenoh.ext

from drivers import wire

T = TypeVar("T")

BACKFILL_S = 30.0  # seconds of blocks each key's cache keeps for subscribers that missed them
CACHE_MAX_SAMPLES = 3000  # bound per key whatever the block length (0.01 s blocks: 30 s)
HEARTBEAT_S = 0.5  # a subscriber learns of a lost last block within this (zenoh.ext heartbeat)


def declare_reliable(session: zenoh.Session, key: str, type_name: str) -> zenoh.Publisher:
    """A publisher on ``key`` for payloads of message ``type_name`` (its ``wire.ENCODINGS``).

    Reliable with blocking congestion control: under congestion (a slow subscriber, a recorder
    behind a router) a put waits instead of being dropped, which is Zenoh's default for put
    (bench/soak.py found lost result blocks).
    """
    return session.declare_publisher(
        key,
        encoding=wire.ENCODINGS[type_name],
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )


def declare_cached(
    session: zenoh.Session, key: str, type_name: str, cache_samples: int
) -> zenoh.ext.AdvancedPublisher:
    """As :func:`declare_reliable`, through a ``zenoh.ext`` advanced publisher that keeps the
    last ``cache_samples`` puts for advanced subscribers' history and recovery queries, numbers
    them (sample-miss detection) with a heartbeat every ``HEARTBEAT_S``, and announces itself
    (publisher detection: a subscriber that comes later asks it for its history)."""
    return zenoh.ext.declare_advanced_publisher(
        session,
        key,
        encoding=wire.ENCODINGS[type_name],
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        cache=zenoh.ext.CacheConfig(max_samples=max(1, min(CACHE_MAX_SAMPLES, cache_samples))),
        sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=HEARTBEAT_S),
        publisher_detection=True,
    )


def cache_samples_for(block: wire.Block | None, backfill_s: float = BACKFILL_S) -> int:
    """How many blocks like ``block`` make ``backfill_s`` (300 for 0.1 s reads; 300 without
    a block)."""
    if block is None or block.n == 0:
        return math.ceil(backfill_s / 0.1)
    return math.ceil(backfill_s * block.sample_rate_hz / block.n)


class BlockPublisher:
    """Puts encoded blocks on their keys and answers ``silo/<bin>/meta/**`` queries.

    ``run`` is the run context served on ``silo/<bin>/meta/run``; its ``channels`` are served one
    per key on ``silo/<bin>/meta/<source>/<quantity>/<channel>``. Each key's publisher caches
    ``backfill_s`` of its blocks (:func:`declare_cached`; 0: no cache, a plain publisher).
    """

    def __init__(
        self, session: zenoh.Session, run: wire.RunInfo, backfill_s: float = BACKFILL_S
    ) -> None:
        self.session = session
        self.backfill_s = backfill_s
        self.run = run
        self.bytes_sent = 0
        self.blocks_sent = 0
        self._publishers: dict[str, zenoh.Publisher | zenoh.ext.AdvancedPublisher] = {}
        self._meta = self._encode_meta(run)
        self._queryable = session.declare_queryable(
            wire.meta_selector(run.bin_id), self._answer, complete=True
        )

    @staticmethod
    def _encode_meta(run: wire.RunInfo) -> list[tuple[zenoh.KeyExpr, bytes, str]]:
        run_key = zenoh.KeyExpr(wire.run_key(run.bin_id))
        meta = [(run_key, wire.encode_run_info(run), wire.ENCODINGS[wire.RUN_INFO_TYPE])]
        meta += [
            (
                zenoh.KeyExpr(ch.meta_key),
                wire.encode_channel_info(ch),
                wire.ENCODINGS[wire.CHANNEL_INFO_TYPE],
            )
            for ch in run.channels
        ]
        return meta

    def announce(self, run: wire.RunInfo) -> None:
        """Serve a changed run context and sensor table from now on (a live device that added,
        removed or re-rated signals). One assignment: a query sees the old list or the new."""
        self._meta = self._encode_meta(run)
        self.run = run

    def _answer(self, query: zenoh.Query) -> None:
        # Runs on a Zenoh thread: only cheap look-ups of pre-encoded payloads here.
        for key, payload, encoding in self._meta:
            if query.key_expr.intersects(key):
                query.reply(key, payload, encoding=encoding)

    def put_payload(self, key: str, payload: bytes, block: wire.Block | None = None) -> None:
        """Put ``payload`` on ``key``; ``block``, when known, sizes the key's cache."""
        pub = self._publishers.get(key)
        if pub is None:
            # A replay republishes the agent's records too: each under its own type.
            type_name = wire.record_type_for_key(key) or wire.SAMPLE_BLOCK_TYPE
            if self.backfill_s > 0:
                n = cache_samples_for(block, self.backfill_s)
                pub = declare_cached(self.session, key, type_name, n)
            else:
                pub = declare_reliable(self.session, key, type_name)
            self._publishers[key] = pub
        pub.put(payload)
        self.bytes_sent += len(payload)
        self.blocks_sent += 1

    def put(self, block: wire.Block) -> None:
        self.put_payload(block.key, wire.encode_block(block), block)

    def close(self) -> None:
        for pub in self._publishers.values():
            pub.undeclare()
        self._publishers.clear()
        self._queryable.undeclare()

    def __enter__(self) -> BlockPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def paced(items: Iterable[tuple[float, T]], speed: float | None) -> Iterator[T]:
    """Yield each ``(t_s, item)`` no earlier than ``t_s / speed`` after the first.

    ``speed=None`` means as fast as possible. Sleeping to an absolute deadline keeps the long-run
    pace exact even when single sleeps overshoot.
    """
    if speed is not None and not speed > 0:
        raise ValueError(f"speed must be positive, got {speed}")
    wall0 = time.monotonic()
    t0: float | None = None
    for t_s, item in items:
        if speed is not None:
            if t0 is None:
                t0 = t_s
            delay = wall0 + (t_s - t0) / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        yield item


def wait_for_subscriber(
    session: zenoh.Session, key: str, timeout_s: float, min_peers: int = 0
) -> bool:
    """Wait until a subscriber matches ``key`` (and ``min_peers`` sessions are connected).

    Publishing before anyone listens sends the run's first blocks to no one. Returns False
    (after saying so) when ``timeout_s`` passes first.
    """
    probe = session.declare_publisher(key)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            peers = len(list(session.info.transports())) if min_peers else 0
            if probe.matching_status.matching and peers >= min_peers:
                time.sleep(0.2 if min_peers else 0.0)  # let every session's declarations land
                return True
            time.sleep(0.02)
        print(f"no subscriber after {timeout_s:g} s; going on anyway", flush=True)
        return False
    finally:
        probe.undeclare()


def parse_speed(text: str) -> float | None:
    """``"max"`` -> None (as fast as subscribers allow), else a positive factor."""
    if str(text).lower() == "max":
        return None
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"speed must be a positive number or 'max', not {text!r}") from None
    if not value > 0:
        raise ValueError(f"speed must be a positive number or 'max', not {text!r}")
    return value


def fetch_metadata(
    session: zenoh.Session, bin_id: str = "*", timeout_s: float = 2.0
) -> tuple[list[wire.RunInfo], list[wire.ChannelInfo], list[str]]:
    """Ask the network for run contexts and channel metadata; returns (runs, channels, problems)."""
    runs: list[wire.RunInfo] = []
    channels: list[wire.ChannelInfo] = []
    problems: list[str] = []
    for reply in session.get(wire.meta_selector(bin_id), timeout=timeout_s):
        if reply.ok is None:
            problems.append(f"metadata query error: {reply.err.payload.to_string()}")
            continue
        key = str(reply.ok.key_expr)
        payload = reply.ok.payload.to_bytes()
        try:
            if key.endswith("/meta/run"):
                runs.append(wire.decode_run_info(payload))
            else:
                channels.append(wire.decode_channel_info(payload))
        except wire.WireError as exc:
            problems.append(f"{key}: {exc}")
    return runs, channels, problems
