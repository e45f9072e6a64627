"""``siloquake import``: logged TDMS, MDF4 and CSV files into a siloquake MCAP recording."""

from __future__ import annotations

import argparse
import sys
import time

from drivers.channel_map import MapError, load_map, merge_maps
from drivers.wire import WireError
from replay.importers import LogImportError, import_logs, parse_start
from replay.mcap_writer import COMPRESSIONS, RecordingError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "import",
        description=(
            "Read NI TDMS (npTDMS), HBM catman MDF4 (asammdf) or CSV logs and write one MCAP "
            "recording with the same channels, metadata and run context as a live run, on the "
            "files' own clock (TDMS wf_start_time/wf_increment, the MDF start time and time "
            "channels, a CSV time column from --start). --map names and scales the channels "
            "(the format of `siloquake acquire --map`); without it they keep the files' names, "
            "units and rates. Several files of the same channels make one series. "
            "docs/acquisition.md."
        ),
    )
    p.add_argument("files", nargs="+", metavar="FILE", help=".tdms, .mf4/.mdf or .csv/.txt")
    p.add_argument("-o", "--output", required=True, metavar="OUT.mcap", help="recording to write")
    p.add_argument(
        "--map",
        action="append",
        default=None,
        metavar="FILE.toml",
        help="channel map, repeatable (e.g. the NI and the HBM map of a bin)",
    )
    p.add_argument("--bin-id", default=None, help="bin identifier (default: the map's, or tlo1)")
    p.add_argument("--block", type=float, default=None, metavar="S", help="block duration (0.1)")
    p.add_argument(
        "--start",
        default=None,
        metavar="ISO8601",
        help="start of a CSV log whose time column is relative (e.g. 2025-03-01T08:00:00Z)",
    )
    p.add_argument(
        "--accept-truncated",
        action="store_true",
        help="import the readable part of a file cut short (by default it is refused)",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--compression", choices=tuple(COMPRESSIONS), default="zstd")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    t0 = time.monotonic()
    try:
        cmap = merge_maps([load_map(m) for m in args.map]) if args.map else None
        start = parse_start(args.start) if args.start else None
        if args.block is not None and not 0 < args.block <= 10:
            raise ValueError(f"--block must be in (0, 10] s, got {args.block}")
        result = import_logs(
            args.files,
            args.output,
            cmap,
            bin_id=args.bin_id,
            block_s=args.block,
            start_ns=start,
            force=args.force,
            accept_truncated=args.accept_truncated,
            compression=args.compression,
        )
    except (LogImportError, MapError, WireError, RecordingError, ValueError) as exc:
        print(f"siloquake import: {exc}", file=sys.stderr)
        return 2
    for note in result.notes:
        print(f"  {note}")
    span = (result.end_ns - result.start_ns) / 1e9
    print(
        f"imported {len(args.files)} file(s): {len(result.channels)} channel(s), {span:.1f} s, "
        f"{result.blocks} blocks into {result.output} in {time.monotonic() - t0:.1f} s"
    )
    for c in result.channels:
        print(f"  {c.key}  {c.sample_rate_hz:.6g} S/s  {c.unit}")
    for line in result.summary:
        print(f"  {line}")
    return 0
