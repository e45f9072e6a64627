"""``siloquake record``: Zenoh streams (or the simulator directly) into crash-safe MCAP files."""

from __future__ import annotations

import argparse
import signal
import sys
import time

from drivers import wire
from drivers.transport import TransportError, add_zenoh_arguments, open_session, options_from_args
from replay.keys import KeyExprError, KeyFilter
from replay.mcap_reader import RecordingReadError
from replay.mcap_writer import (
    COMPRESSIONS,
    DEFAULT_CHUNK_BYTES,
    DEFAULT_FLUSH_EVERY_S,
    RecordingError,
)
from replay.recorder import (
    SAMPLE_START_NS,
    RecordingSink,
    ZenohRecorder,
    read_alert_history,
    record_from_sim,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "record",
        help="record Zenoh streams (or a simulated run) into MCAP files",
        description=(
            "Write every block received on the selected key expressions into an MCAP file: one "
            "channel per key, protobuf schema embedded, log time = receive time, publish time = "
            "acquisition time of the block's first sample; channel metadata and run context as "
            "metadata records. Small chunks, flushed often: a killed recorder loses at most "
            "--flush-every seconds. Ctrl-C / SIGTERM stop cleanly (summary, index, continuity "
            "report). With --from-sim, records a simulated run straight from the simulator, "
            "without Zenoh, reproducibly."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "out", metavar="OUT.mcap", help="output file (parts OUT_000.mcap, ... with --split-every)"
    )
    p.add_argument(
        "--keys", default="silo/**", metavar="KEYEXPR", help="Zenoh key expression to record"
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds of wall clock (None: at Ctrl-C / SIGTERM); with --from-sim: "
        "simulated seconds (None: the scenario's duration)",
    )
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=None,
        metavar="S",
        help="stop when no block arrived for S seconds after the first one (None: never)",
    )
    p.add_argument(
        "--split-every",
        type=float,
        default=None,
        metavar="S",
        help="start a new file every S seconds of log time (None: one file)",
    )
    p.add_argument(
        "--compression", choices=tuple(COMPRESSIONS), default="zstd", help="chunk compression"
    )
    p.add_argument(
        "--chunk-size",
        type=int,
        default=DEFAULT_CHUNK_BYTES,
        metavar="BYTES",
        help="close a chunk at this many uncompressed bytes",
    )
    p.add_argument(
        "--flush-every",
        type=float,
        default=DEFAULT_FLUSH_EVERY_S,
        metavar="S",
        help="close the chunk in progress at least this often, s of wall clock: the "
        "most a crash can lose",
    )
    p.add_argument(
        "--no-fsync",
        action="store_true",
        help="never fsync (by default the file is fsync-ed at most once per --flush-every; "
        "without it a kill loses nothing more, a power loss may)",
    )
    p.add_argument(
        "--metadata-timeout",
        type=float,
        default=2.0,
        metavar="S",
        help="timeout of each channel-metadata query, s",
    )
    p.add_argument(
        "--status-every",
        type=float,
        default=10.0,
        metavar="S",
        help="print a status line every S seconds (0: never)",
    )
    p.add_argument("--quiet", action="store_true", help="only print the final summary")
    p.add_argument(
        "--serve-history",
        action="store_true",
        help="also answer silo/<bin>/agent/alert/history queries from the alert records "
        "recorded, so a restarted agent (or an operator) gets the history while the agent "
        "is down",
    )
    p.add_argument(
        "--history-from",
        action="append",
        default=[],
        metavar="FILE.mcap",
        help="with the alert records of this earlier recording too (a restarted recorder's "
        "previous file; repeatable); implies --serve-history",
    )
    g = p.add_argument_group("offline recording of a simulated run (no Zenoh)")
    g.add_argument(
        "--from-sim",
        metavar="SCENARIO",
        default=None,
        help="record this simulator scenario directly (see `siloquake sim --list`)",
    )
    g.add_argument("--seed", type=int, default=0, help="simulator seed")
    g.add_argument(
        "--skip",
        type=float,
        default=0.0,
        metavar="S",
        help="simulate from 0 but record only blocks from S simulated seconds on",
    )
    g.add_argument("--bin-id", default="tlo1", help="bin identifier")
    g.add_argument(
        "--accel-rate", type=float, default=2048.0, metavar="HZ", help="NI-9234 sample rate, S/s"
    )
    g.add_argument("--block", type=float, default=0.1, metavar="S", help="block duration, s")
    g.add_argument(
        "--start-ns",
        type=int,
        default=SAMPLE_START_NS,
        metavar="NS",
        help="acquisition time of the first sample, ns since the Unix epoch "
        "(fixed so that recordings are reproducible)",
    )
    g.add_argument("--truth", action="store_true", help="also record the simulator's truth")
    add_zenoh_arguments(p, role="subscriber")
    p.set_defaults(func=run)


def _check(args: argparse.Namespace) -> None:
    KeyFilter([args.keys])
    for name in ("duration", "idle_timeout", "split_every", "flush_every", "metadata_timeout"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {v}")
    if args.chunk_size <= 0:
        raise ValueError(f"--chunk-size must be positive, got {args.chunk_size}")
    wire.check_name("bin_id", args.bin_id)


def run(args: argparse.Namespace) -> int:
    try:
        _check(args)
        if args.from_sim:
            return _run_offline(args)
        options = options_from_args(args)
        options.config()  # checks the options and reads --zenoh-config, with a clear error
    except (ValueError, TransportError, KeyExprError) as exc:
        print(f"siloquake record: {exc}", file=sys.stderr)
        return 2
    say = (lambda line: None) if args.quiet else (lambda line: print(line, flush=True))
    try:
        history = read_alert_history(args.history_from)
        sink = RecordingSink(
            args.out,
            split_every_s=args.split_every,
            mode="zenoh",
            selector=args.keys,
            compression=args.compression,
            chunk_size=args.chunk_size,
            flush_every_s=args.flush_every,
            fsync=not args.no_fsync,
        )
    except (RecordingError, RecordingReadError, OSError) as exc:
        print(f"siloquake record: {exc}", file=sys.stderr)
        return 2
    with open_session(options) as session:
        recorder = ZenohRecorder(
            session,
            sink,
            selector=args.keys,
            metadata_timeout_s=args.metadata_timeout,
            console=say,
            serve_history=args.serve_history or bool(history),
            on_error=lambda line: print(f"siloquake record: {line}", file=sys.stderr, flush=True),
            history=history,
        )
        if args.history_from:
            say(f"serving {len(history)} alert records of {', '.join(args.history_from)}")
        previous = _install_signals(recorder)
        ready = (
            f"recording {args.keys} from {options.listen + options.connect} into {args.out} "
            f"({args.compression}, {args.chunk_size // 1024} KiB chunks, flush every "
            f"{args.flush_every:g} s); Ctrl-C to stop"
        )
        t0 = time.monotonic()
        try:
            stats = recorder.run(
                duration_s=args.duration,
                idle_timeout_s=args.idle_timeout,
                on_ready=lambda: say(ready),
                status_every_s=args.status_every,
            )
        finally:
            _restore_signals(previous)
        elapsed = time.monotonic() - t0
    _final(sink, stats, elapsed, recorder.stop_reason)
    if stats.write_error:
        print(
            f"siloquake record: RECORDING FAILED: {stats.write_error}. {stats.not_written} "
            f"payload(s) received after it were not written. {', '.join(stats.paths)} keeps "
            f"the {stats.durable_messages} messages of its complete chunks: "
            f"`siloquake info` reads it, `siloquake repair` rewrites it with an index.",
            file=sys.stderr,
            flush=True,
        )
        return 3
    return 0 if stats.messages else 1


def _install_signals(recorder: ZenohRecorder) -> dict:
    previous = {}

    def handler(signum, _frame):
        name = signal.Signals(signum).name
        if recorder.stop_event.is_set() and signum == signal.SIGINT:
            raise KeyboardInterrupt  # second Ctrl-C: stop now (the file is still closed)
        recorder.stop(f"signal {name}")

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread
            pass
    return previous


def _restore_signals(previous: dict) -> None:
    for sig, h in previous.items():
        signal.signal(sig, h)


def _final(sink: RecordingSink, stats, elapsed_s: float, reason: str) -> None:
    files = ", ".join(stats.paths)
    print(
        f"recorded {stats.messages} blocks, {stats.payload_bytes / 1e6:.2f} MB of payload in "
        f"{elapsed_s:.1f} s into {files} ({stats.file_bytes / 1e6:.2f} MB on disk); "
        f"stopped: {reason}",
        flush=True,
    )
    for line in sink.series.summary_lines():
        print(line, flush=True)
    for key, err in stats.bad_payloads.items():
        print(f"  {key}: not SampleBlock payloads, kept raw ({err})", flush=True)
    missing = sorted(k for k in sink.series.channels if not sink.has_channel_info(k))
    if missing:
        print(
            f"  {len(missing)} channel(s) without channel metadata (no publisher answered): "
            + ", ".join(missing[:5]),
            flush=True,
        )


def _run_offline(args: argparse.Namespace) -> int:
    t0 = time.monotonic()
    try:
        result = record_from_sim(
            args.out,
            args.from_sim,
            seed=args.seed,
            duration_s=args.duration,
            skip_s=args.skip,
            bin_id=args.bin_id,
            accel_rate_hz=args.accel_rate,
            block_s=args.block,
            start_ns=args.start_ns,
            truth=args.truth,
            keys=[args.keys] if args.keys != "silo/**" else None,
            compression=args.compression,
            chunk_size=args.chunk_size,
            split_every_s=args.split_every,
        )
    except (ValueError, KeyError) as exc:
        print(f"siloquake record: {exc}", file=sys.stderr)
        return 2
    s = result.stats
    print(
        f"recorded {s.messages} blocks of simulated {args.from_sim} (seed {args.seed}) in "
        f"{time.monotonic() - t0:.1f} s into {', '.join(s.paths)} "
        f"({s.file_bytes / 1e6:.2f} MB)",
        flush=True,
    )
    for line in result.summary:
        print(line, flush=True)
    return 0
