"""Agent real-time factor on a 16-channel replay at max speed, everything on, and its peak memory.

A recording of the quake scenario is made offline, replayed by ``siloquake replay --speed max``
in another process, and consumed by the agent in this one with the Hilbert-Huang spectrum,
result publishing, the alert journal and (if available) a headless Rerun recording all on.
Reference measured in the same run: the time this process needs just to decode every block.
Last line: JSON with ``agent_realtime_factor`` and ``peak_rss_mb``.

    python bench/agent_rtf.py [--duration 60]
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

from agent.service.runtime import replay_into_agent
from drivers import wire
from replay.mcap_reader import Recording
from replay.recorder import record_from_sim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--scenario", default="model-400-quake")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="siloquake-bench-"))
    rec_path = tmp / "run.mcap"
    record_from_sim(str(rec_path), args.scenario, 1, args.duration)
    payloads = [m.payload for m in Recording(str(rec_path)).messages()]
    t = time.perf_counter()
    for p in payloads:
        wire.decode_block(p)
    decode_s = time.perf_counter() - t

    from agent.view.viewer import RerunView

    def make_viewer(channels, start_ns):
        return RerunView(channels, "tlo1", start_ns=start_ns, rrd=str(tmp / "run.rrd"))

    first: list[float] = []

    def on_step(_step) -> None:
        if not first:
            first.append(time.perf_counter())

    runtime = replay_into_agent(
        rec_path, make_viewer=make_viewer, journal_path=tmp / "alerts.mcap", on_step=on_step
    )
    end = time.perf_counter() - 2.0  # the idle timeout is not work
    wall = end - first[0]
    s = runtime.summary
    rtf = args.duration / wall
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"agent on a {args.duration:g} s {args.scenario} replay at max speed "
        f"({s.blocks} blocks, HHT on, publishing, journal, Rerun .rrd):"
    )
    print(
        f"  {rtf:8.1f}x real time (wall, first to last block), CPU in the agent loop "
        f"{s.processing_s:.1f} s = {args.duration / max(s.processing_s, 1e-9):.1f}x"
    )
    print(
        f"  reference: decoding the same {len(payloads)} blocks alone takes {decode_s:.2f} s "
        f"({args.duration / decode_s:.0f}x real time)"
    )
    print(
        f"  alerts raised: {sum(e.kind == 'raised' for e in s.journal)}, "
        f"viewer drops: {getattr(runtime.viewer, 'dropped', 0)}"
    )
    print(f"  peak RSS {rss_mb:.0f} MB")
    print(json.dumps({"agent_realtime_factor": round(rtf, 2), "peak_rss_mb": round(rss_mb, 1)}))


if __name__ == "__main__":
    main()
