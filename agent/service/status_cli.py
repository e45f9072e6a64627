"""``siloquake status``: the fleet view, every bin's state, mass, flow and listed alerts.

Bins are discovered on Zenoh, nothing is configured here: every running agent answers a query on
``silo/<bin>/agent/status`` (``wire.status_key``) with a ``BinStatus`` record made on its own loop,
and every running set of drivers answers ``silo/<bin>/meta/run``. A bin whose drivers answer but
whose agent does not is listed with its agent ``down``; an agent that answers but has had no input
for ``--stale`` seconds is listed as ``no data``. So adding a bin to the fleet takes only starting
its drivers and its agent with their ``--bin-id`` (or an agent config with ``[bin] id``).

Exit code: 0 when at least one bin was found and every bin found has a live agent, 1 otherwise
(some bin without an agent, or nothing answered), 2 for bad options or no Zenoh connection.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field

import zenoh

from drivers import wire
from drivers.transport import TransportError, add_zenoh_arguments, open_session, options_from_args


@dataclass
class AlertRow:
    alert_id: int
    rule: str
    severity: str
    kind: str  # "active" | "latched" (cleared alarm awaiting acknowledgement)
    onset_s: float  # acquisition time of the onset, s since the Unix epoch
    channels: list[str] = field(default_factory=list)


@dataclass
class BinRow:
    """One bin of the fleet view. Masses in kg, flows in kg/s (outflow; negative: filling), NaN
    (``null`` in JSON) when not known."""

    bin_id: str
    agent: str  # "alive" | "down"
    drivers: bool  # the bin's drivers answered the run-context query
    state: str = "unknown"  # waiting|idle|filling|discharging[_filling]|unknown|no data
    ore_mass_kg: float = math.nan
    ore_mass_sigma_kg: float = math.nan
    flow_kg_s: float = math.nan
    flow_sigma_kg_s: float = math.nan
    natural_freq_hz: float = math.nan
    alerts: list[AlertRow] = field(default_factory=list)
    channels: int = 0
    channels_bad: int = 0
    blocks: int = 0
    data_time_s: float = math.nan  # acquisition time of the newest data, s since the epoch
    mass_time_s: float = math.nan  # acquisition time of the mass and flow shown
    data_age_s: float = math.nan  # wall seconds since the agent's newest input block
    agent_uptime_s: float = math.nan
    software_version: str = ""

    def to_json(self) -> dict:
        return _nan_to_none(asdict(self))


def _nan_to_none(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_nan_to_none(v) for v in obj]
    return obj


def fetch_status(
    session: zenoh.Session, bin_id: str = "*", timeout_s: float = 2.0
) -> tuple[list, list[str]]:
    """Query every agent (or one bin's): (decoded ``BinStatus`` messages, problems)."""
    out, problems = [], []
    replies = session.get(
        wire.status_key(bin_id), timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE
    )
    for r in replies:
        if r.ok is None:
            problems.append(f"status query error: {r.err.payload.to_string()}")
            continue
        try:
            out.append(wire.decode_bin_status(r.ok.payload.to_bytes()))
        except wire.WireError as exc:
            problems.append(f"{r.ok.key_expr}: {exc}")
    return out, problems


def fetch_driver_bins(session: zenoh.Session, timeout_s: float = 2.0) -> set[str]:
    """Bins whose drivers (simulated, hardware or a replay) answer ``silo/*/meta/run``."""
    bins = set()
    for r in session.get(f"{wire.KEY_ROOT}/*/meta/run", timeout=timeout_s):
        if r.ok is not None:
            parts = str(r.ok.key_expr).split("/")
            if len(parts) == 4:
                bins.add(parts[1])
    return bins


def fleet(
    session: zenoh.Session, timeout_s: float = 2.0, stale_s: float = 5.0
) -> tuple[list[BinRow], list[str]]:
    """The fleet view: one row per bin known to an agent or to drivers, sorted by bin id."""
    statuses, problems = fetch_status(session, "*", timeout_s)
    drivers = fetch_driver_bins(session, timeout_s)
    rows: dict[str, BinRow] = {}
    for st in statuses:
        if st.bin_id in rows:
            problems.append(f"bin {st.bin_id}: more than one agent answered")
            continue
        age = (st.wall_ns - st.last_data_wall_ns) / 1e9 if st.last_data_wall_ns else math.nan
        state = st.state
        if state != "waiting" and not (age <= stale_s):
            state = "no data"
        rows[st.bin_id] = BinRow(
            bin_id=st.bin_id,
            agent="alive",
            drivers=st.bin_id in drivers,
            state=state,
            ore_mass_kg=st.ore_mass_kg,
            ore_mass_sigma_kg=st.ore_mass_sigma_kg,
            flow_kg_s=st.flow_kg_s,
            flow_sigma_kg_s=st.flow_sigma_kg_s,
            natural_freq_hz=st.natural_freq_hz,
            alerts=[
                AlertRow(a.alert_id, a.rule, a.severity, a.kind, a.onset_ns / 1e9, list(a.channels))
                for a in st.active_alerts
            ],
            channels=st.channels,
            channels_bad=st.channels_bad,
            blocks=st.blocks,
            data_time_s=st.t_ns / 1e9 if st.t_ns else math.nan,
            mass_time_s=st.mass_t_ns / 1e9 if st.mass_t_ns else math.nan,
            data_age_s=age,
            agent_uptime_s=(st.wall_ns - st.agent_started_ns) / 1e9,
            software_version=st.software_version,
        )
    for b in drivers - set(rows):
        rows[b] = BinRow(bin_id=b, agent="down", drivers=True)
    return [rows[k] for k in sorted(rows)], problems


def _num(x: float, fmt: str) -> str:
    return format(x, fmt) if math.isfinite(x) else "-"


def format_table(rows: list[BinRow], problems: list[str] = ()) -> str:
    """Human-readable table: one line per bin, then one line per listed alert."""
    if not rows:
        return "no bins found (no agent or drivers answered)" + "".join(
            f"\n  {p}" for p in problems
        )
    head = (
        f"{'bin':<10} {'agent':<6} {'state':<12} {'mass kg':>10} {'+-':>6} {'flow kg/s':>10} "
        f"{'+-':>6} {'chan':>7} {'age s':>6}  alerts"
    )
    lines = [head]
    for r in rows:
        alarms = sorted({f"{a.severity}:{a.rule}" for a in r.alerts})
        chan = f"{r.channels - r.channels_bad}/{r.channels}" if r.channels else "-"
        lines.append(
            f"{r.bin_id:<10} {r.agent:<6} {r.state:<12} {_num(r.ore_mass_kg, '10.1f')} "
            f"{_num(r.ore_mass_sigma_kg, '6.1f')} {_num(r.flow_kg_s, '10.2f')} "
            f"{_num(r.flow_sigma_kg_s, '6.2f')} {chan:>7} {_num(r.data_age_s, '6.1f')}  "
            + (", ".join(alarms) if alarms else "none")
        )
    for r in rows:
        for a in r.alerts:
            when = time.strftime("%H:%M:%S", time.gmtime(a.onset_s))
            chans = ",".join(a.channels[:4]) + ("..." if len(a.channels) > 4 else "")
            lines.append(
                f"  {r.bin_id}: #{a.alert_id} {a.severity} {a.rule} ({a.kind}) since "
                f"{when} UTC {chans}"
            )
    lines += [f"  problem: {p}" for p in problems]
    return "\n".join(lines)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "status",
        description="Ask every agent on the Zenoh network (silo/*/agent/status) and every set of "
        "drivers (silo/*/meta/run) and list each bin: agent alive or down, state "
        "(idle/filling/discharging), remaining ore mass and flow with 1-sigma, channels in a "
        "good state, seconds since the agent's last input, and the alerts on its list. Exit "
        "code 0 if every bin found has a live agent, 1 if not or nothing answered.",
    )
    p.add_argument(
        "--watch",
        nargs="?",
        type=float,
        const=2.0,
        default=None,
        metavar="S",
        help="refresh every S seconds (2 if S is omitted) until Ctrl-C (default: once)",
    )
    p.add_argument(
        "--count",
        type=int,
        default=None,
        metavar="N",
        help="with --watch: stop after N refreshes (default: until Ctrl-C)",
    )
    p.add_argument("--json", action="store_true", help="one JSON object per refresh, one line")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="query timeout, seconds")
    p.add_argument(
        "--wait",
        type=float,
        default=10.0,
        metavar="S",
        help="wait up to S seconds for the router (or a publishing process) to accept the "
        "connection, saying so; inf: until Ctrl-C",
    )
    p.add_argument(
        "--stale",
        type=float,
        default=5.0,
        metavar="S",
        help="an agent with no input for S wall seconds is shown as 'no data'",
    )
    add_zenoh_arguments(p, role="subscriber")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        for name in ("timeout", "stale") + (("watch",) if args.watch is not None else ()):
            v = getattr(args, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"--{name} must be a positive number of seconds, got {v}")
        if not args.wait >= 0:  # inf allowed: wait until Ctrl-C
            raise ValueError(f"--wait must not be negative, got {args.wait}")
        if args.count is not None and args.count < 1:
            raise ValueError(f"--count must be at least 1, got {args.count}")
        options = options_from_args(args)
        options.config()
    except (ValueError, TransportError) as exc:
        print(f"siloquake status: {exc}", file=sys.stderr)
        return 2
    try:
        with contextlib.ExitStack() as stack:
            with contextlib.redirect_stdout(sys.stderr if args.json else sys.stdout):
                session = stack.enter_context(open_session(options, wait_s=args.wait))  # waits
            n = 0
            while True:
                rows, problems = fleet(session, args.timeout, args.stale)
                code = 0 if rows and all(r.agent == "alive" for r in rows) else 1
                if args.json:
                    doc = {
                        "wall_ns": time.time_ns(),
                        "bins": [r.to_json() for r in rows],
                        "problems": problems,
                    }
                    print(json.dumps(doc), flush=True)
                else:
                    if args.watch is not None and sys.stdout.isatty():
                        print("\x1b[H\x1b[2J", end="")
                    stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
                    print(f"siloquake fleet, {stamp}\n{format_table(rows, problems)}", flush=True)
                n += 1
                if args.watch is None or (args.count is not None and n >= args.count):
                    return code
                time.sleep(args.watch)
    except TransportError as exc:
        print(f"siloquake status: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
