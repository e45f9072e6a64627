"""Data-quality state of every channel, reported once per change, not once per block.

States, worst first: ``malformed`` (payloads that do not decode), ``silent`` (no block for
``silent_after_s`` of acquisition time while other channels go on: a stopped or late driver),
``fault`` (sensor-fault flag or non-finite samples), ``flat`` (no variation for ``flat_after_s``),
``saturated`` (clipping or over-range flag), ``gap`` (blocks lost, see the continuity tracker),
``restarted`` (sequence back to 0), ``ok``. Time is the acquisition clock of the data, never wall
clock, so a replay at any speed reports exactly what the live run reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers import wire

STATES = ("malformed", "silent", "fault", "flat", "saturated", "gap", "restarted", "ok")
BAD_STATES = frozenset(STATES[:5])  # states that make a channel unusable for estimation
FLAT_CHECKED = frozenset({"accel", "force"})


@dataclass(frozen=True)
class QualityChange:
    t_s: float
    key: str
    state: str
    previous: str
    detail: str


@dataclass
class _Channel:
    state: str = "ok"
    last_end_s: float = 0.0
    flat_since_s: float | None = None
    last_value: float = np.nan
    hold_s: float = 0.0  # sticky states (gap, restarted) stay this long before going back to ok


@dataclass
class QualityMonitor:
    silent_after_s: float = 2.0
    flat_after_s: float = 1.0
    sticky_s: float = 2.0
    channels: dict[str, _Channel] = field(default_factory=dict)
    latest_s: float = 0.0

    def observe(
        self, block: wire.Block, t0_s: float, continuity_note: str | None
    ) -> list[QualityChange]:
        """Judge one decoded block (``t0_s``: its first-sample time on the run's clock, s)."""
        ch = self.channels.setdefault(block.key, _Channel())
        end_s = t0_s + block.n / block.sample_rate_hz
        ch.last_end_s = max(ch.last_end_s, end_s)
        # The run's "now" is the median channel's latest data, so one block with a wild
        # timestamp cannot make every other channel look silent.
        ends = sorted(c.last_end_s for c in self.channels.values())
        self.latest_s = max(self.latest_s, ends[len(ends) // 2])
        if block.quality & wire.SENSOR_FAULT or not np.isfinite(block.samples).all():
            state, detail = "fault", "sensor fault flag or non-finite samples"
        elif (flat := self._flat(block, ch, t0_s, end_s)) is not None:
            state, detail = "flat", flat
        elif block.quality & (wire.SATURATED | wire.OVER_RANGE):
            state, detail = "saturated", ", ".join(block.flag_names())
        elif continuity_note and "restarted" in continuity_note:
            state, detail, ch.hold_s = "restarted", continuity_note, end_s + self.sticky_s
        elif continuity_note and ("lost" in continuity_note or "timing" in continuity_note):
            state, detail, ch.hold_s = "gap", continuity_note, end_s + self.sticky_s
        elif ch.state in ("gap", "restarted") and end_s < ch.hold_s:
            return []
        else:
            state, detail = "ok", ""
        return self._set(end_s, block.key, ch, state, detail)

    def _flat(self, block: wire.Block, ch: _Channel, t0_s: float, end_s: float) -> str | None:
        """Detail text if the channel has not varied for ``flat_after_s``, else None.

        Only sensors whose own noise always moves the reading are judged (accelerometers, load
        cells); the tray beams legitimately read a constant while nothing falls on them.
        """
        if block.quantity not in FLAT_CHECKED:
            return None
        x = block.samples
        lo, hi = float(x.min()), float(x.max())
        if hi == lo and (ch.flat_since_s is not None or lo == ch.last_value):
            if ch.flat_since_s is None:
                ch.flat_since_s = t0_s
        else:
            ch.flat_since_s = None
        ch.last_value = float(x[-1])
        if ch.flat_since_s is not None and end_s - ch.flat_since_s >= self.flat_after_s:
            return f"constant at {lo:.6g} {block.unit} since {ch.flat_since_s:.1f} s"
        return None

    def observe_malformed(self, t_s: float, key: str, error: str) -> list[QualityChange]:
        ch = self.channels.setdefault(key, _Channel())
        return self._set(t_s, key, ch, "malformed", error)

    def tick(self) -> list[QualityChange]:
        """Mark channels that fell silent while the rest of the run went on."""
        out = []
        for key, ch in self.channels.items():
            if ch.state != "silent" and self.latest_s - ch.last_end_s > self.silent_after_s:
                out += self._set(
                    self.latest_s, key, ch, "silent", f"no data since {ch.last_end_s:.1f} s"
                )
        return out

    def _set(
        self, t_s: float, key: str, ch: _Channel, state: str, detail: str
    ) -> list[QualityChange]:
        if state == ch.state:
            return []
        change = QualityChange(t_s, key, state, ch.state, detail)
        ch.state = state
        return [change]

    def bad_channels(self) -> list[str]:
        return sorted(k for k, ch in self.channels.items() if ch.state in BAD_STATES)

    def state(self, key: str) -> str:
        ch = self.channels.get(key)
        return ch.state if ch else "silent"
