"""Republish recorded blocks on their original key expressions, with their original timing.

Payload bytes go out exactly as recorded, so block timestamps (acquisition time of the first
sample) and sequence numbers are the original ones and a subscriber cannot tell a replay from a
live run, except by the replay marker: the player serves the recorded run context on
``silo/<bin>/meta/run`` with ``is_replay = true`` and ``replay_source`` = the file name, beside the
recorded channel metadata on ``silo/<bin>/meta/...``.

Timing: message ``i`` is put ``(log_time_i - log_time_first) / speed`` after the first one, on an
absolute schedule (``drivers.publisher.paced``), i.e. the intervals at which the recorder received
the blocks; ``speed=None`` publishes as fast as the (reliable, blocking) publishers allow.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TextIO

from drivers import wire
from drivers.publisher import BlockPublisher, paced
from replay.keys import KeyFilter
from replay.mcap_reader import RecordedMessage, Recording


def _is_agent_key(key: str) -> bool:
    parts = key.split("/")
    return len(parts) > 2 and parts[2] == "agent"


@dataclass
class PlayStats:
    messages: int = 0
    payload_bytes: int = 0
    loops: int = 0
    played_s: float = 0.0  # log-time span covered
    wall_s: float = 0.0
    problems: list[str] = dataclasses.field(default_factory=list)


class ProgressBar:
    """``[#####.....]  12.3 / 60.0 s  1.00x  214 blk/s`` on a terminal; silent otherwise."""

    def __init__(
        self,
        total_s: float,
        stream: TextIO | None = None,
        width: int = 30,
        force: bool = False,
        min_interval_s: float = 0.1,
    ) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.enabled = force or (hasattr(self.stream, "isatty") and self.stream.isatty())
        self.total_s = max(float(total_s), 0.0)
        self.width = width
        self.min_interval_s = min_interval_s
        self._last = 0.0
        self._t0 = self._t_loop = time.monotonic()
        self._loop = 0
        self._shown = False

    def new_loop(self, loop: int) -> None:
        self._loop = loop
        self._t_loop = time.monotonic()

    def update(self, played_s: float, messages: int, final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not final and now - self._last < self.min_interval_s:
            return
        self._last = now
        wall = max(now - self._t0, 1e-9)
        speed = played_s / max(now - self._t_loop, 1e-9)
        frac = min(max(played_s / self.total_s, 0.0), 1.0) if self.total_s > 0 else 1.0
        fill = round(frac * self.width)
        bar = "#" * fill + "." * (self.width - fill)
        loop_txt = f"  loop {self._loop + 1}" if self._loop else ""
        self.stream.write(
            f"\r[{bar}] {played_s:7.1f} / {self.total_s:.1f} s  {speed:6.2f}x  "
            f"{messages / wall:7.0f} blk/s{loop_txt} "
        )
        self.stream.flush()
        self._shown = True

    def close(self) -> None:
        if self.enabled and self._shown:
            self.stream.write("\n")
            self.stream.flush()


def replay_run_info(recordings: list[Recording], bin_id: str) -> wire.RunInfo:
    """The run context a player serves for ``bin_id``: as recorded, marked as a replay."""
    sources = ", ".join(os.path.basename(r.source) for r in recordings)
    infos: dict[str, wire.ChannelInfo] = {}
    run = None
    for rec in recordings:
        for r in rec.runs():
            if r.bin_id == bin_id and run is None:
                run = r
        infos.update({k: v for k, v in rec.channel_infos().items() if v.bin_id == bin_id})
    if run is None:
        run = wire.RunInfo(bin_id=bin_id, description="recording without run context")
    run = dataclasses.replace(run)
    known = {c.key for c in run.channels}
    run.channels = list(run.channels) + [v for k, v in infos.items() if k not in known]
    run.replay_source = f"{run.replay_source} <- {sources}" if run.is_replay else sources
    run.is_replay = True
    return run


class Player:
    """Replay one recording, or the parts of a split recording in order.

    Parameters
    ----------
    session : open Zenoh session to publish on
    recordings : opened :class:`Recording` objects, played one after the other
    keys : key expressions to replay (None: all)
    speed : 1.0 = original timing, 10 = ten times faster, None = as fast as possible
    start_s, end_s : window in seconds from the first recorded message (log time)
    loop : start again at the end until :meth:`stop`
    """

    def __init__(
        self,
        session,
        recordings: list[Recording],
        keys: Iterable[str] | None = None,
        speed: float | None = 1.0,
        start_s: float | None = None,
        end_s: float | None = None,
        loop: bool = False,
        progress: ProgressBar | None = None,
    ) -> None:
        if not recordings:
            raise ValueError("nothing to replay: no recordings given")
        if speed is not None and not speed > 0:
            raise ValueError(f"speed must be positive or None (max), got {speed}")
        if start_s is not None and start_s < 0:
            raise ValueError(f"--start must not be negative, got {start_s}")
        if start_s is not None and end_s is not None and end_s <= start_s:
            raise ValueError(f"--end ({end_s}) must be after --start ({start_s})")
        self.session = session
        self.recordings = recordings
        key_filter = KeyFilter(keys)
        # A recording of silo/** also holds the agent's own output (results, alerts, acks). Played
        # back beside a running agent these would mix with its results and could acknowledge
        # its alerts, so they are replayed only when asked for by an explicit --keys.
        self.accept = key_filter if keys else (lambda k: key_filter(k) and not _is_agent_key(k))
        self.speed = speed
        self.loop = loop
        self.progress = progress
        self.stop_event = threading.Event()
        starts = [r.start_ns for r in recordings if r.start_ns is not None]
        ends = [r.end_ns for r in recordings if r.end_ns is not None]
        self.t0_ns = min(starts) if starts else 0
        self.t_end_ns = max(ends) if ends else 0
        self.start_ns = None if start_s is None else self.t0_ns + round(start_s * 1e9)
        self.end_ns = None if end_s is None else self.t0_ns + round(end_s * 1e9)
        self._publishers: dict[str, BlockPublisher] = {}
        self._by_key: dict[str, BlockPublisher] = {}

    @property
    def total_s(self) -> float:
        lo = self.start_ns if self.start_ns is not None else self.t0_ns
        hi = min(self.end_ns, self.t_end_ns) if self.end_ns is not None else self.t_end_ns
        return max(hi - lo, 0) / 1e9

    def stop(self) -> None:
        self.stop_event.set()

    def _bin_publisher(self, bin_id: str) -> BlockPublisher:
        pub = self._publishers.get(bin_id)
        if pub is None:
            pub = self._publishers[bin_id] = BlockPublisher(
                self.session, replay_run_info(self.recordings, bin_id)
            )
        return pub

    def _publisher(self, key: str) -> BlockPublisher:
        pub = self._by_key.get(key)
        if pub is None:
            try:
                bin_id = wire.parse_data_key(key).bin_id
                wire.check_name("bin_id", bin_id)
            except wire.WireError:
                bin_id = "unknown"  # a topic outside the key scheme is replayed all the same
            pub = self._by_key[key] = self._bin_publisher(bin_id)
        return pub

    def prepare(self) -> None:
        """Declare the metadata queryables of every bin in the recordings before playing."""
        bins = {r.bin_id for rec in self.recordings for r in rec.runs()}
        bins |= {i.bin_id for rec in self.recordings for i in rec.channel_infos().values()}
        for bin_id in sorted(bins):
            self._bin_publisher(bin_id)

    def _messages(self) -> Iterator[tuple[float, RecordedMessage]]:
        for rec in self.recordings:
            for m in rec.messages(keys=self.accept, start_ns=self.start_ns, end_ns=self.end_ns):
                yield (m.log_time_ns - self.t0_ns) / 1e9, m

    def run(self) -> PlayStats:
        stats = PlayStats()
        self.prepare()
        t_wall = time.monotonic()
        lo_s = 0.0 if self.start_ns is None else (self.start_ns - self.t0_ns) / 1e9
        try:
            while not self.stop_event.is_set():
                if self.progress is not None:
                    self.progress.new_loop(stats.loops)
                for m in paced(self._messages(), self.speed):
                    if self.stop_event.is_set():
                        break
                    self._publisher(m.key).put_payload(m.key, m.payload)
                    stats.messages += 1
                    stats.payload_bytes += len(m.payload)
                    played = (m.log_time_ns - self.t0_ns) / 1e9 - lo_s
                    stats.played_s = max(stats.played_s, played)
                    if self.progress is not None:
                        self.progress.update(played, stats.messages)
                stats.loops += 1
                if not self.loop or stats.messages == 0:
                    break
        finally:
            stats.wall_s = time.monotonic() - t_wall
            if self.progress is not None:
                self.progress.update(stats.played_s, stats.messages, final=True)
                self.progress.close()
            for rec in self.recordings:
                stats.problems += [p for p in rec.recovery.problems if p not in stats.problems]
        return stats

    def close(self) -> None:
        for pub in self._publishers.values():
            pub.close()
        self._publishers.clear()
        self._by_key.clear()

    def __enter__(self) -> Player:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
