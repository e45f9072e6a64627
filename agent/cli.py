"""The ``siloquake`` console command: one parser, one subcommand per job.

Each subcommand lives beside the code it drives and exposes ``register(subparsers)``;
modules are imported only for the subcommand that runs, so ``siloquake --help`` stays quick.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from drivers.transport import TransportError

# (subcommand, "module[:function]"); the function (default ``register``) adds the subparser.
# Order is the order shown in --help.
SUBCOMMANDS: list[tuple[str, str]] = [
    ("sim", "drivers.sim_cli"),
    ("router", "drivers.router_cli"),
    ("record", "replay.record_cli"),
    ("replay", "replay.replay_cli"),
    ("info", "replay.info_cli"),
    ("repair", "replay.repair_cli"),
    ("respond", "agent.offline.respond_cli"),
    ("analyze", "agent.offline.analyze_cli"),
    ("agent", "agent.service.agent_cli:register_agent"),
    ("demo", "agent.service.agent_cli:register_demo"),
    ("status", "agent.service.status_cli"),
    ("alerts", "agent.service.operator_cli:register_alerts"),
    ("ack", "agent.service.operator_cli:register_ack"),
    ("shelve", "agent.service.operator_cli:register_shelve"),
]


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="siloquake",
        description=(
            "Streaming monitoring of silo quaking on iron-ore Train Load Out bins: simulated "
            "drivers, recording and replay over Eclipse Zenoh, online estimation and alerts."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in SUBCOMMANDS:
        if only is not None and name != only:
            # Cheap placeholder so --help still lists every subcommand.
            sub.add_parser(name, help=_HELP.get(name, ""), add_help=False)
            continue
        module_name, _, func = module.partition(":")
        getattr(importlib.import_module(module_name), func or "register")(sub)
    return parser


_HELP = {
    "sim": "run the discharge simulator and publish the simulated NI and HBM drivers",
    "router": "run a Zenoh router that drivers, agents and recorders join as clients",
    "record": "record Zenoh streams (or a simulated run) into MCAP files",
    "replay": "republish a recording on its original key expressions and timing",
    "info": "duration, channels, rates, message counts, gaps and metadata of a recording",
    "repair": "rewrite a truncated (killed recorder) or damaged recording into a valid file",
    "respond": "solve the equation of silo quaking for given mass and force histories (CSV)",
    "agent": "monitor a bin: mass, flow, spectra, equation-of-motion residual, quake alerts",
    "demo": "simulated drivers + agent + recorder in one command, with a summary",
    "status": "fleet view: every bin's state, mass, flow and active alerts",
    "analyze": "thesis chapter 5 pipeline on recordings: marginal spectra, Eq 5-1 fits",
    "alerts": "a bin's active alerts and alert history; --watch for live transitions",
    "ack": "acknowledge an alert and wait for the agent's confirmation",
    "shelve": "shelve an alert's rule for a limited time (ISA-18.2), journaled",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    known = {name for name, _ in SUBCOMMANDS}
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in known else None)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if not argv else 2
    try:
        return int(args.func(args) or 0)
    except TransportError as exc:  # e.g. a refused login: one clear line, no traceback
        print(f"siloquake {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
