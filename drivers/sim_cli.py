"""``siloquake sim``: run a scenario and publish the simulated NI and HBM drivers on Zenoh."""

from __future__ import annotations

import argparse
import math
import sys
import time

from drivers import wire
from drivers.publisher import parse_speed
from drivers.scenarios import DEFAULT_SCENARIO, SCENARIOS, get_scenario
from drivers.sim_drivers import SimulatedDrivers, cli_message
from drivers.sim_publish import publish
from drivers.transport import (
    TransportError,
    add_zenoh_arguments,
    options_from_args,
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim",
        description=(
            "Simulate a TLO bin discharging (ore flow, structure, NI-9234 accelerometers, HBM "
            "load cells and tray beams) and publish every channel on "
            "silo/<bin>/<source>/<quantity>/<channel>. Channel metadata and run context are "
            "served on silo/<bin>/meta/**."
        ),
    )
    p.add_argument("--list", action="store_true", help="list the scenarios and exit")
    p.add_argument(
        "--scenario",
        default=DEFAULT_SCENARIO,
        help="scenario name (see --list) or path to a scenario .toml file (see --dump-scenario)",
    )
    p.add_argument(
        "--dump-scenario",
        metavar="NAME",
        default=None,
        help="print scenario NAME (built-in or file) as a TOML scenario file to edit, and exit",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="simulated seconds to run (default: the scenario's own duration)",
    )
    p.add_argument(
        "--speed",
        default="1",
        metavar="X|max",
        help="pace: 1 = real time, 10 = ten times faster, max = as fast as "
        "subscribers take the blocks (reliable, no drops)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same data)")
    p.add_argument("--bin-id", default="tlo1", help="bin identifier used in key expressions")
    p.add_argument(
        "--accel-rate",
        type=float,
        default=None,
        metavar="HZ",
        help="NI-9234 sample rate in S/s (default: the scenario's set-up, 2048; 2400 for the "
        "model-*-eom set-ups of the EOM experiments)",
    )
    p.add_argument(
        "--block",
        type=float,
        default=0.1,
        metavar="S",
        help="duration of one device read / published block, s",
    )
    p.add_argument(
        "--start-ns",
        type=int,
        default=None,
        metavar="NS",
        help="acquisition-clock time of the first sample, ns since the Unix epoch (default: now)",
    )
    p.add_argument(
        "--resume-at",
        type=float,
        default=0.0,
        metavar="S",
        help="act as a driver restarted S simulated seconds into the run: simulate from 0 "
        "(same seed, same physics) but publish only from S on, with sequence numbers and "
        "sample indices starting again at 0 and timestamps on the run clock of --start-ns "
        "(for fault tests: give the first run's --start-ns)",
    )
    p.add_argument(
        "--truth",
        action="store_true",
        help="also publish the simulator's ground truth under silo/<bin>/truth/...",
    )
    p.add_argument(
        "--wait-subscriber",
        type=float,
        default=5.0,
        metavar="S",
        help="wait up to S seconds for a subscriber before publishing (0: don't wait)",
    )
    p.add_argument(
        "--watch",
        action="store_true",
        help="also subscribe in this process and print a live per-channel summary",
    )
    add_zenoh_arguments(p, role="publisher")
    p.set_defaults(func=run)


def list_scenarios() -> str:
    width = max(len(n) for n in SCENARIOS)
    return "\n".join(
        f"{name:<{width}}  {s.duration_s:6.0f} s  {s.description}"
        + ("  (default)" if name == DEFAULT_SCENARIO else "")
        for name, s in SCENARIOS.items()
    )


def run(args: argparse.Namespace) -> int:
    if args.list:
        print(list_scenarios())
        return 0
    if args.dump_scenario is not None:
        from drivers.scenario_file import scenario_to_toml

        try:
            print(scenario_to_toml(get_scenario(args.dump_scenario)), end="")
        except ValueError as exc:
            print(f"siloquake sim: {exc}", file=sys.stderr)
            return 2
        return 0
    try:
        speed = parse_speed(args.speed)
        scenario = get_scenario(args.scenario)
        options = options_from_args(args)
        options.config()  # checks the options and reads --zenoh-config, with a clear error
        wire.check_name("bin_id", args.bin_id)
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ValueError(
                f"--duration must be a positive number of seconds, got {args.duration}"
            )
        if not (math.isfinite(args.resume_at) and args.resume_at >= 0):
            raise ValueError(f"--resume-at must not be negative, got {args.resume_at}")
        if not (math.isfinite(args.wait_subscriber) and args.wait_subscriber >= 0):
            raise ValueError(f"--wait-subscriber must not be negative, got {args.wait_subscriber}")
        drivers = SimulatedDrivers(
            scenario,
            seed=args.seed,
            bin_id=args.bin_id,
            accel_rate_hz=args.accel_rate,
            block_s=args.block,
            start_ns=time.time_ns() if args.start_ns is None else args.start_ns,
            truth=args.truth,
        )
    except (ValueError, TransportError) as exc:
        print(f"siloquake sim: {cli_message(exc)}", file=sys.stderr)
        return 2
    duration = scenario.duration_s if args.duration is None else args.duration
    if args.resume_at > 0 and not duration > args.resume_at:
        print(f"siloquake sim: --resume-at {args.resume_at:g} s is past the end of the run "
              f"({duration:g} s)", file=sys.stderr)  # fmt: skip
        return 2
    print(
        f"simulating {scenario.name} ({scenario.description}) for {duration:g} s, seed "
        f"{args.seed}, speed {args.speed}, bin {args.bin_id}, endpoints "
        f"{options.listen + options.connect}",
        flush=True,
    )
    return publish(
        drivers, duration, speed, options, args.wait_subscriber, args.watch, args.resume_at
    )
