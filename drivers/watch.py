"""Live subscriber summary: what arrives per channel, at what rate, and whether anything was lost.

A thin consumer that decodes every block on a selector, tracks continuity and reports bad payloads
once per key. It is the smallest complete consumer of the wire contract and the check behind
``siloquake sim --watch``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from drivers import wire
from drivers.continuity import ContinuityTracker
from drivers.transport import PayloadSubscription


@dataclass
class ChannelStats:
    quantity: str = ""
    unit: str = ""
    sample_rate_hz: float = 0.0
    rms: float = 0.0
    peak: float = 0.0
    last: float = float("nan")
    flags: set[str] = field(default_factory=set)


class Watcher:
    """Subscribe to ``selector`` and keep per-channel statistics until :meth:`stop`."""

    def __init__(self, session: zenoh.Session, selector: str = "silo/**") -> None:
        self.selector = selector
        self.continuity = ContinuityTracker()
        self.stats: dict[str, ChannelStats] = {}
        self.bad_payloads: dict[str, str] = {}  # key -> first error, reported once per key
        self.blocks = 0
        self.bytes = 0
        self._sub = PayloadSubscription(session, selector, backfill=False)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="siloquake-watch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            rec = self._sub.poll(0.05)
            if rec is not None:
                self._handle(rec.key, rec.payload)

    def _handle(self, key: str, payload: bytes) -> None:
        try:
            block = wire.decode_block(payload)
        except wire.WireError as exc:
            with self._lock:
                self.bad_payloads.setdefault(key, str(exc))
            return
        x = block.samples.astype(np.float64)
        finite = x[np.isfinite(x)]
        with self._lock:
            self.blocks += 1
            self.bytes += len(payload)
            self.continuity.observe(block)
            st = self.stats.setdefault(block.key, ChannelStats())
            st.quantity, st.unit = block.quantity, block.unit
            st.sample_rate_hz = block.sample_rate_hz
            if finite.size:
                st.rms = float(np.sqrt(np.mean((finite - finite.mean()) ** 2)))
                st.peak = max(st.peak, float(np.max(np.abs(finite))))
                st.last = float(finite[-1])
            st.flags.update(block.flag_names())

    def wait_for(self, blocks: int, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.blocks >= blocks:
                return True
            time.sleep(0.01)
        return self.blocks >= blocks

    def stop(self, drain_s: float = 0.5) -> None:
        """Finish what is queued (waiting up to ``drain_s`` for stragglers), then unsubscribe."""
        time.sleep(drain_s)
        self._stop.set()
        self._thread.join()
        for rec in self._sub.drain():
            self._handle(rec.key, rec.payload)
        self._sub.close()

    def status_line(self) -> str:
        with self._lock:
            lost = sum(c.missing_blocks for c in self.continuity.channels.values())
            return (
                f"{len(self.stats)} channels, {self.blocks} blocks, "
                f"{self.bytes / 1e6:.1f} MB, {lost} lost, {len(self.bad_payloads)} bad keys"
            )

    def table(self) -> str:
        with self._lock:
            rows = [
                f"{'key':<40} {'rate S/s':>9} {'blocks':>7} {'samples':>9} "
                f"{'rms':>11} {'peak':>11} {'last':>11}  unit   flags"
            ]
            for key in sorted(self.stats):
                st, ch = self.stats[key], self.continuity.channels[key]
                rows.append(
                    f"{key:<40} {st.sample_rate_hz:>9.1f} {ch.blocks:>7d} {ch.samples:>9d} "
                    f"{st.rms:>11.4g} {st.peak:>11.4g} {st.last:>11.4g}  {st.unit:<6} "
                    f"{','.join(sorted(st.flags)) or '-'}"
                )
            rows += self.continuity.summary_lines()
            rows += [f"bad payload on {k}: {v}" for k, v in self.bad_payloads.items()]
            return "\n".join(rows)
