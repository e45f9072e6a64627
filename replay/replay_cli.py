"""``siloquake replay``: republish a recording on Zenoh with its original timing."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import time

from drivers.cli_help import allow_negative_numbers
from drivers.publisher import parse_speed, wait_for_subscriber
from drivers.transport import TransportError, add_zenoh_arguments, open_session, options_from_args
from replay.keys import KeyExprError, KeyFilter
from replay.mcap_reader import Recording, RecordingReadError
from replay.player import Player, ProgressBar
from replay.recovery import check, format_report


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay",
        description=(
            "Publish the blocks of one recording (or of the parts of a split recording, in "
            "order) on their original key expressions, bytes unchanged, with the recorded "
            "intervals between blocks (scaled by --speed). Channel metadata and the run context "
            "are served as recorded, marked is_replay = true. Truncated files (killed recorder) "
            "are played as far as they are readable."
        ),
    )
    p.add_argument("inputs", nargs="+", metavar="IN.mcap", help="recording(s), played in order")
    p.add_argument(
        "--speed",
        default="1",
        metavar="X|max",
        help="1 = original timing, 10 = ten times faster, max = as fast as "
        "subscribers take the blocks",
    )
    p.add_argument(
        "--start",
        type=float,
        default=None,
        metavar="S",
        help="begin S seconds after the first recorded block (default: at the beginning)",
    )
    p.add_argument(
        "--end",
        type=float,
        default=None,
        metavar="S",
        help="stop S seconds after the first recorded block (default: at the end)",
    )
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.add_argument(
        "--keys",
        action="append",
        default=None,
        metavar="KEYEXPR",
        help="replay only keys matching this Zenoh key expression (repeatable; default: "
        "every data channel)",
    )
    p.add_argument(
        "--wait-subscriber",
        type=float,
        default=5.0,
        metavar="S",
        help="wait up to S seconds for a subscriber before playing (0: don't wait)",
    )
    p.add_argument(
        "--linger",
        type=float,
        default=0.0,
        metavar="S",
        help="keep answering metadata queries this long after the last block (late subscribers)",
    )
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bar (it is shown only on a terminal anyway)",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print the final summary as one JSON object on stdout (everything else on stderr)",
    )
    add_zenoh_arguments(p, role="publisher")
    allow_negative_numbers(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        speed = parse_speed(args.speed)
        KeyFilter(args.keys)
        options = options_from_args(args)
        options.config()  # checks the options and reads --zenoh-config, with a clear error
        if not (math.isfinite(args.wait_subscriber) and args.wait_subscriber >= 0):
            raise ValueError(f"--wait-subscriber must not be negative, got {args.wait_subscriber}")
        if not (math.isfinite(args.linger) and args.linger >= 0):
            raise ValueError(f"--linger must not be negative, got {args.linger}")
        for name in ("start", "end"):
            v = getattr(args, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ValueError(f"--{name} must be a number of seconds >= 0, got {v}")
        if args.start is not None and args.end is not None and not args.end > args.start:
            raise ValueError(f"--end ({args.end:g} s) must be after --start ({args.start:g} s)")
    except (ValueError, TransportError, KeyExprError) as exc:
        print(f"siloquake replay: {exc}", file=sys.stderr)
        return 2
    console = sys.stderr if args.json else sys.stdout
    with contextlib.ExitStack() as stack:
        recordings = []
        damaged = []  # reports of inputs that are not intact
        for path in args.inputs:
            try:
                rec = stack.enter_context(Recording(path))
            except RecordingReadError as exc:
                print(f"siloquake replay: {exc}", file=sys.stderr)
                return 2
            report = check(rec)
            if report is not None and report.status == "not-mcap":
                print(f"siloquake replay: {format_report(report)}", file=sys.stderr)
                return 2
            if report is not None:
                damaged.append(report)
                print(
                    f"siloquake replay: warning: {format_report(report, start_ns=rec.start_ns)}",
                    file=sys.stderr,
                    flush=True,
                )
            recordings.append(rec)
        problem = _window_problem(recordings, args)
        if problem:
            print(f"siloquake replay: {problem}", file=sys.stderr)
            return 2
        session = stack.enter_context(open_session(options))
        try:
            player = stack.enter_context(
                Player(
                    session,
                    recordings,
                    keys=args.keys,
                    speed=speed,
                    start_s=args.start,
                    end_s=args.end,
                    loop=args.loop,
                )
            )
        except ValueError as exc:
            print(f"siloquake replay: {exc}", file=sys.stderr)
            return 2
        key = _first_key(recordings, player)
        if key is None:
            print(
                "siloquake replay: nothing to replay: no data message "
                + ("matches --keys " + " ".join(args.keys) if args.keys else "in the file(s)")
                + (" in the window --start/--end" if args.start or args.end else ""),
                file=sys.stderr,
            )
            return 2
        if not args.no_progress:
            player.progress = ProgressBar(player.total_s)
        print(
            f"replaying {', '.join(os.path.basename(p) for p in args.inputs)} "
            f"({player.total_s:.1f} s) at speed {args.speed} on "
            f"{options.listen + options.connect}",
            file=console,
            flush=True,
        )
        player.prepare()
        if args.wait_subscriber > 0:
            wait_for_subscriber(session, key, args.wait_subscriber)
        previous = signal.signal(signal.SIGTERM, lambda *_: player.stop())
        try:
            stats = player.run()
            if args.linger > 0:  # the metadata queryables stay up meanwhile
                time.sleep(args.linger)
        except KeyboardInterrupt:
            player.stop()
            print("\ninterrupted", file=sys.stderr)
            return 130
        finally:
            signal.signal(signal.SIGTERM, previous)
    print(
        f"replayed {stats.messages} blocks ({stats.payload_bytes / 1e6:.2f} MB, "
        f"{stats.played_s:.1f} s of recording) in {stats.wall_s:.1f} s"
        + (f", {stats.loops} loops" if stats.loops > 1 else ""),
        file=console,
        flush=True,
    )
    for p in stats.problems[:5]:
        print(f"  {p}", file=sys.stderr)
    lost = [r for r in damaged if r.data_lost]
    if lost:
        print(
            f"siloquake replay: {len(lost)} input(s) had lost data ("
            + "; ".join(_lost_text(r) for r in lost)
            + "): what was readable was replayed",
            file=sys.stderr,
        )
    status = 0 if stats.messages and not lost else 1
    if not stats.messages:
        print("siloquake replay: no block was published", file=sys.stderr)
    if args.json:
        doc = {
            "command": "replay",
            "exit_status": status,
            "inputs": list(args.inputs),
            "recovery": {
                p: r.recovery.status for p, r in zip(args.inputs, recordings, strict=True)
            },
            "messages": stats.messages,
            "payload_bytes": stats.payload_bytes,
            "played_s": round(stats.played_s, 6),
            "wall_s": round(stats.wall_s, 3),
            "loops": stats.loops,
            "problems": list(stats.problems),
            "inputs_with_lost_data": [r.source for r in lost],
        }
        print(json.dumps(doc), flush=True)
    return status


def _window_problem(recordings, args: argparse.Namespace) -> str:
    """Why --start/--end select nothing of these recordings ("" when they are fine)."""
    starts = [r.start_ns for r in recordings if r.start_ns is not None]
    ends = [r.end_ns for r in recordings if r.end_ns is not None]
    if not starts or not ends:
        return "nothing to replay: the file(s) hold no readable message"
    length_s = (max(ends) - min(starts)) / 1e9
    if args.start is not None and args.start >= length_s:
        return (
            f"--start {args.start:g} s is at or past the end of the recording "
            f"({length_s:.1f} s from its first message)"
        )
    return ""


def _lost_text(report) -> str:
    n = report.messages_lost
    return f"{os.path.basename(report.source)}: " + (
        f"{n} messages, {report.blocks_lost} blocks" if n is not None else "tail after the cut"
    )


def _first_key(recordings, player: Player) -> str | None:
    """Key of the first message the player will publish."""
    for rec in recordings:
        for m in rec.messages(keys=player.accept, start_ns=player.start_ns, end_ns=player.end_ns):
            return m.key
    return None
