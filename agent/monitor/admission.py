"""Admission: which channels and blocks from the network may enter a bin's pipeline.

Every byte from the network is hostile. A block is processed only when

* its channel's metadata is known (announced by its driver, never guessed from the block) and
  that metadata is usable (finite positive rate, an accelerometer fast enough to carry the quake
  band, the right bin);
* it arrived on the key its own fields name, and agrees with the metadata (rate, unit, device);
* its length is the channel's usual block length (a 4-sample block on a channel of 0.1 s reads
  is not a read);
* its sequence number agrees with its time: a jump of ``k`` blocks must come with a time jump of
  about ``k`` block durations (a lost stretch), else the number is a lie that would open a
  billion-block "gap" and make every later real block look out of order;
* when it does not continue its channel (first block, jump or restart), it is plausibly near the
  run's clock (``FAR_S``).

Refused blocks never reach the continuity tracker, the data-quality monitor (whose median of the
channels' latest times is the run's clock) or any filter: they are counted per key and reason and
summarised at most once per ``REPORT_EVERY_S``. Keys without metadata are counted in bounded
state (``MAX_TRACKED_KEYS``). What a channel that keeps its seq contiguous but lies about its
time does is the data-quality monitor's job (state ``clock``), as for a genuine clock fault.

A driver that stops delivers its last, partial read: a shorter block that continues its
channel. So does a forger who puts a short block ahead of the real one to push it out as a
duplicate. Such a block is held (:meth:`Admission.admit`, at most one per channel) and admitted
only once no block of its seq followed within ``HOLD_S`` (or at the end of the stream); a block
of the same seq that does follow is the real one, and the short one is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drivers import wire

FAR_S = 60.0  # a block that does not continue its channel must end this close to the run clock
LENGTH_TOLERANCE = 0.02  # relative; 0.1 s reads at 2048 S/s alternate 204 and 205 samples
LENGTH_SLACK = 2  # samples, beside the relative tolerance
ADOPT_AFTER = 5  # contiguous blocks of a new length before it becomes the channel's length
GAP_TOLERANCE = 0.02  # relative error allowed between a seq jump and its time jump
MAX_RATE_HZ = 1e6
MAX_TRACKED_KEYS = 1000  # keys counted individually; beyond, they share one counter
REPORT_EVERY_S = 10.0  # wall seconds between two summaries of refused input
HOLD_S = 1.0  # wall seconds a short block that continues its channel waits for one of its seq
HELD = "held: a short block that continues its channel"  # check()'s answer for such a block
OTHER_KEYS = "<other keys>"


def channel_problem(
    info: wire.ChannelInfo, bin_id: str, quake_band_hz: float, level_window_s: float
) -> str | None:
    """Why a channel's announced metadata cannot be processed, or None when it can."""
    rate = info.sample_rate_hz
    if info.bin_id != bin_id:
        return f"metadata for bin {info.bin_id!r}, not {bin_id!r}"
    if not (isinstance(rate, float | int) and math.isfinite(rate) and 0 < rate <= MAX_RATE_HZ):
        return f"sample rate {rate!r} S/s is not in (0, {MAX_RATE_HZ:g}]"
    if info.quantity == "accel" and rate <= 2 * quake_band_hz:
        return (
            f"accelerometer at {rate:g} S/s cannot carry the quake band (< {quake_band_hz:g} Hz"
            f" needs more than {2 * quake_band_hz:g} S/s)"
        )
    if info.quantity == "accel" and rate * level_window_s < 2:
        return f"accelerometer at {rate:g} S/s has under 2 samples per {level_window_s:g} s level"
    return None


@dataclass
class _Track:
    """Where an admitted channel stands: last admitted seq, where it ended, its block length."""

    last_seq: int = -1
    end_ns: int = 0
    length: int = 0
    new_length: int = 0  # a different length seen on consecutive blocks, how often, next seq
    new_count: int = 0
    new_next_seq: int = -1


@dataclass
class Refusals:
    """Counts of refused input per key and reason, bounded in the number of keys."""

    by_key: dict[str, dict[str, int]] = field(default_factory=dict)
    total: int = 0
    reported: int = 0  # total at the last report

    def add(self, key: str, reason: str) -> None:
        self.total += 1
        if key not in self.by_key and len(self.by_key) >= MAX_TRACKED_KEYS:
            key = OTHER_KEYS
        reasons = self.by_key.setdefault(key, {})
        if reason not in reasons and len(reasons) >= 8:
            reason = "other reasons"
        reasons[reason] = reasons.get(reason, 0) + 1

    def summary(self, worst: int = 3) -> str:
        keys = sorted(self.by_key, key=lambda k: -sum(self.by_key[k].values()))
        parts = []
        for k in keys[:worst]:
            reason, n = max(self.by_key[k].items(), key=lambda kv: kv[1])
            parts.append(f"{k}: {sum(self.by_key[k].values())} ({reason})")
        more = f"; {len(keys) - worst} more key(s)" if len(keys) > worst else ""
        return (
            f"admission: {self.total} block(s) refused on {len(keys)} key(s): "
            + "; ".join(parts)
            + more
        )


class Admission:
    """Judge each decoded block against its channel's metadata before the pipeline sees it."""

    def __init__(self) -> None:
        self.tracks: dict[str, _Track] = {}
        self.refused = Refusals()
        self._far_ends: dict[str, int] = {}  # key -> end of its last block refused as far
        self.held: dict[str, tuple[wire.Block, float]] = {}  # key -> (short block, release at)

    def admit(
        self, arrived_on: str, block: wire.Block, info: wire.ChannelInfo, now: float
    ) -> tuple[list[wire.Block], list[str]]:
        """``check`` with the hold of short contiguous blocks: the blocks to process now, in
        order (a held block its successor releases, then ``block``), and the reasons of the
        blocks refused (``block``'s, or a held block's that a block of its seq superseded).
        ``now``: a monotonic clock (s)."""
        out: list[wire.Block] = []
        refused: list[str] = []
        held = self.held.get(arrived_on)
        if held is not None and block.key == arrived_on:
            # Only the channel's next seqs decide: other blocks on the key (lies) do not
            # release the held one.
            short = held[0]
            if block.seq == short.seq:
                del self.held[arrived_on]
                refused.append(
                    f"{short.n} samples at seq {short.seq}, then a block of that seq with "
                    f"{block.n} (a short block ahead of the real one)"
                )
            elif block.seq == short.seq + 1:
                del self.held[arrived_on]
                out.append(self._release(short))
        reason = self.check(arrived_on, block, info)
        if reason is None:
            out.append(block)
        elif reason is HELD:
            self.held[arrived_on] = (block, now + HOLD_S)
        else:
            refused.append(reason)
        return out, refused

    def due(self, now: float, everything: bool = False) -> list[wire.Block]:
        """Held blocks no block of their seq followed within ``HOLD_S`` (all of them with
        ``everything``: the stream ended), admitted now in the order they came."""
        keys = [k for k, (_, at) in self.held.items() if everything or now >= at]
        return [self._release(self.held.pop(k)[0]) for k in keys]

    def _release(self, block: wire.Block) -> wire.Block:
        tr = self.tracks[block.key]
        if block.seq == tr.last_seq + 1:
            tr.last_seq, tr.end_ns = block.seq, block.end_ns
        return block

    def _far(self, block: wire.Block) -> str | None:
        """Why a block that does not continue its channel is too far from the run clock (the
        median end of the other admitted channels), or None. A whole driver coming back after
        a long outage is far too: admitted once a third of the other channels (at least two)
        came back at about the same time, which one or two lying keys cannot fake."""
        others = [t.end_ns for k, t in self.tracks.items() if k != block.key and t.last_seq >= 0]
        if len(others) < 2:
            return None
        others.sort()
        off_s = (block.end_ns - others[len(others) // 2]) / 1e9
        if abs(off_s) <= FAR_S:
            self._far_ends.pop(block.key, None)
            return None
        self._far_ends[block.key] = block.end_ns
        agree = sum(
            1
            for k, end in self._far_ends.items()
            if k != block.key and abs(end - block.end_ns) <= FAR_S * 1e9
        )
        if agree >= max(2, len(others) // 3):
            return None
        return f"{off_s:+.0f} s from the run clock of the other channels"

    def check(
        self,
        arrived_on: str,
        block: wire.Block,
        info: wire.ChannelInfo,
    ) -> str | None:
        """Why ``block`` (arrived on key ``arrived_on``) is refused, or None to admit it.

        ``info``: the channel's announced metadata. An admitted block moves the channel's track.
        """
        if block.key != arrived_on:
            return f"payload names {block.key}, not the key it came on"
        if not math.isclose(block.sample_rate_hz, info.sample_rate_hz, rel_tol=1e-9):
            return f"rate {block.sample_rate_hz:g} S/s, announced {info.sample_rate_hz:g} S/s"
        if info.unit and block.unit and block.unit != info.unit:
            return f"unit {block.unit!r}, announced {info.unit!r}"
        if info.device_id and block.device_id != info.device_id:
            return f"device {block.device_id!r}, announced {info.device_id!r}"
        tr = self.tracks.setdefault(block.key, _Track())
        n = block.n
        dur_ns = n * 1e9 / block.sample_rate_hz
        contiguous = tr.last_seq >= 0 and block.seq == tr.last_seq + 1
        if tr.length and abs(n - tr.length) > max(LENGTH_SLACK, LENGTH_TOLERANCE * tr.length):
            # A driver may change its read length for good (reconfigured, restarted): the new
            # length is taken after ADOPT_AFTER consecutive blocks of it.
            if n == tr.new_length and block.seq == tr.new_next_seq:
                tr.new_count += 1
            else:
                tr.new_length, tr.new_count = n, 1
            tr.new_next_seq = block.seq + 1
            if tr.new_count < ADOPT_AFTER:
                if contiguous and n < tr.length:
                    # a driver's last, partial read at a stop, or a short block put ahead of
                    # the real one to push it out as a duplicate: admit() holds it
                    return HELD
                return f"{n} samples, the channel's blocks have {tr.length}"
            tr.length = n
            tr.last_seq = -1  # the new stream's position is taken from this block
        if tr.last_seq >= 0 and block.seq > tr.last_seq + 1:
            k = block.seq - tr.last_seq - 1
            expected_ns = tr.end_ns + k * dur_ns
            if abs(block.t0_ns - expected_ns) > 2 * dur_ns + GAP_TOLERANCE * k * dur_ns:
                return (
                    f"seq jumps {k} block(s) but its time {(block.t0_ns - tr.end_ns) / 1e9:+.3f} s"
                )
        if not contiguous and (far := self._far(block)) is not None:
            return far
        if block.seq > tr.last_seq or block.seq == 0 or block.t0_ns >= tr.end_ns:
            # Ahead, or a restart: the channel's new position. Repeats and late blocks are the
            # continuity tracker's to judge; they do not move the track.
            tr.last_seq, tr.end_ns = block.seq, block.end_ns
        if not tr.length:
            tr.length = n
        return None
