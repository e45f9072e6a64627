"""``siloquake repair``: rewrite a truncated or damaged recording into a valid MCAP file."""

from __future__ import annotations

import argparse
import signal
import sys

from drivers.outputs import PARTIAL_SUFFIX
from replay.mcap_reader import RecordingReadError
from replay.mcap_writer import COMPRESSIONS
from replay.repair import RepairError, default_output, repair


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "repair",
        description=(
            "Copy everything still readable (messages of all intact chunks, metadata, channel "
            "definitions; bytes and timestamps unchanged) into a new indexed MCAP file with a "
            "siloquake.repair record saying what was lost. The input is left untouched unless "
            "--in-place."
        ),
    )
    p.add_argument("input", metavar="IN.mcap")
    p.add_argument(
        "-o",
        "--output",
        default=None,
        metavar="OUT.mcap",
        help="output file (default: IN.repaired.mcap; for a killed recorder's OUT.mcap.partial: "
        "OUT.mcap, the name it would have had)",
    )
    p.add_argument(
        "--in-place",
        action="store_true",
        help="replace the input (only once the repaired file is complete)",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="rewrite even a complete file; overwrite an existing output",
    )
    p.add_argument(
        "--compression",
        choices=tuple(COMPRESSIONS),
        default="zstd",
        help="chunk compression of the output",
    )
    p.set_defaults(func=run)


def _default_output(path: str) -> str:
    if path.endswith(PARTIAL_SUFFIX) and len(path) > len(PARTIAL_SUFFIX):
        return path[: -len(PARTIAL_SUFFIX)]
    return default_output(path)


def run(args: argparse.Namespace) -> int:
    if args.in_place and args.output:
        print("siloquake repair: --in-place and --output exclude each other", file=sys.stderr)
        return 2
    dst = args.input if args.in_place else (args.output or _default_output(args.input))
    # SIGTERM unwinds like Ctrl-C, so the temporary file is removed (a SIGKILL's is removed by
    # the next repair of the same output).
    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        result = repair(
            args.input, dst, compression=args.compression, force=args.force, overwrite=args.force
        )
    except (RepairError, RecordingReadError) as exc:
        print(f"siloquake repair: {exc}", file=sys.stderr)
        return 2
    finally:
        signal.signal(signal.SIGTERM, previous)
    from replay.recovery import format_report

    report = result.report
    print(format_report(report))
    lost = (
        f"{report.messages_lost} message(s) could not be salvaged"
        if report.messages_lost
        else "what comes after the cut is unknown (no summary)"
        if report.messages_lost is None and report.data_lost
        else "nothing was lost"
    )
    print(
        f"wrote {result.output}: {result.messages} messages, {result.metadata_records} "
        f"metadata records, with summary and index; {lost}"
    )
    print("  continuity of the salvaged blocks:")
    for line in result.summary:
        print(f"    {line}")
    return 0
