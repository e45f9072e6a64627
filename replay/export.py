"""Sample channels of a recording as uniform time series, for CSV and MATLAB (``siloquake export``).

Per sample rate, one table: a time column in s and one column per channel, samples placed on the
rate's grid by their acquisition time (block ``t0_ns`` + i / rate). A sample a channel does not
have at a grid time (a lost block, a gap, before its first or after its last block) is NaN, so
gaps stay visible and rows stay aligned. Channels of different rates are never resampled: each
rate is its own table (one CSV file per rate, one MATLAB struct per rate).

Quality: each sample carries the quality mask of the block it came in (``wire.QUALITY_BITS``:
1 saturated, 2 over range, 4 sensor fault; 0 clean or missing), a ``quality`` array beside
``data``. The drivers flag whole reads, so a flagged sample means "in a read with a flagged
sample": mask the read, not one sample.

Time origin (``time_s`` = 0): the run start of the recording's run context when there is one,
else the first exported sample; the absolute origin is given as ``t0_unix_ns``. Channels of one
rate share a row when their sample times are within half a sample period of the same grid point
(the simulated and the NI/HBM drivers stamp samples on a common grid; drifting clocks would
need resampling, which this does not do).

Memory: a table is held as float64 in memory before it is written (8 bytes x rows x channels,
about 1 GB for an hour of 16 accelerometers at 2048 S/s): export long recordings in windows
(``start_s`` / ``end_s``).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers import wire
from drivers.continuity import ContinuityTracker
from drivers.errors import SiloquakeError
from replay.mcap_reader import Recording
from replay.recovery import RecoveryReport, build_report


class ExportError(SiloquakeError, ValueError):
    """Nothing to export (no sample channel selected, empty window)."""


@dataclass
class RateTable:
    """One sample rate's table: ``time_s`` (n,), ``data`` (n, channels), NaN where missing,
    ``quality`` (n, channels) uint32, the mask of each sample's block (module notes)."""

    rate_hz: float
    keys: list[str]
    units: list[str]
    quantities: list[str]
    time_s: np.ndarray
    data: np.ndarray
    quality: np.ndarray | None = None
    missing: list[int] = field(default_factory=list)  # NaN samples per channel
    flagged: list[int] = field(default_factory=list)  # samples with a quality flag per channel

    @property
    def names(self) -> list[str]:
        """Variable names valid in MATLAB (and as CSV column stems): ``<source>_<quantity>_
        <channel>``, with the bin in front when the table holds several bins."""
        bins = {k.split("/")[1] for k in self.keys}
        out = []
        for k in self.keys:
            parts = k.split("/")[1:]
            name = "_".join(parts if len(bins) > 1 else parts[1:])
            name = re.sub(r"[^A-Za-z0-9_]", "_", name)
            if not name[:1].isalpha():
                name = "c_" + name
            out.append(name[:63])  # MATLAB's namelengthmax
        return out


@dataclass
class Export:
    source: str
    origin_ns: int
    origin: str  # "run start" or "first sample"
    tables: list[RateTable]
    report: RecoveryReport
    window_s: tuple[float | None, float | None]


def collect(
    rec: Recording,
    accept: Callable[[str], bool],
    start_s: float | None = None,
    end_s: float | None = None,
) -> Export:
    """Read every selected sample block of ``rec`` and lay it out per rate (module notes).

    ``start_s`` / ``end_s`` bound ``time_s`` (start <= t < end), None: no bound.
    Raises :class:`ExportError` when no selected sample channel has samples in the window.
    """
    per_key: dict[str, list[wire.Block]] = {}
    counts: dict[str, int] = {}
    tracker = ContinuityTracker()

    def wanted(topic: str) -> bool:
        return accept(topic) and len(topic.split("/")) == 5 and topic.split("/")[2] != "agent"

    for m in rec.messages(keys=wanted, include_raw=False):
        counts[m.key] = counts.get(m.key, 0) + 1
        if rec.record_type(m.channel_id) is not None:
            continue
        try:
            b = wire.decode_block(m.payload)
        except wire.WireError:
            continue
        tracker.observe(b)
        per_key.setdefault(b.key, []).append(b)
    report = build_report(rec, counts, tracker, accept=wanted)
    if not per_key:
        raise ExportError("no sample channel selected (check --keys)" if not counts else
                          "no readable sample block in the selection")  # fmt: skip
    runs = rec.runs()
    first = min(b.t0_ns for bl in per_key.values() for b in bl)
    run_start = runs[0].start_ns if runs and runs[0].start_ns else None
    origin, how = (
        (run_start, "run start") if run_start and run_start <= first else (first, "first sample")
    )
    by_rate: dict[float, list[str]] = {}
    for key, bl in sorted(per_key.items()):
        by_rate.setdefault(float(bl[0].sample_rate_hz), []).append(key)
    tables = []
    span = (math.inf, -math.inf)  # of all selected samples, s from the origin
    for fs, keys in sorted(by_rate.items(), reverse=True):
        period_ns = 1e9 / fs
        placed = []
        k_lo, k_hi = math.inf, -math.inf
        for key in keys:
            items = []
            for b in per_key[key]:
                if b.sample_rate_hz != fs:
                    continue  # a rate change mid-channel: only the channel's first rate
                k0 = round((b.t0_ns - origin) / period_ns)
                items.append((k0, np.asarray(b.samples, dtype=np.float64), int(b.quality)))
                k_lo, k_hi = min(k_lo, k0), max(k_hi, k0 + b.n)
            placed.append(items)
        span = (min(span[0], k_lo / fs), max(span[1], k_hi / fs))
        if start_s is not None:
            k_lo = max(k_lo, math.ceil(start_s * fs - 1e-9))
        if end_s is not None:
            k_hi = min(k_hi, math.ceil(end_s * fs - 1e-9))
        if k_hi <= k_lo:
            continue
        n = int(k_hi - k_lo)
        data = np.full((n, len(keys)), np.nan)
        quality = np.zeros((n, len(keys)), np.uint32)
        for c, items in enumerate(placed):
            for k0, x, q in items:
                a, z = max(k0, k_lo), min(k0 + x.size, k_hi)
                if z > a:
                    data[a - k_lo : z - k_lo, c] = x[a - k0 : z - k0]
                    quality[a - k_lo : z - k_lo, c] = q
        b0 = [per_key[k][0] for k in keys]
        tables.append(
            RateTable(
                rate_hz=fs,
                keys=keys,
                units=[b.unit for b in b0],
                quantities=[b.quantity for b in b0],
                time_s=(np.arange(n) + k_lo) / fs,
                data=data,
                quality=quality,
                missing=[int(v) for v in np.isnan(data).sum(axis=0)],
                flagged=[int(v) for v in np.count_nonzero(quality, axis=0)],
            )
        )
    if not tables:
        raise ExportError(
            f"no samples in the window {start_s}-{end_s} s: the selected channels span "
            f"{span[0]:.3f}-{span[1]:.3f} s from the {how}"
        )
    return Export(rec.source, int(origin), how, tables, report, (start_s, end_s))


def write_csv(path: str, table: RateTable) -> None:
    """One header row (``time_s`` then ``<key> [<unit>]``), one row per grid time, ``NaN``
    where a channel has no sample; times with 9 decimals (ns), samples with 9 significant
    digits (float32 samples round-trip exactly). A channel with flagged samples gets a
    ``<key> quality`` column (the integer mask) right after its own; clean channels none."""
    header, columns, fmt = ["time_s"], [table.time_s], ["%.9f"]
    for c, (key, unit) in enumerate(zip(table.keys, table.units, strict=True)):
        header.append(f"{key} [{unit}]")
        columns.append(table.data[:, c])
        fmt.append("%.9g")
        if table.flagged and table.flagged[c]:
            header.append(f"{key} quality")
            columns.append(table.quality[:, c])
            fmt.append("%d")
    with open(path, "w", newline="") as f:
        f.write(",".join(header) + "\n")
        np.savetxt(f, np.column_stack(columns), fmt=fmt, delimiter=",")


def mat_struct(export: Export, table: RateTable) -> dict:
    """The MATLAB struct of one table (``scipy.io.savemat`` turns a dict into a struct)."""
    out: dict = {
        "time_s": table.time_s.reshape(-1, 1),
        "sample_rate_hz": table.rate_hz,
        "t0_unix_ns": float(export.origin_ns),
        "time_origin": export.origin,
        "keys": np.array(table.keys, dtype=object).reshape(-1, 1),
        "units": np.array(table.units, dtype=object).reshape(-1, 1),
        "quantities": np.array(table.quantities, dtype=object).reshape(-1, 1),
        "names": np.array(table.names, dtype=object).reshape(-1, 1),
        "data": table.data,
        "quality": table.quality,
        "quality_bits": dict(wire.QUALITY_BITS),
    }
    for c, name in enumerate(table.names):
        out[name] = table.data[:, c].reshape(-1, 1)
        out[f"{name}_unit"] = table.units[c]
    return out


def rate_name(rate_hz: float) -> str:
    """``fs2048`` / ``fs2400`` / ``fs10`` / ``fs0_5``: a valid MATLAB name for a rate."""
    return "fs" + f"{rate_hz:g}".replace(".", "_")
