"""``siloquake record``: Zenoh streams (or the simulator directly) into crash-safe MCAP files."""

from __future__ import annotations

import argparse
import contextlib
import glob
import json
import math
import os
import signal
import sys
import time

from drivers import wire
from drivers.outputs import OutputError, check_output, partial_path
from drivers.sim_drivers import cli_message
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
    part_path,
    read_alert_history,
    record_from_sim,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "record",
        description=(
            "Write every block received on the selected key expressions into an MCAP file: one "
            "channel per key, protobuf schema embedded, log time = receive time, publish time = "
            "acquisition time of the block's first sample; channel metadata and run context as "
            "metadata records. Small chunks, flushed often: a killed recorder loses at most "
            "--flush-every seconds. Ctrl-C / SIGTERM stop cleanly (summary, index, continuity "
            "report). With --from-sim, records a simulated run straight from the simulator, "
            "without Zenoh, reproducibly. The file is written as OUT.mcap.partial and renamed "
            "to OUT.mcap when it is closed cleanly; after a kill the .partial is what there "
            "is (siloquake info reads it, siloquake repair fixes it). An existing OUT.mcap is "
            "replaced only with --force."
        ),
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
        help="stop after S seconds of wall clock (default: at Ctrl-C / SIGTERM); with "
        "--from-sim: simulated seconds (default: the scenario's duration)",
    )
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=None,
        metavar="S",
        help="stop when no block arrived for S seconds after the first one (default: never)",
    )
    p.add_argument(
        "--split-every",
        type=float,
        default=None,
        metavar="S",
        help="start a new file every S seconds of log time (default: one file)",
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
        "--json",
        action="store_true",
        help="print the final summary as one JSON object on stdout (everything else on stderr)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing OUT.mcap")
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
        help="record this simulator scenario (name, see `siloquake sim --list`, or .toml file) "
        "directly",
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
        "--accel-rate",
        type=float,
        default=None,
        metavar="HZ",
        help="NI-9234 sample rate, S/s (default: the scenario's set-up, 2048; EOM set-ups 2400)",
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
    for name in ("duration", "idle_timeout", "split_every", "flush_every", "status_every", "skip"):
        v = getattr(args, name)
        if v is not None and not math.isfinite(v):
            raise ValueError(f"--{name.replace('_', '-')} must be finite, got {v}")
    if args.status_every < 0:
        raise ValueError(f"--status-every must not be negative, got {args.status_every}")
    wire.check_name("bin_id", args.bin_id)
    if args.from_sim:
        from drivers.scenarios import get_scenario

        get_scenario(args.from_sim)
    _check_outputs(args)


def _check_outputs(args: argparse.Namespace) -> None:
    """Nothing is overwritten without --force, and a killed run's .partial never."""
    if args.split_every is None:
        check_output(args.out, force=args.force, partial=True)
        return
    first = part_path(args.out, 0)
    check_output(first, force=args.force, partial=True)
    stem, ext = os.path.splitext(args.out)
    pattern = f"{glob.escape(stem)}_[0-9][0-9][0-9]{ext or '.mcap'}"
    parts = sorted(glob.glob(pattern) + glob.glob(pattern + ".partial"))
    if parts and not args.force:
        raise OutputError(
            f"parts of an earlier recording exist ({', '.join(parts[:3])}"
            f"{', ...' if len(parts) > 3 else ''}): choose another name or pass --force"
        )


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
    console = sys.stderr if args.json else sys.stdout
    say = (
        (lambda line: None) if args.quiet else (lambda line: print(line, file=console, flush=True))
    )
    try:  # an unreadable history file is an error before anything is created
        history = read_alert_history(args.history_from)
    except (RecordingReadError, OSError) as exc:
        print(f"siloquake record: {exc}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    # As the agent does: wait (until Ctrl-C) for the publisher or router to listen; the file
    # is created only once the session is open, so a recorder that never joins writes nothing.
    with contextlib.ExitStack() as stack:
        try:
            with contextlib.redirect_stdout(console):  # its "waiting for ..." line
                # a refused login is not a publisher that is not up yet: said at once
                session = stack.enter_context(
                    open_session(options, wait_s=math.inf, retry_refused=False)
                )
        except KeyboardInterrupt:
            print("siloquake record: interrupted before anything was recorded", file=sys.stderr)
            return 130
        try:
            sink = RecordingSink(
                args.out,
                split_every_s=args.split_every,
                mode="zenoh",
                selector=args.keys,
                compression=args.compression,
                chunk_size=args.chunk_size,
                flush_every_s=args.flush_every,
                fsync=not args.no_fsync,
                partial=True,
                force=args.force,
            )
        except RecordingError as exc:
            print(f"siloquake record: {exc}", file=sys.stderr)
            return 2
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
        out = sink.stats.paths[-1]
        ready = (
            f"recording {args.keys} from {options.listen + options.connect} into "
            f"{partial_path(out)} (renamed {os.path.basename(out)} at a clean stop; "
            f"{args.compression}, {args.chunk_size // 1024} KiB chunks, flush every "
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
    status = 3 if stats.write_error else (0 if stats.messages else 1)
    _final(sink, stats, elapsed, recorder.stop_reason, console)
    if stats.write_error:
        print(
            f"siloquake record: RECORDING FAILED: {stats.write_error}. {stats.not_written} "
            f"payload(s) received after it were not written. {', '.join(stats.paths)} keeps "
            f"the {stats.durable_messages} messages of its complete chunks: "
            f"`siloquake info` reads it, `siloquake repair` rewrites it with an index.",
            file=sys.stderr,
            flush=True,
        )
    elif not stats.messages:
        print("siloquake record: nothing was received: no block recorded", file=sys.stderr)
    if args.json:
        print(json.dumps(_summary(sink, stats, elapsed, recorder.stop_reason, status)), flush=True)
    return status


def _summary(sink: RecordingSink, stats, elapsed_s: float, reason: str, status: int) -> dict:
    """The --json summary (sizes in bytes, times in s)."""
    chans = sink.series.channels
    return {
        "command": "record",
        "exit_status": status,
        "paths": list(stats.paths),
        "messages": stats.messages,
        "payload_bytes": stats.payload_bytes,
        "file_bytes": stats.file_bytes,
        "elapsed_s": round(elapsed_s, 3),
        "stop_reason": reason,
        "channels": len(chans),
        "dropped_blocks": sum(c.missing_blocks for c in chans.values()),
        "out_of_order": sum(c.out_of_order for c in chans.values()),
        "restarts": sum(c.restarts for c in chans.values()),
        "raw_payload_keys": sorted(stats.bad_payloads),
        "channels_without_metadata": sorted(k for k in chans if not sink.has_channel_info(k)),
        "write_error": stats.write_error,
        "durable_messages": stats.durable_messages if stats.write_error else stats.messages,
        "not_renamed": list(stats.not_renamed),
    }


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


def _final(sink: RecordingSink, stats, elapsed_s: float, reason: str, console) -> None:
    files = ", ".join(stats.paths)
    lines = [
        f"recorded {stats.messages} blocks, {stats.payload_bytes / 1e6:.2f} MB of payload in "
        f"{elapsed_s:.1f} s into {files} ({stats.file_bytes / 1e6:.2f} MB on disk); "
        f"stopped: {reason}"
    ]
    lines += sink.series.summary_lines()
    lines += [f"  {key}: not SampleBlock payloads, kept raw ({err})"
              for key, err in stats.bad_payloads.items()]  # fmt: skip
    lines += [f"  {note}" for note in stats.not_renamed]
    missing = sorted(k for k in sink.series.channels if not sink.has_channel_info(k))
    if missing:
        lines.append(
            f"  {len(missing)} channel(s) without channel metadata (no publisher answered): "
            + ", ".join(missing[:5])
        )
    for line in lines:
        print(line, file=console, flush=True)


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
            force=args.force,
        )
    except (ValueError, KeyError) as exc:
        print(f"siloquake record: {cli_message(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("siloquake record: interrupted (the file holds what was simulated)", file=sys.stderr)
        return 130
    s = result.stats
    console = sys.stderr if args.json else sys.stdout
    elapsed = time.monotonic() - t0
    print(
        f"recorded {s.messages} blocks of simulated {args.from_sim} (seed {args.seed}) in "
        f"{elapsed:.1f} s into {', '.join(s.paths)} ({s.file_bytes / 1e6:.2f} MB)",
        file=console,
        flush=True,
    )
    for line in result.summary:
        print(line, file=console, flush=True)
    if args.json:
        doc = _summary(result.sink, s, elapsed, "end of simulated run", 0)
        print(json.dumps(doc), flush=True)
    return 0
