"""``siloquake respond``: the thesis workflow of 6.5-6.7 on a CSV of masses and forces.

The help text is :data:`DESCRIPTION`; the solver is :mod:`agent.monitor.eom`.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np

from agent.monitor import eom
from drivers.cli_help import allow_negative_numbers
from drivers.errors import SiloquakeError
from drivers.outputs import OutputError, atomic_file, check_output

DESCRIPTION = """\
Reads time_s, ore_mass_kg, force_n (from DEM or from measurements), solves the equation of
silo quaking (thesis Eq 6-7) with M(t) = stationary mass + ore mass, and writes time_s,
displacement_m, velocity_m_s, acceleration_m_s2. With --scale-mass / --scale-damping /
--scale-stiffness it also reruns the same inputs with scaled stationary mass, damping ratio or
stiffness (thesis 6.7, Table 6-6) and prints peak and RMS acceleration of every variant against
the baseline. Outputs are written to a temporary file and renamed when complete; an existing
output is replaced only with --force, and an output may not be the input."""

INPUT_COLUMNS = ("time_s", "ore_mass_kg", "force_n")
OUTPUT_COLUMNS = ("time_s", "displacement_m", "velocity_m_s", "acceleration_m_s2")


class CsvInputError(SiloquakeError, ValueError):
    """The input CSV is unusable; the message names the file, line and column."""


def read_input_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read and validate IN.csv; returns (time_s, ore_mass_kg, force_n), each (N,) float64.

    Rules: a header naming at least the three columns (any order, extra columns ignored); every
    value finite; time strictly increasing; ore mass >= 0 kg; at least two rows. Errors name the
    1-based file line (the header is line 1).
    """
    path = Path(path)
    try:
        fh = path.open(newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise CsvInputError(f"{path}: cannot open ({exc.strerror})") from exc
    try:
        with fh:
            return _read_rows(path, csv.reader(fh))
    except UnicodeDecodeError as exc:
        raise CsvInputError(
            f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason}); save the CSV as UTF-8"
        ) from None
    except csv.Error as exc:
        raise CsvInputError(f"{path}: not a readable CSV: {exc}") from None


def _read_rows(path: Path, reader) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    header = next(reader, None)
    if header is None:
        raise CsvInputError(f"{path}: file is empty (expected header {','.join(INPUT_COLUMNS)})")
    names = [h.strip() for h in header]
    missing = [c for c in INPUT_COLUMNS if c not in names]
    if missing:
        raise CsvInputError(
            f"{path} line 1: missing column(s) {', '.join(missing)}; "
            f"found {', '.join(names) or 'nothing'}"
        )
    idx = [names.index(c) for c in INPUT_COLUMNS]
    cols: list[list[float]] = [[], [], []]
    prev_t = -math.inf
    line = 1
    for row in reader:
        line += 1
        if not row or all(not cell.strip() for cell in row):
            continue  # blank line
        if len(row) < len(names):
            raise CsvInputError(f"{path} line {line}: {len(row)} field(s), header has {len(names)}")
        vals = []
        for j, col in zip(idx, INPUT_COLUMNS, strict=True):
            cell = row[j].strip()
            try:
                val = float(cell)
            except ValueError:
                raise CsvInputError(
                    f"{path} line {line}: {col} = {cell!r} is not a number"
                ) from None
            if not math.isfinite(val):
                raise CsvInputError(f"{path} line {line}: {col} = {cell!r} is not finite")
            vals.append(val)
        t, ore, _ = vals
        if t <= prev_t:
            raise CsvInputError(
                f"{path} line {line}: time_s = {t} does not increase "
                f"(previous row {prev_t}); times must be strictly increasing"
            )
        if ore < 0.0:
            raise CsvInputError(f"{path} line {line}: ore_mass_kg = {ore} is negative")
        prev_t = t
        for c, v in zip(cols, vals, strict=True):
            c.append(v)
    if len(cols[0]) < 2:
        raise CsvInputError(f"{path}: need at least two data rows, found {len(cols[0])}")
    return tuple(np.asarray(c, dtype=np.float64) for c in cols)  # type: ignore[return-value]


def write_output_csv(path: str | Path, response: eom.Response) -> None:
    """Write OUT.csv with columns time_s, displacement_m, velocity_m_s, acceleration_m_s2."""
    data = np.column_stack(
        [
            response.time_s,
            response.displacement_m,
            response.velocity_m_s,
            response.acceleration_m_s2,
        ]
    )
    np.savetxt(path, data, delimiter=",", header=",".join(OUTPUT_COLUMNS), comments="", fmt="%.10g")


def _positive(text: str) -> float:
    try:
        val = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(val) and val > 0.0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive finite number")
    return val


def _nonneg(text: str) -> float:
    try:
        val = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(val) and val >= 0.0):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number >= 0")
    return val


def _finite(text: str) -> float:
    try:
        val = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(val):
        raise argparse.ArgumentTypeError(f"{text!r} must be finite")
    return val


def _damping_ratio(text: str) -> float:
    val = _nonneg(text)
    if not val < 1.0:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a damping ratio of a structure: give a fraction of critical in "
            "[0, 1) (0.02 = 2 %)"
        )
    return val


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``respond`` subcommand."""
    p = subparsers.add_parser(
        "respond",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    allow_negative_numbers(p)
    p.add_argument(
        "--input",
        required=True,
        metavar="IN.csv",
        help="CSV with columns time_s (s, strictly increasing), ore_mass_kg (kg, >= 0), "
        "force_n (N, dynamic force without the weight); required",
    )
    p.add_argument(
        "--output",
        required=True,
        metavar="OUT.csv",
        help="CSV written with time_s, displacement_m, velocity_m_s, acceleration_m_s2; required",
    )
    p.add_argument(
        "--stationary-mass",
        required=True,
        type=_positive,
        metavar="KG",
        help="stationary (structure + bin) mass in kg added to the ore mass; required "
        "(thesis Table 6-2: 175 kg model bin)",
    )
    p.add_argument(
        "--stiffness",
        required=True,
        type=_positive,
        metavar="N_PER_M",
        help="vertical support stiffness in N/m; required (Table 6-2: 4550000)",
    )
    p.add_argument(
        "--damping-ratio",
        required=True,
        type=_damping_ratio,
        metavar="Z",
        help="critical damping ratio as a fraction (0.02 = 2 %%); c = 2 Z sqrt(k M(t)); required",
    )
    p.add_argument("--y0", type=_finite, default=0.0, metavar="M",
                   help="initial displacement in m (default: 0)")  # fmt: skip
    p.add_argument("--v0", type=_finite, default=0.0, metavar="M_PER_S",
                   help="initial velocity in m/s (default: 0)")  # fmt: skip
    p.add_argument(
        "--form",
        choices=eom.FORMS,
        default="thesis",
        help="thesis: M y'' + c y' + k y = F (ore leaves with the bin's velocity); momentum: "
        "d/dt(M y') + c y' + k y = F (ore leaves at rest) (default: thesis)",
    )
    p.add_argument(
        "--scheme",
        choices=eom.SCHEMES,
        default="newmark",
        help="time integrator (default: newmark average acceleration)",
    )
    p.add_argument(
        "--rho-inf",
        type=_nonneg,
        default=0.8,
        metavar="RHO",
        help="generalized-alpha spectral radius at infinite step, 0..1 (default: 0.8)",
    )
    for name, what in (
        ("mass", "stationary mass"),
        ("damping", "damping ratio"),
        ("stiffness", "stiffness"),
    ):
        p.add_argument(
            f"--scale-{name}",
            type=_positive,
            nargs="+",
            action="extend",
            default=[],
            metavar="FACTOR",
            help=f"what-if (thesis 6.7): rerun with the {what} multiplied by FACTOR; one variant "
            "per value, may be repeated (default: none)",
        )
    p.add_argument(
        "--whatif-output",
        metavar="WHATIF.csv",
        default=None,
        help="also write the what-if table as CSV (default: only printed)",
    )
    p.add_argument(
        "--force", action="store_true", help="replace existing output files (default: refuse)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Execute ``respond``; returns 0 on success, 2 on bad input (message on stderr)."""
    try:
        outputs = [("--output", args.output)]
        if args.whatif_output:
            outputs.append(("--whatif-output", args.whatif_output))
        if len(outputs) == 2 and Path(args.output).resolve() == Path(args.whatif_output).resolve():
            raise OutputError("--output and --whatif-output are the same file")
        for option, path in outputs:
            check_output(path, force=args.force, inputs=[args.input], option=option)
        for s in args.scale_damping:
            if not args.damping_ratio * s < 1.0:
                raise eom.EomInputError(
                    f"--scale-damping {s:g} makes the damping ratio {args.damping_ratio * s:g}: "
                    "it must stay below 1"
                )
        t, ore, force = read_input_csv(args.input)
        if args.scheme == "generalized-alpha" and args.rho_inf > 1.0:
            raise eom.EomInputError(f"--rho-inf must be in [0, 1], got {args.rho_inf}")
        kw = dict(
            y0_m=args.y0, v0_m_s=args.v0, form=args.form, scheme=args.scheme, rho_inf=args.rho_inf
        )
        resp = eom.integrate_silo(
            t, ore, force, args.stationary_mass, args.stiffness, args.damping_ratio, **kw
        )
        if not np.all(np.isfinite(resp.displacement_m)):
            raise eom.EomInputError("the response diverged (non-finite values); check the inputs")
        with atomic_file(args.output, force=args.force) as tmp:
            write_output_csv(tmp, resp)
        variants = (
            [eom.WhatIfVariant(f"stationary mass x{s:g}", scale_mass=s) for s in args.scale_mass]
            + [eom.WhatIfVariant(f"damping ratio x{s:g}", scale_damping=s)
               for s in args.scale_damping]
            + [eom.WhatIfVariant(f"stiffness x{s:g}", scale_stiffness=s)
               for s in args.scale_stiffness]
        )  # fmt: skip
        peak = float(np.max(np.abs(resp.acceleration_m_s2)))
        rms = float(np.sqrt(np.mean(resp.acceleration_m_s2**2)))
        print(
            f"respond: {t.size} samples, {t[-1] - t[0]:.3f} s, form={args.form}, "
            f"scheme={args.scheme}; peak |a| = {peak:.6g} m/s^2, RMS a = {rms:.6g} m/s^2; "
            f"f_n {resp.natural_frequency_hz.min():.3g}..{resp.natural_frequency_hz.max():.3g} Hz"
            f" -> {args.output}"
        )
        if variants:
            results = eom.what_if(
                t, ore, force, args.stationary_mass, args.stiffness, args.damping_ratio,
                variants, **kw,
            )  # fmt: skip
            _print_what_if(results)
            if args.whatif_output:
                with atomic_file(args.whatif_output, force=args.force) as tmp:
                    _write_what_if(tmp, results)
    except (CsvInputError, eom.EomInputError, OutputError) as exc:
        print(f"siloquake respond: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"siloquake respond: error: {exc}", file=sys.stderr)
        return 2
    return 0


_WHATIF_COLUMNS = (
    "variant",
    "stationary_mass_kg",
    "damping_ratio",
    "stiffness_n_m",
    "peak_acceleration_m_s2",
    "rms_acceleration_m_s2",
    "peak_ratio",
    "rms_ratio",
    "peak_displacement_m",
)


def _rows(results: list[eom.WhatIfResult]) -> list[list[str]]:
    return [
        [
            r.label,
            f"{r.stationary_mass_kg:.6g}",
            f"{r.damping_ratio:.6g}",
            f"{r.stiffness_n_m:.6g}",
            f"{r.peak_acceleration_m_s2:.6g}",
            f"{r.rms_acceleration_m_s2:.6g}",
            f"{r.peak_ratio:.4f}",
            f"{r.rms_ratio:.4f}",
            f"{r.peak_displacement_m:.6g}",
        ]
        for r in results
    ]


def _print_what_if(results: list[eom.WhatIfResult]) -> None:
    rows = [list(_WHATIF_COLUMNS)] + _rows(results)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())


def _write_what_if(path: str, results: list[eom.WhatIfResult]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(_WHATIF_COLUMNS)
        w.writerows(_rows(results))
