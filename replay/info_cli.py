"""``siloquake info``: what a recording holds (works on truncated files too)."""

from __future__ import annotations

import argparse
import sys

from drivers.cli_help import HelpFormatter
from replay.info import describe, format_text, to_json
from replay.keys import KeyExprError, KeyFilter
from replay.mcap_reader import RecordingReadError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "info",
        help="duration, channels, rates, message counts, gaps and metadata of a recording",
        description=(
            "Describe one or more recordings: status (complete / truncated / damaged and how "
            "much was recovered), duration, channels with rates and message counts, gaps "
            "recomputed from the blocks' sequence numbers, run context and sensor table."
        ),
        formatter_class=HelpFormatter,
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="MCAP recording(s)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument(
        "--keys",
        action="append",
        default=None,
        metavar="KEYEXPR",
        help="only channels matching this key expression (repeatable; None: all)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        KeyFilter(args.keys)
    except KeyExprError as exc:
        print(f"siloquake info: {exc}", file=sys.stderr)
        return 2
    reports, code = [], 0
    for path in args.files:
        try:
            reports.append(describe(path, keys=args.keys))
        except RecordingReadError as exc:
            print(f"siloquake info: {exc}", file=sys.stderr)
            code = 2
    try:
        if args.json:
            if reports:
                print(to_json(reports))
        else:
            print("\n\n".join(format_text(r) for r in reports))
    except BrokenPipeError:  # e.g. `siloquake info FILE | head`
        sys.stderr.close()
    if any(r["status"] == "not-mcap" for r in reports):
        code = 2
    return code
