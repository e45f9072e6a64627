"""``siloquake export``: sample channels of a recording as CSV or MATLAB (``replay.export``)."""

from __future__ import annotations

import argparse
import json
import os
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "export",
        description=(
            "Write the sample channels of a recording as a table per sample rate: a time "
            "column in s and one column per channel with its unit; samples a channel lacks "
            "(lost blocks, gaps) are NaN; samples in a read the driver flagged (saturated, over "
            "range, sensor fault) carry its quality mask. CSV: one file per rate (OUT itself "
            "when there is one rate, else OUT_<rate>Hz.csv). MAT (scipy.io.savemat, MATLAB 5 "
            "format): one file, one struct per rate (fs2048, fs2400, ...). Damaged or "
            "truncated recordings are exported as far as they are readable, with the recovery "
            "report on stderr."
        ),
    )
    p.add_argument("input", metavar="FILE.mcap", help="recording")
    p.add_argument("--format", choices=("csv", "mat"), required=True, help="output format")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="output file")
    p.add_argument(
        "--start", type=float, default=None, metavar="S",
        help="first time exported, s on the exported time axis (default: from the beginning)",
    )  # fmt: skip
    p.add_argument(
        "--end", type=float, default=None, metavar="S",
        help="export times before S s (default: to the end)",
    )  # fmt: skip
    p.add_argument(
        "--keys", action="append", default=None, metavar="KEYEXPR",
        help="only channels matching this Zenoh key expression (repeatable; default: all "
        "sample channels)",
    )  # fmt: skip
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.set_defaults(func=run)


def _outputs(output: str, fmt: str, rates: list[float]) -> list[str]:
    if fmt == "mat" or len(rates) == 1:
        return [output]
    stem, ext = os.path.splitext(output)
    return [f"{stem}_{rate:g}Hz{ext or '.csv'}" for rate in rates]


def run(args: argparse.Namespace) -> int:
    prog = "siloquake export"
    from replay.keys import KeyExprError, KeyFilter

    try:
        accept = KeyFilter(args.keys)
        for name in ("start", "end"):
            v = getattr(args, name)
            if v is not None and not (v == v and abs(v) != float("inf")):
                raise ValueError(f"--{name} must be a finite number of seconds, got {v}")
        if args.start is not None and args.end is not None and not args.end > args.start:
            raise ValueError(f"--end ({args.end} s) must be after --start ({args.start} s)")
    except (KeyExprError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if os.path.abspath(args.output) == os.path.abspath(args.input):
        print(f"{prog}: the output would overwrite the input {args.input}", file=sys.stderr)
        return 2
    out_dir = os.path.dirname(os.path.abspath(args.output))
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        print(f"{prog}: cannot create the output folder {out_dir}: {exc}", file=sys.stderr)
        return 2

    from replay.export import ExportError, collect, mat_struct, rate_name, write_csv
    from replay.mcap_reader import Recording, RecordingReadError
    from replay.recovery import format_report

    try:
        rec = Recording(args.input)
    except RecordingReadError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    with rec:
        if rec.recovery.status == "not-mcap":
            print(f"{prog}: {args.input}: not an MCAP recording", file=sys.stderr)
            return 2
        try:
            export = collect(rec, accept, args.start, args.end)
        except ExportError as exc:
            print(f"{prog}: {args.input}: {exc}", file=sys.stderr)
            return 2
        account = format_report(export.report, start_ns=rec.start_ns)
    paths = _outputs(args.output, args.format, [t.rate_hz for t in export.tables])
    existing = [p for p in paths if os.path.exists(p)]
    if existing and not args.force:
        print(f"{prog}: {', '.join(existing)} exists; use --force to overwrite", file=sys.stderr)
        return 2
    if os.path.abspath(args.input) in map(os.path.abspath, paths):
        print(f"{prog}: an output would overwrite the input {args.input}", file=sys.stderr)
        return 2
    written = []
    try:
        if args.format == "csv":
            for path, table in zip(paths, export.tables, strict=True):
                _atomic(path, lambda tmp, t=table: write_csv(tmp, t))
                written.append(path)
        else:
            import scipy.io

            from drivers import wire

            info = {
                "source": os.path.basename(args.input),
                "software_version": wire.software_version(),
                "t0_unix_ns": float(export.origin_ns),
                "time_origin": export.origin,
                "gaps": "NaN where a channel has no sample",
                "quality": "mask of each sample's block, bits in quality_bits; 0 clean",
                "recovery": account,
                "rates_hz": [t.rate_hz for t in export.tables],
            }
            mdict = {rate_name(t.rate_hz): mat_struct(export, t) for t in export.tables}
            mdict["export_info"] = info

            def save(tmp: str) -> None:
                with open(tmp, "wb") as f:
                    scipy.io.savemat(f, mdict, do_compression=True, oned_as="column")

            _atomic(paths[0], save)
            written.append(paths[0])
    except OSError as exc:
        print(f"{prog}: cannot write {args.output}: {exc}", file=sys.stderr)
        return 2
    report = export.report
    if not report.intact:
        print(f"{prog}: warning: {account}", file=sys.stderr)
    summary = {
        "source": args.input,
        "format": args.format,
        "outputs": [
            {
                "path": path,
                "rate_hz": t.rate_hz,
                "rows": int(t.time_s.size),
                "start_s": float(t.time_s[0]),
                "end_s": float(t.time_s[-1] + 1.0 / t.rate_hz),
                "channels": t.keys,
                "units": t.units,
                "nan_samples": t.missing,
                "flagged_samples": t.flagged,
                **({"struct": rate_name(t.rate_hz)} if args.format == "mat" else {}),
            }
            for path, t in zip(
                paths if args.format == "csv" else paths * len(export.tables),
                export.tables,
                strict=True,
            )
        ],
        "time_origin": export.origin,
        "t0_unix_ns": export.origin_ns,
        "window_s": list(export.window_s),
        "recovery": report.to_dict(),
    }
    try:
        _print_summary(summary, args.json)
    except BrokenPipeError:  # e.g. `siloquake export ... --json | head`
        sys.stderr.close()
    return 1 if report.data_lost else 0


def _print_summary(summary: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary, indent=2))
    else:
        for o in summary["outputs"]:
            gaps, flagged = sum(o["nan_samples"]), sum(o["flagged_samples"])
            print(
                f"wrote {o['path']}" + (f" ({o['struct']})" if "struct" in o else "")
                + f": {len(o['channels'])} channel(s) at {o['rate_hz']:g} S/s, {o['rows']} rows "
                f"({o['start_s']:.3f}-{o['end_s']:.3f} s)"
                + (f", {gaps} missing sample(s) as NaN" if gaps else "")
                + (f", {flagged} flagged sample(s) (quality column)" if flagged else "")
            )  # fmt: skip


def _atomic(path: str, write) -> None:
    """``write(tmp)`` then rename onto ``path``: an interrupted export leaves no half file."""
    tmp = os.path.join(
        os.path.dirname(os.path.abspath(path)), f".{os.path.basename(path)}.tmp-{os.getpid()}"
    )
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
