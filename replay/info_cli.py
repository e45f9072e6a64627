"""``siloquake info``: what a recording holds (works on truncated files too)."""

from __future__ import annotations

import argparse
import sys

from replay.info import describe, format_text, to_json
from replay.keys import KeyFilter
from replay.mcap_reader import RecordingReadError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "info",
        description=(
            "Describe one or more recordings: status (complete / truncated / damaged and how "
            "much was recovered), duration, channels with rates and message counts, gaps "
            "recomputed from the blocks' sequence numbers, run context and sensor table."
        ),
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
    p.add_argument(
        "--verify",
        action="store_true",
        help="check the hash chain of the alert records (an agent journal): exit status 1 if "
        "a record was removed, inserted or altered",
    )
    p.set_defaults(func=run)


def _verify(files: list[str]) -> int:
    from replay.verify import verify_journal

    code = 0
    for path in files:
        try:
            problems, notes = verify_journal(path)
        except (RecordingReadError, OSError) as exc:
            print(f"siloquake info: {exc}", file=sys.stderr)
            code = 2
            continue
        print(f"{path}: {'JOURNAL BROKEN' if problems else 'journal chain intact'}")
        for line in [*problems, *notes]:
            print(f"  {line}")
        code = max(code, 1 if problems else 0)
    return code


def run(args: argparse.Namespace) -> int:
    KeyFilter(args.keys)  # a bad expression: one line from agent.cli, exit 2
    if args.verify:
        return _verify(args.files)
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
