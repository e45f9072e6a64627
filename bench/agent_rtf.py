"""Agent real-time factor on a 16-channel replay at max speed, everything on, and its peak memory.

A recording of the quake scenario is made offline (in a child process, so that the simulator's
memory is not counted as the agent's), replayed by ``siloquake replay --speed max`` in another
process, and consumed by the agent in this one with the Hilbert-Huang spectrum, result
publishing, the alert journal and a headless Rerun recording all on; the Rerun view runs in its
own process (``agent.view.process.ViewProcess``, as ``siloquake agent`` runs it). Wall time is
taken from the first to the last block processed, less the admission's hold of the recording's
last, partial read when the agent waits for it. Reference measured in the same run: the time
this process needs just to decode every block.
Last line: JSON with ``agent_realtime_factor``, ``peak_rss_mb`` (this process, the agent) and
``viewer_process_rss_mb`` (peak of the view process).

    python bench/agent_rtf.py [--duration 60]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from agent.monitor.admission import HOLD_S
from agent.service.runtime import replay_into_agent
from drivers import wire
from replay.mcap_reader import Recording


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--scenario", default="model-400-quake")
    ap.add_argument(
        "--view",
        choices=("process", "thread", "none"),
        default="process",
        help="the Rerun view in its own process (as siloquake agent runs it), on a thread of "
        "the agent (the design before issue 12), or none: for ratios measured on one machine",
    )
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="siloquake-bench-"))
    rec_path = tmp / "run.mcap"
    code = (
        "import sys; from replay.recorder import record_from_sim as r; "
        "r(sys.argv[1], sys.argv[2], 1, float(sys.argv[3]))"
    )
    subprocess.run(
        [sys.executable, "-c", code, str(rec_path), args.scenario, str(args.duration)], check=True
    )
    payloads = [m.payload for m in Recording(str(rec_path)).messages()]
    t = time.perf_counter()
    for p in payloads:
        wire.decode_block(p)
    decode_s = time.perf_counter() - t

    del payloads

    def make_viewer(channels, start_ns):
        if args.view == "thread":
            from agent.view.viewer import RerunView as View
        else:
            from agent.view.process import ViewProcess as View
        return View(channels, "tlo1", start_ns=start_ns, rrd=str(tmp / "run.rrd"))

    times: list[float] = []  # wall time of every step

    def on_step(_step) -> None:
        times.append(time.perf_counter())

    runtime = replay_into_agent(
        rec_path,
        make_viewer=None if args.view == "none" else make_viewer,
        journal_path=tmp / "alerts.mcap",
        on_step=on_step,
    )
    # The idle timeout and closing the view are not work; nor is the admission's hold of the
    # recording's last, partial read (HOLD_S of wall time for blocks of its seq that never
    # come): when the agent has caught up it is a pause before the last steps, else it ends
    # while the agent works.
    gaps = np.diff(times)
    tail = gaps[-len(runtime.pipeline.infos) :]
    hold_s = float(tail.max()) if tail.size and tail.max() > 0.5 * HOLD_S else 0.0
    wall = times[-1] - times[0] - hold_s
    s = runtime.summary
    rtf = args.duration / wall
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"agent on a {args.duration:g} s {args.scenario} replay at max speed "
        f"({s.blocks} blocks, HHT on, publishing, journal, Rerun .rrd: view {args.view}):"
    )
    print(
        f"  {rtf:8.1f}x real time (wall, first to last block), CPU in the agent loop "
        f"{s.processing_s:.1f} s = {args.duration / max(s.processing_s, 1e-9):.1f}x"
    )
    print(f"  the final read's hold by admission, left out of the wall time: {hold_s:.2f} s")
    print(
        f"  reference: decoding the same {s.blocks} blocks alone takes {decode_s:.2f} s "
        f"({args.duration / decode_s:.0f}x real time)"
    )
    vs = runtime.viewer.stats() if runtime.viewer is not None else {}
    vs = {"logged_steps": 0, "dropped": 0, "busy_s": 0.0, "process_rss_mb": 0.0, **vs}
    print(
        f"  alerts raised: {sum(e.kind == 'raised' for e in s.journal)}, view: "
        f"{vs['logged_steps']} steps drawn, {vs['dropped']} dropped (drop-oldest), "
        f"{vs['busy_s']:.1f} s of drawing in its process, {vs.get('send_cpu_s', 0.0):.2f} s of "
        f"CPU in the agent to hand the steps over, errors {s.viewer_errors or 'none'}"
    )
    view_mb = vs["process_rss_mb"]
    print(f"  peak RSS: agent {rss_mb:.0f} MB, view process {view_mb:.0f} MB")
    print(
        json.dumps(
            {
                "agent_realtime_factor": round(rtf, 2),
                "peak_rss_mb": round(rss_mb, 1),
                "viewer_process_rss_mb": round(view_mb, 1),
                "agent_cpu_realtime_factor": round(args.duration / max(s.processing_s, 1e-9), 2),
                "view": args.view,
                "hold_excluded_s": round(hold_s, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
