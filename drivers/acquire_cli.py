"""``siloquake acquire``: a live openDAQ device published on Zenoh like the simulated drivers."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import time

from drivers import wire
from drivers.channel_map import MapError, load_map, starter_map
from drivers.continuity import ContinuityTracker
from drivers.transport import TransportError, add_zenoh_arguments, open_session, options_from_args

LOG_LEVELS = ("trace", "debug", "info", "warn", "error", "critical", "off")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "acquire",
        description=(
            "Connect to an openDAQ device (daqref://device0, daq.ns://HOST:PORT, daq.nd://, "
            "daq.opcua://, daq://...), map its signals to siloquake channels (--map FILE.toml; "
            "without it every value signal under a name-derived default) and publish SampleBlocks "
            "on silo/<bin>/<source>/<quantity>/<channel>, with channel metadata and run context "
            "on silo/<bin>/meta/**. Times come from the device's domain signal. A lost connection "
            "is retried; its gap shows as lost blocks (seq jump). docs/acquisition.md."
        ),
    )
    p.add_argument("--device", required=True, metavar="CONNECTION", help="connection string")
    p.add_argument("--map", default=None, metavar="FILE.toml", help="channel map")
    p.add_argument(
        "--list",
        action="store_true",
        help="print the device's signals and a channel map to start from, then exit",
    )
    p.add_argument("--bin-id", default=None, help="bin identifier (default: the map's, or tlo1)")
    p.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop after S s (default: Ctrl-C)"
    )
    p.add_argument(
        "--block", type=float, default=None, metavar="S", help="block duration, s (default 0.1)"
    )
    p.add_argument(
        "--rate",
        type=float,
        default=None,
        metavar="HZ",
        help="sample rate to set on the device (default: the map's sample_rate_hz, else the "
        "device's own); the device may choose the nearest it supports, which is then used "
        "and said",
    )
    p.add_argument(
        "--connect-timeout", type=float, default=3.0, metavar="S", help="device connect timeout"
    )
    p.add_argument(
        "--sdk-log", choices=LOG_LEVELS, default="error", help="openDAQ SDK log level (stderr)"
    )
    p.add_argument(
        "--status-every", type=float, default=10.0, metavar="S", help="status line period (0: off)"
    )
    add_zenoh_arguments(p, role="publisher")
    p.set_defaults(func=run)


@contextlib.contextmanager
def stdout_for_output_only():
    """A text stream on the real standard output while file descriptor 1 points at stderr.

    The openDAQ SDK writes some of its own messages to fd 1 whatever its log level (mDNS
    discovery errors on a host without a multicast interface), which would corrupt a map a
    user redirects into a file (``acquire --list > bin.toml``)."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    out = os.fdopen(saved, "w", closefd=False)
    try:
        yield out
    finally:
        out.close()  # closefd=False: fd saved stays open until restored
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _list(args: argparse.Namespace) -> int:
    from drivers import opendaq_driver as od

    with stdout_for_output_only() as out:
        instance = od.make_instance(args.sdk_log)
        device = od.connect(instance, args.device, args.connect_timeout)
        try:
            infos = [od.describe(s) for s in od.value_signals(device)]
            print(f"# {args.device}: {len(infos)} value signal(s)", file=out)
            for s in infos:
                print(f"#   {s.name:<20} {s.detail}", file=out)
            print(starter_map(infos, args.device, args.bin_id or "tlo1"), file=out)
        finally:
            instance.remove_device(device)
    return 0


def run(args: argparse.Namespace) -> int:
    try:
        from drivers import opendaq_driver as od

        if args.list:
            return _list(args)
        cmap = load_map(args.map) if args.map else None
        bin_id = args.bin_id or (cmap.bin_id if cmap and cmap.bin_id else "tlo1")
        wire.check_name("bin_id", bin_id)
        block_s = args.block or (cmap.block_s if cmap and cmap.block_s else 0.1)
        rate = args.rate or (cmap.sample_rate_hz if cmap else None)
        if args.duration is not None and not args.duration > 0:
            raise ValueError(f"--duration must be positive, got {args.duration}")
        options = options_from_args(args)
        options.config()
        driver = od.OpenDaqDriver(
            args.device,
            cmap,
            bin_id=bin_id,
            block_s=block_s,
            sample_rate_hz=rate,
            console=lambda line: print(line, flush=True),
            log_level=args.sdk_log,
            connect_timeout_s=args.connect_timeout,
        )
        driver.open()
    except (ValueError, TransportError, MapError, od.DeviceError) as exc:
        print(f"siloquake acquire: {exc}", file=sys.stderr)
        return 2
    try:
        return publish(driver, options, args.duration, args.status_every)
    finally:
        driver.close()


def publish(driver, options, duration_s: float | None, status_every_s: float = 10.0) -> int:
    """Publish the driver's blocks until ``duration_s`` (wall clock) or SIGINT/SIGTERM."""
    from drivers.publisher import BlockPublisher

    stop = {"reason": ""}

    def handler(signum, _frame):
        stop["reason"] = f"signal {signal.Signals(signum).name}"

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread
            pass
    tracker = ContinuityTracker()
    try:
        with open_session(options) as session, BlockPublisher(session, driver.run_info()) as pub:
            announced = driver.metadata_version
            chans = driver.channel_infos()
            print(
                f"acquiring {driver.connection} ({driver.device_id}): {len(chans)} channel(s) "
                f"-> silo/{driver.bin_id}/..., endpoints {options.listen + options.connect}",
                flush=True,
            )
            for c in chans:
                print(f"  {c.key}  {c.sample_rate_hz:.6g} S/s  {c.unit}", flush=True)
            t0 = t_status = time.monotonic()
            while not stop["reason"]:
                for e in driver.poll(0.02):
                    pub.put(e.block)
                    tracker.observe(e.block)
                if driver.metadata_version != announced:
                    announced = driver.metadata_version
                    pub.announce(driver.run_info())
                now = time.monotonic()
                if status_every_s and now - t_status >= status_every_s:
                    t_status = now
                    lost = sum(c.missing_blocks for c in tracker.channels.values())
                    print(
                        f"  {now - t0:7.1f} s: {pub.blocks_sent} blocks, {lost} lost, "
                        f"{driver.reconnects} reconnect(s)",
                        flush=True,
                    )
                if duration_s is not None and now - t0 >= duration_s:
                    stop["reason"] = "duration reached"
            elapsed = time.monotonic() - t0
            print(
                f"published {pub.blocks_sent} blocks, {pub.bytes_sent / 1e6:.2f} MB in "
                f"{elapsed:.1f} s; stopped: {stop['reason']}; {driver.reconnects} reconnect(s), "
                f"{driver.connection_lost_s:.1f} s without connection",
                flush=True,
            )
            for line in tracker.summary_lines():
                print(line, flush=True)
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
    return 0 if pub.blocks_sent else 1
