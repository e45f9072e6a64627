"""Operator commands: ``siloquake alerts``, ``siloquake ack`` and ``siloquake shelve``.

``alerts`` lists a bin's alerts from its agent (status: what is listed now) and its journal
(history query, answered by the agent or a recorder with ``--serve-history``); ``--watch`` then
prints transitions as the agent publishes them.

``ack`` and ``shelve`` never report success they did not see: the request is queried on the
bin's ack key until an agent answers that it queued it (retried while the agent is down, up to
``--timeout``), then the command waits for the agent to publish the transition (``acknowledged``
or ``shelved``) for that alert. No agent answering is ``NOT DELIVERED`` (exit 1); queued but no
transition seen is ``NOT CONFIRMED`` (exit 1); an alert already acknowledged is said so (exit 0).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import threading
import time

import zenoh

from drivers import wire
from drivers.transport import TransportError, add_zenoh_arguments, open_session, options_from_args

_DURATION = re.compile(r"^\s*(\d+(?:\.\d*)?)\s*(s|min|m|h|d)?\s*$")
_UNIT_S = {"s": 1.0, None: 1.0, "m": 60.0, "min": 60.0, "h": 3600.0, "d": 86400.0}


def parse_duration(text: str) -> float:
    """``30s``, ``15min`` / ``15m``, ``2h``, ``1d`` or plain seconds -> seconds."""
    m = _DURATION.match(text)
    if not m:
        raise ValueError(f"duration {text!r} is not NUMBER[s|min|h|d], e.g. 30min")
    value = float(m.group(1)) * _UNIT_S[m.group(2)]
    if not 0 < value <= wire.MAX_SHELVE_S:
        raise ValueError(f"duration {text!r} must be in (0 s, {wire.MAX_SHELVE_S / 86400:g} d]")
    return value


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bin", default="tlo1", metavar="BIN", help="the bin's id")
    p.add_argument("--json", action="store_true", help="JSON output, one object per line")
    add_zenoh_arguments(p, role="subscriber")


def _request_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--who", default="", help="operator name (default: the login name)")
    p.add_argument(
        "--user",
        default="",
        metavar="NAME",
        help="send on this operator's own ack key silo/<bin>/agent/alert/ack/NAME (secured "
        "deployment: the access control lets only NAME write it, and the agent journals NAME)",
    )
    p.add_argument(
        "--timeout", type=float, default=30.0, metavar="S", help="give up after S seconds"
    )
    _common(p)


def register_alerts(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "alerts",
        description="List what a bin's agent lists now (active and latched alerts), then its "
        "journal (oldest first). Exit status 1 if nobody answered.",
    )
    p.add_argument("--last", type=int, default=20, metavar="N", help="history records shown")
    p.add_argument("--watch", action="store_true", help="then print transitions until Ctrl-C")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S", help="query timeout, s")
    _common(p)
    p.set_defaults(func=run_alerts)


def register_ack(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "ack",
        description="Acknowledge alert ID (0: every listed alert). Waits for the agent to "
        "publish the acknowledgement; exit status 1 if it was not delivered or not confirmed.",
    )
    p.add_argument("alert_id", type=int, metavar="ID")
    p.add_argument("--note", default="", help="words journaled with the acknowledgement")
    _request_args(p)
    p.set_defaults(func=run_request, action="ack")


def register_shelve(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "shelve",
        description="Shelve alert ID: its rule is not annunciated for DURATION; at expiry it "
        "unshelves by itself and is raised then if its condition still holds. Exit status 1 "
        "if the agent did not confirm.",
    )
    p.add_argument("alert_id", type=int, metavar="ID")
    p.add_argument("--for", dest="duration", required=True, metavar="DURATION",
                   help="how long, e.g. 30min, 2h (at most 7 d)")  # fmt: skip
    p.add_argument("--note", default="", help="why (journaled)")
    _request_args(p)
    p.set_defaults(func=run_request, action="shelve")


def _record_json(a) -> dict:
    return {
        "alert_id": int(a.alert_id),
        "kind": a.kind,
        "rule": a.rule,
        "severity": a.severity,
        "t_ns": int(a.t_ns),
        "onset_ns": int(a.onset_ns),
        "channels": list(a.channels),
        "values": dict(zip(a.value_names, a.values, strict=True)),
        "message": a.message,
    }


def _line(a) -> str:
    t = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(a.t_ns / 1e9))
    chans = f" [{', '.join(a.channels)}]" if a.channels else ""
    msg = f"  {a.message}" if a.message else ""
    return f"{t}  #{a.alert_id:<4} {a.severity:<8} {a.kind:<12} {a.rule}{chans}{msg}"


def _options(args):
    for name in ("timeout",):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"--{name} must be a positive number of seconds, got {v}")
    wire.check_name("bin", args.bin)
    options = options_from_args(args)
    options.config()
    return options


def run_alerts(args: argparse.Namespace) -> int:
    from agent.service.runtime import fetch_alert_history
    from agent.service.status_cli import fleet

    try:
        options = _options(args)
    except (ValueError, TransportError, wire.WireError) as exc:
        print(f"siloquake alerts: {exc}", file=sys.stderr)
        return 2
    with open_session(options, wait_s=args.timeout) as session:
        rows, _ = fleet(session, args.timeout, 5.0)
        row = next((r for r in rows if r.bin_id == args.bin), None)
        history = fetch_alert_history(session, args.bin, args.timeout)
        active = list(row.alerts) if row is not None else []
        if args.json:
            print(json.dumps({
                "bin": args.bin,
                "agent": row.agent if row is not None else "no answer",
                "active": [a.__dict__ for a in active],
                "history": [_record_json(a) for a in history[-args.last :]],
            }, default=str), flush=True)  # fmt: skip
        else:
            state = row.agent if row is not None else "no answer from its agent"
            print(f"bin {args.bin}: agent {state}; {len(active)} listed alert(s)")
            for a in active:
                print(f"  #{a.alert_id} {a.severity} {a.rule} ({a.kind}) {', '.join(a.channels)}")
            print(f"history ({len(history)} record(s), last {min(args.last, len(history))}):")
            for a in history[-args.last :]:
                print(f"  {_line(a)}")
        code = 0 if (row is not None or history) else 1
        if not args.watch:
            return code
        done = threading.Event()

        def show(sample: zenoh.Sample) -> None:
            try:
                a = wire.decode_alert(sample.payload.to_bytes())
            except wire.WireError:
                return
            print(json.dumps(_record_json(a)) if args.json else _line(a), flush=True)

        sub = session.declare_subscriber(wire.alert_key(args.bin), show)
        try:
            while not done.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()
        return code


def run_request(args: argparse.Namespace) -> int:
    """``ack`` / ``shelve``: deliver the request (retried while no agent answers) and wait
    for the agent's transition on that alert."""
    from agent.service.runtime import fetch_alert_history

    cmd = f"siloquake {args.action}"
    try:
        options = _options(args)
        duration_s = parse_duration(args.duration) if args.action == "shelve" else 0.0
        key = wire.user_ack_key(args.bin, args.user) if args.user else wire.ack_key(args.bin)
        if args.alert_id < 0 or (args.action == "shelve" and args.alert_id == 0):
            raise ValueError(f"alert ID must be {'>= 1' if args.action == 'shelve' else '>= 0'}")
    except (ValueError, TransportError, wire.WireError) as exc:
        print(f"{cmd}: {exc}", file=sys.stderr)
        return 2
    import getpass

    who = args.user or args.who or getpass.getuser()
    want = "acknowledged" if args.action == "ack" else "shelved"
    payload = wire.encode_record(
        wire.AckMsg(alert_id=args.alert_id, who=who, t_ns=time.time_ns(), note=args.note,
                    action=args.action, duration_s=duration_s)
    )  # fmt: skip
    seen: list = []
    deadline = time.monotonic() + args.timeout
    with open_session(options, wait_s=args.timeout) as session:

        def on_alert(sample: zenoh.Sample) -> None:
            try:
                a = wire.decode_alert(sample.payload.to_bytes())
            except wire.WireError:
                return
            if a.kind == want and (args.alert_id == 0 or a.alert_id == args.alert_id):
                seen.append(a)

        sub = session.declare_subscriber(wire.alert_key(args.bin), on_alert)
        try:
            answer = None
            tries = 0
            while answer is None and time.monotonic() < deadline:
                tries += 1
                for r in session.get(key, payload=payload, timeout=2.0):
                    if r.ok is not None:
                        answer = r.ok.payload.to_bytes().decode(errors="replace")
                if answer is None:
                    if tries == 1:
                        print(f"{cmd}: no agent answers for bin {args.bin}; retrying until "
                              f"{args.timeout:g} s", file=sys.stderr, flush=True)  # fmt: skip
                    time.sleep(min(1.0, max(0.0, deadline - time.monotonic())))
            if answer is None:
                print(
                    f"{cmd}: NOT DELIVERED: no agent of bin {args.bin} answered on {key} "
                    f"within {args.timeout:g} s",
                    file=sys.stderr,
                )
                return 1
            if answer != "queued":
                print(f"{cmd}: the agent refused it: {answer}", file=sys.stderr)
                return 1
            while not seen and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            sub.undeclare()
        if seen:
            a = seen[0]
            print(f"{want}: #{a.alert_id} {a.rule} ({a.message})" if not args.json
                  else json.dumps(_record_json(a)))  # fmt: skip
            return 0
        # Nothing new: perhaps it was already acknowledged (the journal says so).
        history = fetch_alert_history(session, args.bin, 2.0)
        done = [a for a in history if a.kind == want and a.alert_id == args.alert_id]
        if done and args.action == "ack":
            print(f"alert #{args.alert_id} was already acknowledged ({_line(done[-1])})")
            return 0
        known = any(a.alert_id == args.alert_id for a in history)
        why = "no such alert in the journal" if not known and args.alert_id else "no transition"
        print(
            f"{cmd}: NOT CONFIRMED: the agent queued it but published no '{want}' for "
            f"alert #{args.alert_id} within {args.timeout:g} s ({why})",
            file=sys.stderr,
        )
        return 1
