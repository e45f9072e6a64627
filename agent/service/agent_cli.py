"""``siloquake agent`` and ``siloquake demo``: the agent alone, or with simulated drivers."""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from agent.monitor.config import BinConfig, ConfigError, load_config
from agent.service.runtime import AgentRuntime, AgentSummary
from drivers.transport import (
    TransportError,
    ZenohOptions,
    add_zenoh_arguments,
    free_port,
    open_session,
    options_from_args,
)

DEMO_SCENARIO = "model-400-quake"
RERUN_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


def _viewer_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("Rerun visualisation (pick one; default: none)")
    g.add_argument("--rrd", metavar="PATH", help="write a headless Rerun recording (.rrd)")
    g.add_argument(
        "--rrd-rotate-s",
        type=float,
        default=None,
        metavar="S",
        help="with --rrd: start a new numbered file (PATH stem.0000.rrd, .0001, ...) every S "
        "seconds of acquisition time (default: one file)",
    )
    g.add_argument(
        "--rrd-max-mb",
        type=float,
        default=None,
        metavar="MB",
        help="with --rrd: start a new numbered file when the current one reaches MB "
        "megabytes (1e6 bytes; default: no size limit)",
    )
    g.add_argument("--spawn", action="store_true", help="spawn a local Rerun viewer")
    g.add_argument(
        "--connect-viewer",
        metavar="URL",
        help="send to a running Rerun viewer (gRPC URL, e.g. rerun+http://127.0.0.1:9876/proxy); "
        "for the agent, --connect rerun+http://... means the same",
    )
    g.add_argument(
        "--web",
        action="store_true",
        help="serve the live views to browsers via Rerun's web viewer (loopback)",
    )
    g.add_argument(
        "--viewer-port",
        type=int,
        default=9876,
        metavar="PORT",
        help="gRPC port of the viewer started by --spawn or --web (127.0.0.1)",
    )
    g.add_argument(
        "--web-port",
        type=int,
        default=9090,
        metavar="PORT",
        help="HTTP port of the web viewer page for --web (127.0.0.1)",
    )
    p.add_argument(
        "--no-hht",
        action="store_true",
        help="skip the sliding-window Hilbert-Huang spectrum (saves CPU)",
    )
    p.add_argument("--journal", metavar="PATH", help="MCAP file for the alert journal")


def register_agent(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "agent",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="monitor a bin: mass, flow, spectra, equation-of-motion residual, quake alerts",
        description="Subscribe to silo/<bin>/** (live drivers or a replay), run the estimators "
        "and alert rules, and publish results under silo/<bin>/agent/...; alerts are "
        "acknowledged by a put or query on silo/<bin>/agent/alert/ack.",
    )
    p.add_argument(
        "--bin-id",
        default=None,
        help="bin to monitor (default: [bin] id of --config, else tlo1)",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML config (bin, channel map, alert thresholds); see "
        "docs/agent-config.toml. Default: the 1:10 model bin",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds of acquisition time (default: run until Ctrl-C)",
    )
    p.add_argument(
        "--idle-timeout",
        type=float,
        default=None,
        metavar="S",
        help="stop S wall-clock seconds after the data stops (counted once data has come)",
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="do not take over the alerts of a previous run of this agent (by default a "
        "restarted agent reads them back from --journal, else asks silo/<bin>/agent/alert/"
        "history, e.g. a `siloquake record --serve-history`)",
    )
    _viewer_options(p)
    add_zenoh_arguments(p, role="subscriber")
    p.set_defaults(func=run_agent)


def register_demo(subparsers: argparse._SubParsersAction) -> None:
    d = subparsers.add_parser(
        "demo",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="simulated drivers + agent + recorder in one command, with a summary",
        description="Start the simulated drivers, the agent and a recorder on loopback Zenoh, "
        "run a scenario with a quake episode, write the MCAP recording (and the .rrd with "
        "--rrd) and print what happened.",
    )
    d.add_argument("--scenario", default=DEMO_SCENARIO, help="scenario (siloquake sim --list)")
    d.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="simulated seconds (default: the scenario's duration)",
    )
    d.add_argument("--seed", type=int, default=1, help="simulator seed")
    d.add_argument("--speed", default="4", metavar="X|max", help="simulation pace")
    d.add_argument("--out", default="out", metavar="DIR", help="folder for the files written")
    d.add_argument("--config", metavar="FILE", help="agent TOML config")
    _viewer_options(d)
    d.set_defaults(func=run_demo)


def _viewer_factory(args, bin_id: str):
    """A function making the Rerun view once the channels are known, or None for no view."""
    if not (args.rrd or args.spawn or args.connect_viewer or args.web):
        return None

    def make(channels, start_ns: int):
        from agent.view.viewer import RerunView  # rerun is imported only when a view is wanted

        view = RerunView(
            channels,
            bin_id,
            start_ns=start_ns,
            rrd=args.rrd,
            spawn=args.spawn,
            connect=args.connect_viewer,
            web=args.web,
            grpc_port=args.viewer_port,
            web_port=args.web_port,
            rrd_rotate_s=getattr(args, "rrd_rotate_s", None),
            rrd_max_mb=getattr(args, "rrd_max_mb", None),
        )
        if args.web or args.spawn:
            # Say at once if the viewer cannot start (no display, port in use), and where to look.
            try:
                view.wait_ready(30.0)  # the view prints its URL itself
            except ValueError as exc:
                print(f"viewer: {exc} (monitoring goes on without it)", file=sys.stderr)
        return view

    return make


def _check_rrd_rotation(args: argparse.Namespace) -> None:
    """--rrd-rotate-s / --rrd-max-mb: positive, and only with --rrd (ConfigError otherwise)."""
    for opt, unit in (("rrd_rotate_s", "s"), ("rrd_max_mb", "MB")):
        v = getattr(args, opt, None)
        if v is None:
            continue
        flag = "--" + opt.replace("_", "-")
        if not args.rrd:
            raise ConfigError(f"{flag} needs --rrd PATH")
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{flag} must be a positive number of {unit}, got {v}")


def _split_connect(args: argparse.Namespace) -> None:
    """``--connect`` takes Zenoh endpoints and, for the agent, a Rerun URL (told by its scheme)."""
    viewer = [c for c in args.connect or [] if c.startswith(RERUN_SCHEMES)]
    if viewer:
        args.connect = [c for c in args.connect if not c.startswith(RERUN_SCHEMES)] or None
        args.connect_viewer = args.connect_viewer or viewer[0]


def run_agent(args: argparse.Namespace) -> int:
    _split_connect(args)
    try:
        config = load_config(args.config)
        args.bin_id = args.bin_id or config.bin.id
        if args.config is None:
            b = config.bin
            print(
                f"siloquake agent: no --config: assuming the built-in 1:10 model bin "
                f"({b.capacity_kg:g} kg capacity, {b.stationary_mass_kg:g} kg stationary); "
                "for any other bin pass --config FILE (full scale: "
                "docs/agent-config-fullscale.toml). A bin that does not fit raises the "
                "bin_config advisory.",
                file=sys.stderr,
            )
        _check_rrd_rotation(args)
        options = options_from_args(args)
        options.config()  # checks the options and reads --zenoh-config, with a clear error
    except (ConfigError, TransportError) as exc:
        print(f"siloquake agent: {exc}", file=sys.stderr)
        return 2
    with open_session(options, wait_s=math.inf) as session:
        runtime = AgentRuntime(
            session,
            args.bin_id,
            config,
            make_viewer=_viewer_factory(args, args.bin_id),
            journal_path=args.journal,
            hht=not args.no_hht,
            resume=not args.fresh,
        )
        for note in runtime.summary.quality:
            print(f"agent: {note}", flush=True)  # what was taken over from a previous run
        _stop_on_signals(runtime)
        print(
            f"agent on bin {args.bin_id}: waiting for silo/{args.bin_id}/** "
            f"({options.connect or options.listen})",
            flush=True,
        )
        summary = runtime.run(args.duration, args.idle_timeout, on_step=_print_step)
    print(format_summary(summary))
    return _exit_status(summary, args.rrd)


def _stop_on_signals(runtime: AgentRuntime) -> None:
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: runtime.stop())


def _print_step(step) -> None:
    """Alerts and data-quality changes as they happen (one line per state and step)."""
    _print_alerts(step)
    by_state: dict[str, list] = {}
    for q in step.quality:
        by_state.setdefault(q.state, []).append(q)
    for state, changes in by_state.items():
        first = changes[0]
        more = f" and {len(changes) - 1} more channel(s)" if len(changes) > 1 else ""
        detail = f": {first.detail}" if first.detail else ""
        print(
            f"  {first.t_s:8.2f} s  quality  {state:<12} {first.key}{more} "
            f"(was {first.previous}){detail}",
            flush=True,
        )


def _print_alerts(step) -> None:
    for e in step.alerts:
        if e.kind == "updated":
            continue  # in the journal and on Zenoh; the console shows the lifecycle only
        chans = ",".join(e.channels[:4]) + ("..." if len(e.channels) > 4 else "")
        print(
            f"  {e.t_s:8.2f} s  {e.severity.name:<8} {e.kind:<12} {e.rule:<20} "
            f"onset {e.onset_s:7.2f} s  {chans} {e.message}",
            flush=True,
        )


def format_summary(s: AgentSummary) -> str:
    lines = [
        f"agent processed {s.blocks} blocks ({s.bad_payloads} malformed) in "
        f"{s.processing_s:.1f} s of CPU"
    ]
    raised = [e for e in s.journal if e.kind == "raised"]
    lines.append(f"alerts raised: {len(raised)}" + (":" if raised else " (none)"))
    for e in raised:
        cleared = next(
            (c for c in s.journal if c.alert_id == e.alert_id and c.kind == "cleared"), None
        )
        until = f"cleared at {cleared.t_s:.2f} s" if cleared else "still active"
        lines.append(
            f"  {e.severity.name:<8} {e.rule:<20} onset {e.onset_s:7.2f} s, raised "
            f"{e.t_s:7.2f} s, {until}; channels {', '.join(e.channels)}"
        )
    if s.peak_quake_rms_m_s2:
        top = sorted(s.peak_quake_rms_m_s2.items(), key=lambda kv: -kv[1])[:4]
        lines.append("peak quake-band RMS (m/s^2): " + ", ".join(f"{k} {v:.3f}" for k, v in top))
        top = sorted(s.peak_ppv_m_s.items(), key=lambda kv: -kv[1])[:4]
        lines.append("peak velocity (mm/s): " + ", ".join(f"{k} {v * 1e3:.1f}" for k, v in top))
    for name, unit in (("ore_mass", "kg"), ("flow", "kg/s"), ("natural_freq", "Hz"),
                       ("stiffness", "N/m")):  # fmt: skip
        if name in s.latest:
            sigma = s.latest.get(f"{name}_sigma")
            spread = f" +- {sigma:.2g}" if sigma is not None else ""
            lines.append(f"final {name}: {s.latest[name] + 0.0:.4g}{spread} {unit}")
    if s.quality:
        lines.append(f"data-quality changes: {len(s.quality)}")
        lines += ["  " + q for q in list(s.quality)[:10]]
    if s.viewer_errors:
        lines.append(
            f"RERUN VIEW ERRORS ({len(s.viewer_errors)}): a .rrd recording may be incomplete "
            "(alerts, journal and results are not affected)"
        )
        lines += ["  " + e for e in s.viewer_errors[:5]]
    return "\n".join(lines)


def _exit_status(s: AgentSummary, rrd: str | None) -> int:
    """3 when the .rrd asked for could not be written completely (as the recorder's 3 for its
    MCAP), else 0."""
    return 3 if rrd and s.viewer_errors else 0


def bin_config_from_scenario(scenario: Any, bin_id: str = "tlo1") -> BinConfig:
    """The bin a simulator scenario (drivers.scenarios.Scenario) describes; the flow scale is
    the simulator's Beverloo flow for its outlet under the surcharge of a full bin."""
    from drivers.discharge import beverloo_flow_kg_s

    st, geo, fl, ore = scenario.structure, scenario.bin, scenario.flow, scenario.ore
    w_full = beverloo_flow_kg_s(ore.bulk_density_kg_m3, geo.outlet_diameter_m,
                                ore.particle_diameter_m, fl.beverloo_c, fl.beverloo_k)  # fmt: skip
    return BinConfig(
        id=bin_id,
        stationary_mass_kg=st.stationary_mass_kg,
        stiffness_n_per_m=st.k_vertical_n_m,
        damping_ratio=st.zeta,
        capacity_kg=geo.capacity_kg,
        lateral_stiffness_ratio=st.lateral_ratio_x,
        rated_outflow_kg_s=fl.head_factor_min * w_full,
        feed_rate_kg_s=scenario.feed.rate_kg_s if scenario.feed is not None else 0.0,
        has_tray=geo.has_tray,
        load_cell_rated_kg=scenario.instruments.lc_rated_kg,
    )


def run_demo(args: argparse.Namespace) -> int:
    from drivers.publisher import parse_speed
    from drivers.scenarios import get_scenario
    from drivers.sim_drivers import SimulatedDrivers
    from drivers.sim_publish import publish_on
    from replay.recorder import RecordingSink, ZenohRecorder

    try:
        config = load_config(args.config)
        _check_rrd_rotation(args)
        scenario = get_scenario(args.scenario)
        speed = parse_speed(args.speed)
        if args.config is None:
            # the demo knows the bin it simulates: the agent is configured for that bin
            config = replace(config, bin=bin_config_from_scenario(scenario, config.bin.id))
    except (ConfigError, ValueError) as exc:
        print(f"siloquake demo: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    mcap_path = out / f"{scenario.name}_seed{args.seed}.mcap"
    journal_path = Path(args.journal or out / f"{scenario.name}_seed{args.seed}_alerts.mcap")
    duration = scenario.duration_s if args.duration is None else args.duration
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sub_opts = ZenohOptions(mode="client", connect=[endpoint])
    drivers = SimulatedDrivers(scenario, seed=args.seed, start_ns=time.time_ns())
    print(
        f"demo: {scenario.name} ({scenario.description}), {duration:g} s at speed "
        f"{args.speed}, seed {args.seed}, Zenoh on {endpoint}",
        flush=True,
    )
    with (
        open_session(ZenohOptions(listen=[endpoint])) as drivers_session,
        open_session(sub_opts, wait_s=10) as agent_session,
        open_session(sub_opts, wait_s=10) as rec_session,
    ):
        runtime = AgentRuntime(
            agent_session,
            drivers.bin_id,
            config,
            make_viewer=_viewer_factory(args, drivers.bin_id),
            journal_path=journal_path,
            hht=not args.no_hht,
            resume=False,  # a demo is a new run: an earlier demo's journal is overwritten
        )
        recorder = ZenohRecorder(
            rec_session,
            RecordingSink(str(mcap_path)),
            selector=f"silo/{drivers.bin_id}/**",
            console=lambda _m: None,
        )
        agent_thread = threading.Thread(
            target=runtime.run, kwargs=dict(idle_timeout_s=3.0, on_step=_print_alerts)
        )
        # The recorder stops when the agent has seen 3 s of silence, not on its own idle clock:
        # on a cold numba cache the agent's first compile holds the GIL for seconds, which a
        # recorder thread in this process would take for silence.
        rec_thread = threading.Thread(target=recorder.run)
        for t in (agent_thread, rec_thread):
            t.start()
        publish_on(drivers_session, drivers, duration, speed, wait_subscriber_s=20, min_peers=2)
        agent_thread.join()
        recorder.stop("demo finished")
        rec_thread.join()
    print(format_summary(runtime.summary))
    status = _exit_status(runtime.summary, args.rrd)
    print("files written:")
    for path in (mcap_path, journal_path, args.rrd):
        if path:
            print(f"  {path}" + (" (incomplete, see above)" if status and path == args.rrd else ""))
    return status
