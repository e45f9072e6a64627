"""Simulator speed and Zenoh publish throughput.

Prints how many times faster than real time the 16-channel simulator (with its drivers cutting and
encoding blocks) runs on one core, and what publish rate over loopback Zenoh it sustains into a
subscriber in another process, each beside a reference measured in the same run. Last line: JSON
with ``sim_realtime_factor`` and ``publish_mb_per_s``.

    python bench/sim.py [--duration 60] [--scenario model-400]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from drivers import wire
from drivers.publisher import BlockPublisher
from drivers.sim_drivers import SimulatedDrivers
from drivers.transport import ZenohOptions, free_port, open_session

SUBSCRIBER = r"""
import sys, time
from drivers.transport import ZenohOptions, open_session, PayloadSubscription
port, expected = int(sys.argv[1]), int(sys.argv[2])
with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as s:
    sub = s.declare_subscriber("silo/**", __import__("zenoh").handlers.FifoChannel(65536))
    print("ready", flush=True)
    n = nbytes = 0
    t_first = None
    while n < expected:
        sample = sub.recv()
        if t_first is None:
            t_first = time.perf_counter()
        n += 1
        nbytes += len(sample.payload)
    print(n, nbytes, time.perf_counter() - t_first, flush=True)
"""


def one_core() -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


def bench_sim(scenario: str, duration_s: float):
    """(CPU-time factor, wall factor, payloads, keys, samples) of one simulated run."""
    SimulatedDrivers(scenario, seed=1).advance(0.5)  # numba compile / cache load outside timing
    drivers = SimulatedDrivers(scenario, seed=1, start_ns=0)
    t_cpu, t_wall = time.process_time(), time.perf_counter()
    payloads, keys, samples = [], [], 0
    for batch in drivers.blocks(duration_s):
        for block in batch:
            payloads.append(wire.encode_block(block))
            keys.append(block.key)
            samples += block.n
    cpu, wall = time.process_time() - t_cpu, time.perf_counter() - t_wall
    return duration_s / cpu, duration_s / wall, payloads, keys, samples


def reference_rng(n_samples: int) -> float:
    """Seconds numpy needs just to draw as many normal samples as the run produced."""
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    rng.standard_normal(n_samples)
    return time.perf_counter() - t


def bench_publish(keys: list[str], payloads: list[bytes]) -> tuple[float, float]:
    port = free_port()
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.getcwd(), *sys.path]))
    sub = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER, str(port), str(len(payloads))],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    with open_session(ZenohOptions(listen=[f"tcp/127.0.0.1:{port}"])) as session:
        pub = BlockPublisher(session, wire.RunInfo("tlo1"))
        assert sub.stdout.readline().strip() == "ready"
        probe = session.declare_publisher(keys[0])
        while not probe.matching_status.matching:
            time.sleep(0.01)
        probe.undeclare()
        t = time.perf_counter()
        for key, payload in zip(keys, payloads, strict=True):
            pub.put_payload(key, payload)
        pub_s = time.perf_counter() - t
        n, nbytes, recv_s = (float(v) for v in sub.stdout.readline().split())
        sub.wait(timeout=60)
        pub.close()
    assert int(n) == len(payloads), "subscriber lost blocks"
    return nbytes / 1e6 / max(pub_s, recv_s), len(payloads) / max(pub_s, recv_s)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--scenario", default="model-400")
    args = ap.parse_args()

    aff = set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    one_core()
    cpu_factor, wall_factor, payloads, keys, n_samples = bench_sim(args.scenario, args.duration)
    ref_s = reference_rng(n_samples)
    if aff:
        os.sched_setaffinity(0, aff)
    live_mb_per_s = sum(len(p) for p in payloads) / 1e6 / args.duration
    print(f"simulator + drivers, {args.scenario}, {args.duration:g} s simulated, one core:")
    print(f"  {cpu_factor:8.1f}x real time (CPU time), {wall_factor:.1f}x (wall)")
    print(
        f"  reference: drawing the same number of normal samples with numpy takes "
        f"{ref_s * 1e3:.1f} ms, i.e. {args.duration / ref_s:.0f}x real time"
    )
    mb_s, blocks_s = bench_publish(keys, payloads)
    print("zenoh publish over loopback to another process, blocking congestion control:")
    print(f"  {mb_s:8.1f} MB/s, {blocks_s:.0f} blocks/s, no block lost")
    print(
        f"  reference: live data rate of this run {live_mb_per_s:.2f} MB/s -> "
        f"{mb_s / live_mb_per_s:.0f}x headroom"
    )
    print(
        json.dumps(
            {"sim_realtime_factor": round(cpu_factor, 1), "publish_mb_per_s": round(mb_s, 2)}
        )
    )


if __name__ == "__main__":
    main()
