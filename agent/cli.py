"""The ``siloquake`` console command: one parser, one subcommand per job.

Each subcommand lives beside the code it drives and exposes ``register(subparsers)``;
modules are imported only for the subcommand that runs, so ``siloquake --help`` stays quick.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from drivers.cli_help import HelpFormatter
from drivers.errors import SiloquakeError

# (subcommand, "module[:function]", help); the function (default ``register``) adds the
# subparser, which takes its one-line help from here. Order is the order shown in --help.
SUBCOMMANDS: list[tuple[str, str, str]] = [
    ("sim", "drivers.sim_cli",
     "run the discharge simulator and publish the simulated NI and HBM drivers"),
    ("router", "drivers.router_cli",
     "run a Zenoh router that drivers, agents and recorders join as clients"),
    ("acquire", "drivers.acquire_cli",
     "acquire a live openDAQ device and publish its signals like the simulated drivers"),
    ("record", "replay.record_cli", "record Zenoh streams (or a simulated run) into MCAP files"),
    ("replay", "replay.replay_cli",
     "republish a recording on its original key expressions and timing"),
    ("info", "replay.info_cli",
     "duration, channels, rates, message counts, gaps and metadata of a recording"),
    ("repair", "replay.repair_cli",
     "rewrite a truncated (killed recorder) or damaged recording into a valid file"),
    ("import", "replay.import_cli",
     "turn logged TDMS, MDF4 or CSV files into siloquake MCAP recordings"),
    ("export", "replay.export_cli",
     "sample channels of a recording as CSV or MATLAB .mat (time in s, units, gaps NaN)"),
    ("respond", "agent.offline.respond_cli",
     "solve the equation of silo quaking (thesis Eq 6-7) for mass and force histories (CSV)"),
    ("analyze", "agent.offline.analyze_cli",
     "thesis chapter 5 pipeline on recordings: marginal spectra, Eq 5-1 fits"),
    ("agent", "agent.service.agent_cli:register_agent",
     "monitor a bin: mass, flow, spectra, equation-of-motion residual, quake alerts"),
    ("demo", "agent.service.agent_cli:register_demo",
     "simulated drivers + agent + recorder in one command, with a summary"),
    ("status", "agent.service.status_cli",
     "fleet view: every bin's state, mass, flow and active alerts"),
    ("alerts", "agent.service.operator_cli:register_alerts",
     "a bin's active alerts and alert history; --watch for live transitions"),
    ("ack", "agent.service.operator_cli:register_ack",
     "acknowledge an alert and wait for the agent's confirmation"),
    ("shelve", "agent.service.operator_cli:register_shelve",
     "shelve an alert's rule for a limited time (ISA-18.2), journaled"),
]  # fmt: skip


class _Subcommands(argparse._SubParsersAction):
    """Gives each subcommand its help from :data:`SUBCOMMANDS` (written once) and, unless it
    asks for another, a help formatter that shows every option's default."""

    def add_parser(self, name: str, **kwargs):
        kwargs.setdefault("help", _HELP[name])
        kwargs.setdefault("formatter_class", HelpFormatter)
        return super().add_parser(name, **kwargs)


_HELP = {name: text for name, _, text in SUBCOMMANDS}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser with ``only``'s module imported (none for ``None``: the top-level help)."""
    parser = argparse.ArgumentParser(
        prog="siloquake",
        description=(
            "Streaming monitoring of silo quaking on iron-ore Train Load Out bins: simulated "
            "drivers, recording and replay over Eclipse Zenoh, online estimation and alerts."
        ),
        formatter_class=HelpFormatter,
    )
    parser.add_argument(
        "--version", action="store_true", default=argparse.SUPPRESS, help="print the version"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", action=_Subcommands)
    for name, module, _ in SUBCOMMANDS:
        if name != only:
            # Cheap placeholder so --help lists every subcommand without importing its module.
            sub.add_parser(name, add_help=False)
            continue
        module_name, _, func = module.partition(":")
        getattr(importlib.import_module(module_name), func or "register")(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    known = {name for name, _, _ in SUBCOMMANDS}
    command = next((a for a in argv if not a.startswith("-")), None)
    try:
        parser = build_parser(command if command in known else None)
    except KeyboardInterrupt:  # Ctrl-C while the command's libraries load (seconds when busy)
        return 130
    args = parser.parse_args(argv)
    if getattr(args, "version", False):
        from drivers.wire import software_version  # the package metadata

        print(f"siloquake {software_version()}")
        return 0
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if not argv else 2
    try:
        return int(args.func(args) or 0)
    except SiloquakeError as exc:  # bad input, options or a refused login: one line, no traceback
        print(f"siloquake {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
