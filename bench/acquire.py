"""openDAQ acquisition: latency from a device packet to the Zenoh put, and the most channels
at 2048 S/s this machine sustains without overrun.

The SDK's reference device runs in this process with N channels at 2048 S/s asked (it runs at
1 MHz / 488 = 2049.18 S/s); ``siloquake acquire``'s driver reads them and puts every block on a
loopback Zenoh session, to which a subscriber in another process is connected (blocking
congestion control: a slow subscriber would slow us down, as in the field).

Latency of a block = host clock right after its put - device time of the end of the packet that
completed it (the reference device's clock is this host's clock, so the two can be compared;
with a real device they cannot, and the driver never uses the host clock). It includes waiting
for the block to fill: a 0.1 s block completes inside a 20 ms packet of the device's loop.

Sustained without overrun at N channels: over the run no samples were lost (no gap in the
device ticks), every expected block arrived at the subscriber, and the driver kept up (latency
p99 below 250 ms, so no backlog builds up). N doubles from 4 until it fails, then the last
step is bisected. Last line: JSON with ``acquire_latency_ms_p50``, ``acquire_latency_ms_p99``
(at 20 channels, the bin's 16 accelerometers and 4 load cells), ``acquire_cpu_fraction_20ch``
(CPU seconds of this process per second of data: the reference real time is 1.0) and
``acquire_max_channels_at_2048``. Figures vary with machine load.

    python bench/acquire.py [--seconds 4] [--max-channels 512]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import textwrap
import time

import numpy as np

from drivers.opendaq_driver import OpenDaqDriver, make_instance
from drivers.publisher import BlockPublisher
from drivers.transport import ZenohOptions, free_port, open_session

RATE = 2048.0
MAX_P99_MS = 250.0
WARM_UP_S = 1.0

SUBSCRIBER = textwrap.dedent(
    """
    import sys, time
    from drivers.transport import PayloadSubscription, ZenohOptions, open_session
    with open_session(ZenohOptions(mode="client", connect=[sys.argv[1]]), wait_s=10) as s:
        sub = PayloadSubscription(s, "silo/**")
        print("ready", flush=True)
        n, deadline = 0, time.monotonic() + 60  # until idle for argv[2] s after the first
        while time.monotonic() < deadline:
            batch = sub.drain() or ([r] if (r := sub.poll(0.05)) is not None else [])
            if batch:
                n += len(batch)
                deadline = time.monotonic() + float(sys.argv[2])
        print(n, flush=True)
    """
)


def run(n_channels: int, seconds: float) -> dict:
    inst = make_instance()
    dev = inst.add_device("daqref://device0")
    dev.set_property_value("NumberOfChannels", n_channels)
    ep = f"tcp/127.0.0.1:{free_port()}"
    lat_ms: list[float] = []
    sent = measured = 0
    t_setup = time.monotonic()
    with open_session(ZenohOptions(listen=[ep])) as session:
        sub = subprocess.Popen(
            [sys.executable, "-c", SUBSCRIBER, ep, "1.5"], stdout=subprocess.PIPE, text=True
        )
        assert sub.stdout.readline().strip() == "ready"
        driver = OpenDaqDriver(
            "daqref://device0",
            instance=inst,
            device=dev,
            sample_rate_hz=RATE,
            console=lambda line: None,
        )
        driver.open()
        try:
            with BlockPublisher(session, driver.run_info()) as pub:
                time.sleep(0.3)  # the subscriber's declaration reaches us
                t_start, cpu0 = time.monotonic(), time.process_time()
                t_warm, t_end = t_start + WARM_UP_S, t_start + WARM_UP_S + seconds
                while (now_s := time.monotonic()) < t_end:
                    for e in driver.poll(0.02):
                        pub.put(e.block)
                        now = time.time_ns()
                        if now_s >= t_warm:  # after the rate change and the first backlog
                            lat_ms.append((now - e.packet_end_ns) / 1e6)
                            measured += 1
                        sent += 1
                cpu_fraction = (time.process_time() - cpu0) / (time.monotonic() - t_start)
                lost = sum(c.lost_blocks for c in driver.channels)
        finally:
            driver.close()
        t_run = time.monotonic()
        received = int(sub.communicate(timeout=90)[0].split()[-1])
    lat = np.array(lat_ms) if lat_ms else np.array([np.inf])
    expected = n_channels * seconds * RATE / round(RATE * 0.1)
    ok = (
        lost == 0
        and received == sent
        and measured >= 0.9 * expected
        and float(np.percentile(lat, 99)) < MAX_P99_MS
    )
    return {
        "channels": n_channels,
        "sent": measured,
        "setup_s": round(t_run - t_setup, 1),
        "received": received,
        "expected": round(expected),
        "lost_blocks": lost,
        "cpu_fraction": cpu_fraction,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "ok": ok,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--max-channels", type=int, default=512)
    args = ap.parse_args()

    def show(r: dict) -> dict:
        print(
            f"{r['channels']:4d} channels: {r['sent']} blocks after warm-up "
            f"({r['expected']} expected), "
            f"{r['received']} received, {r['lost_blocks']} lost, latency p50 {r['p50_ms']:.1f} "
            f"ms p99 {r['p99_ms']:.1f} ms, CPU {r['cpu_fraction']:.0%} of real time (this process: "
            f"device + driver + publisher) -> {'sustained' if r['ok'] else 'OVERRUN'} "
            f"(set-up and run {r['setup_s']:.1f} s)",
            flush=True,
        )
        return r

    base = show(run(20, args.seconds))
    best, n, bad = 0, 4, None
    while n <= args.max_channels:
        if show(run(n, args.seconds))["ok"]:
            best, n = n, n * 2
        else:
            bad = n
            break
    while bad is not None and bad - best > max(4, best // 8):
        mid = (best + bad) // 2
        if show(run(mid, args.seconds))["ok"]:
            best = mid
        else:
            bad = mid
    print(
        json.dumps(
            {
                "acquire_latency_ms_p50": round(base["p50_ms"], 2),
                "acquire_latency_ms_p99": round(base["p99_ms"], 2),
                "acquire_cpu_fraction_20ch": round(base["cpu_fraction"], 3),
                "acquire_max_channels_at_2048": best,
                "max_channels_searched": args.max_channels,
                "seconds_per_step": args.seconds,
            }
        )
    )


if __name__ == "__main__":
    main()
