"""``siloquake router``: a Zenoh router that drivers, agents, recorders and viewers join as clients.

One router per site keeps a single listening endpoint (the only one to secure, see
docs/security.md) and routes between any number of bins' drivers and agents. It carries no
siloquake logic: key isolation between bins comes from the key expressions of the wire contract.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from drivers.transport import TransportError, add_zenoh_arguments, open_session, options_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "router",
        help="run a Zenoh router for drivers, agents and recorders connecting as clients",
        description=(
            "Run a Zenoh session in router mode until interrupted. Point every other siloquake "
            "process at it with --mode client --connect ENDPOINT. Listens on loopback by "
            "default; a plant-network endpoint needs --allow-network and should use TLS."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add_zenoh_arguments(p, role="router")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        options = options_from_args(args)
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        with open_session(options):
            where = ", ".join(options.listen) or "the endpoints of " + str(options.config_file)
            print(f"zenoh {options.mode} listening on {where}", flush=True)
            try:
                stop.wait()
            except KeyboardInterrupt:
                pass
    except TransportError as exc:
        print(f"siloquake router: {exc}", file=sys.stderr)
        return 2
    return 0
