"""Recorder throughput and file size.

Reference (measured in the same run): the live data rate of the simulated plant, 16 NI-9234
accelerometers at 2048 S/s + 4 HBM load cells at 2400 S/s + the tray beam, in 0.1 s blocks, i.e.
the blocks per second and bytes per second the recorder must keep up with in real time.

Figures:
* recorder core: payloads -> block header, continuity, MCAP write (default options: zstd, 128 KiB
  chunks, flush every 0.5 s, fsync), as a multiple of the live rate;
* recorder over Zenoh: a publisher process puts the same payloads as fast as it can on loopback and
  the recorder (this process) subscribes and writes them; the multiple of the live rate from first
  to last block received (a lower bound: the publisher shares the machine);
* file size per hour of those 16 + 4 channels (+ tray) for zstd / lz4 / no compression, and the
  ratio to the raw payload bytes.

Last line: JSON with ``recorder_speedup_vs_live`` (over Zenoh) and ``mb_per_hour`` (zstd).

    python bench/record.py [--duration 20] [--scenario model-400]
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tempfile
import threading
import time

from drivers import wire
from drivers.transport import ZenohOptions, free_port, open_session
from replay.mcap_reader import read_all
from replay.recorder import RecordingSink, ZenohRecorder

PUBLISHER = r"""
import pickle, sys, time
from drivers import wire
from drivers.publisher import BlockPublisher
from drivers.transport import ZenohOptions, open_session
port, path = int(sys.argv[1]), sys.argv[2]
with open(path, "rb") as f:
    items = pickle.load(f)
with open_session(ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"])) as s:
    pub = BlockPublisher(s, wire.RunInfo(bin_id="tlo1", scenario="bench"))
    probe = s.declare_publisher(items[0][0])
    while not probe.matching_status.matching:
        time.sleep(0.01)
    probe.undeclare()
    print("go", flush=True)
    sys.stdin.readline()
    t = time.perf_counter()
    for key, payload, _t0 in items:
        pub.put_payload(key, payload)
    print(time.perf_counter() - t, flush=True)
    sys.stdin.readline()
    pub.close()
"""


def sim_payloads(scenario: str, duration_s: float) -> tuple[list[tuple[str, bytes, int]], str]:
    """(key, payload, t0_ns) of a simulated run, in publication order."""
    from drivers.sim_drivers import SimulatedDrivers

    drivers = SimulatedDrivers(scenario, seed=1, start_ns=0)
    items = []
    for batch in drivers.blocks(duration_s):
        for b in batch:
            items.append((b.key, wire.encode_block(b), b.t0_ns))
    return items, f"simulator scenario {scenario}"


def core(items, duration_s: float, tmp: str, compression: str = "zstd") -> tuple[float, int]:
    """(seconds to record ``items`` through RecordingSink, file bytes)."""
    path = os.path.join(tmp, f"core-{compression}.mcap")
    sink = RecordingSink(path, compression=compression, wall_clock_metadata=False)
    t = time.perf_counter()
    now = time.time_ns()
    for key, payload, t0 in items:
        sink.receive(key, payload, now + t0)
    sink.close("bench")
    elapsed = time.perf_counter() - t
    msgs, rec = read_all(path)
    assert rec.status == "complete" and len(msgs) == len(items), rec.summary_line()
    return elapsed, os.path.getsize(path)


def over_zenoh(items, tmp: str) -> tuple[float, float]:
    """Seconds from first to last block received by the recorder from a publisher process, and
    the publisher's own time to put them all (with blocking congestion control it waits for the
    recorder, so this is a bound, not an independent figure)."""
    data = os.path.join(tmp, "items.pkl")
    with open(data, "wb") as f:
        pickle.dump(items, f)
    port = free_port()
    path = os.path.join(tmp, "zenoh.mcap")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.getcwd(), *sys.path]))
    proc = subprocess.Popen(
        [sys.executable, "-c", PUBLISHER, str(port), data],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as session:
            sink = RecordingSink(path, wall_clock_metadata=False)
            rec = ZenohRecorder(session, sink, metadata_timeout_s=0.5)
            first_last = [None, None]
            orig = sink.receive

            def timed(key, payload, log_time_ns):
                now = time.perf_counter()
                if first_last[0] is None:
                    first_last[0] = now
                first_last[1] = now
                return orig(key, payload, log_time_ns)

            sink.receive = timed
            th = threading.Thread(target=rec.run, kwargs={"idle_timeout_s": 2.0})
            th.start()
            assert proc.stdout.readline().strip() == "go"
            proc.stdin.write("\n")
            proc.stdin.flush()
            pub_s = float(proc.stdout.readline())
            th.join(600)
            proc.stdin.write("\n")
            proc.stdin.flush()
    finally:
        proc.wait(30)
    msgs, rec_ = read_all(path)
    if len(msgs) != len(items):
        print(
            f"WARNING: recorder over Zenoh kept {len(msgs)} of {len(items)} blocks", file=sys.stderr
        )
    return first_last[1] - first_last[0], pub_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds of data")
    ap.add_argument("--scenario", default="model-400")
    args = ap.parse_args()

    items, source = sim_payloads(args.scenario, args.duration)
    duration = args.duration
    keys = {k for k, _p, _t in items}
    n_accel = sum("/accel/" in k for k in keys)
    n_force = sum("/force/" in k for k in keys)
    payload_bytes = sum(len(p) for _k, p, _t in items)
    live_blocks_s = len(items) / duration
    live_bytes_s = payload_bytes / duration
    print(
        f"data: {source}, {duration:g} s, {len(keys)} channels ({n_accel} accelerometers, "
        f"{n_force} load cells, others {len(keys) - n_accel - n_force}), {len(items)} blocks"
    )
    print(
        f"live rate (reference): {live_blocks_s:.0f} blocks/s, {live_bytes_s / 1e3:.1f} kB/s "
        "of payload"
    )

    with tempfile.TemporaryDirectory() as tmp:
        sizes = {}
        speeds = {}
        for comp in ("zstd", "lz4", "none"):
            best = None
            for _ in range(2):
                elapsed, size = core(items, duration, tmp, comp)
                best = elapsed if best is None else min(best, elapsed)
            sizes[comp] = size
            speeds[comp] = duration / best
            print(
                f"recorder core, {comp:4s}: {speeds[comp]:7.0f}x live "
                f"({len(items) / best:8.0f} blocks/s, {payload_bytes / best / 1e6:6.1f} MB/s); "
                f"file {size / 1e6:.2f} MB = {size / payload_bytes:.3f} x payload, "
                f"{size / duration * 3600 / 1e6:.0f} MB/h"
            )
        zenoh_s, pub_s = over_zenoh(items, tmp)
    speedup = duration / zenoh_s
    print(
        f"recorder over Zenoh (publisher process -> recorder): {speedup:.0f}x live "
        f"({len(items) / zenoh_s:.0f} blocks/s; the publisher took {pub_s:.2f} s to put them)"
    )
    mb_h = sizes["zstd"] / duration * 3600 / 1e6
    print(
        f"file size: {mb_h:.0f} MB per hour of {n_accel} accelerometers + {n_force} load cells "
        f"(+ tray), zstd; zstd saves {100 * (1 - sizes['zstd'] / sizes['none']):.1f} % vs "
        f"uncompressed chunks, lz4 {100 * (1 - sizes['lz4'] / sizes['none']):.1f} %"
    )
    print(
        json.dumps(
            {
                "recorder_speedup_vs_live": round(speedup, 1),
                "recorder_core_speedup_vs_live": round(speeds["zstd"], 1),
                "mb_per_hour": round(mb_h, 1),
                "mb_per_hour_lz4": round(sizes["lz4"] / duration * 3600 / 1e6, 1),
                "mb_per_hour_uncompressed": round(sizes["none"] / duration * 3600 / 1e6, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
