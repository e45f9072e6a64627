"""``siloquake replay``: republish a recording on Zenoh with its original timing."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys

from drivers.publisher import parse_speed, wait_for_subscriber
from drivers.transport import TransportError, add_zenoh_arguments, open_session, options_from_args
from replay.keys import KeyExprError, KeyFilter
from replay.mcap_reader import Recording, RecordingReadError
from replay.player import Player, ProgressBar
from replay.recovery import check, format_report


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay",
        help="republish a recording on its original key expressions and timing",
        description=(
            "Publish the blocks of one recording (or of the parts of a split recording, in "
            "order) on their original key expressions, bytes unchanged, with the recorded "
            "intervals between blocks (scaled by --speed). Channel metadata and the run context "
            "are served as recorded, marked is_replay = true. Truncated files (killed recorder) "
            "are played as far as they are readable."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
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
        help="begin S seconds after the first recorded block (None: at the beginning)",
    )
    p.add_argument(
        "--end",
        type=float,
        default=None,
        metavar="S",
        help="stop S seconds after the first recorded block (None: at the end)",
    )
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.add_argument(
        "--keys",
        action="append",
        default=None,
        metavar="KEYEXPR",
        help="replay only keys matching this Zenoh key expression (repeatable; None: everything)",
    )
    p.add_argument(
        "--wait-subscriber",
        type=float,
        default=5.0,
        metavar="S",
        help="wait up to S seconds for a subscriber before playing (0: don't wait)",
    )
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bar (it is shown only on a terminal anyway)",
    )
    add_zenoh_arguments(p, role="publisher")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        speed = parse_speed(args.speed)
        KeyFilter(args.keys)
        options = options_from_args(args)
        options.config()  # checks the options and reads --zenoh-config, with a clear error
        if args.wait_subscriber < 0:
            raise ValueError(f"--wait-subscriber must not be negative, got {args.wait_subscriber}")
    except (ValueError, TransportError, KeyExprError) as exc:
        print(f"siloquake replay: {exc}", file=sys.stderr)
        return 2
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
        if not args.no_progress:
            player.progress = ProgressBar(player.total_s)
        print(
            f"replaying {', '.join(os.path.basename(p) for p in args.inputs)} "
            f"({player.total_s:.1f} s) at speed {args.speed} on "
            f"{options.listen + options.connect}",
            flush=True,
        )
        player.prepare()
        if args.wait_subscriber > 0 and (key := _first_key(recordings, player)) is not None:
            wait_for_subscriber(session, key, args.wait_subscriber)
        previous = signal.signal(signal.SIGTERM, lambda *_: player.stop())
        try:
            stats = player.run()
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
    return 0 if stats.messages and not lost else 1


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
