"""Zenoh sessions with safe defaults, and the command-line options that configure them.

Defaults keep everything on this machine: peer mode, multicast scouting off, and only explicit
``tcp/127.0.0.1:PORT`` endpoints. Listening on another interface needs ``--allow-network``; for a
plant network use a Zenoh config file with TLS and authentication (``--zenoh-config``, see
``docs/security.md``).
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import re
import socket
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import zenoh
import zenoh.ext

from drivers.errors import SiloquakeError, plain_text

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
MODES = ("peer", "client", "router")
_ENDPOINT = re.compile(r"^(?P<proto>[a-z]+)/(?P<host>\[[^\]]+\]|[^:/]+):(?P<port>\d+)")


class TransportError(SiloquakeError, ValueError):
    """A Zenoh option that is malformed or would open more than the user asked for."""


@dataclass
class ZenohOptions:
    """How a process joins the Zenoh network. ``listen``/``connect`` are Zenoh endpoints."""

    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    allow_network: bool = False
    config_file: str | None = None

    def check(self) -> None:
        if self.mode not in MODES:
            raise TransportError(f"--mode must be one of {', '.join(MODES)}, not {self.mode!r}")
        for endpoint in self.listen:
            host = _endpoint_host(endpoint)
            if not self.allow_network and not _is_loopback(host):
                raise TransportError(
                    f"refusing to listen on {endpoint!r}: it is not a loopback address. "
                    "Pass --allow-network to open this process to a network (and read "
                    "docs/security.md for TLS and authentication)."
                )
        for endpoint in self.connect:
            _endpoint_host(endpoint)
        if self.mode == "client" and not self.connect and not self.config_file:
            raise TransportError("client mode needs at least one --connect endpoint")

    def config(self) -> zenoh.Config:
        self.check()
        if self.config_file:
            try:
                cfg = zenoh.Config.from_file(self.config_file)
            except Exception as exc:  # zenoh raises its own error type for bad files
                raise TransportError(
                    f"cannot read Zenoh config {self.config_file!r}: {exc}"
                ) from None
        else:
            cfg = zenoh.Config()
        if not self.allow_network:
            # Whatever a config file says (Zenoh's own default for an absent entry is on):
            # multicast scouting joins 224.0.0.224 on every interface and gossip passes on the
            # locators of peers met anywhere; both are for a plant network, explicitly.
            cfg.insert_json5("scouting/multicast/enabled", "false")
            cfg.insert_json5("scouting/gossip/enabled", "false")
            if json.loads(cfg.get_json("plugins_loading/enabled")):
                raise TransportError(
                    f"refusing {self.config_file}: it loads Zenoh plugins (a REST or storage "
                    "plugin listens on its own ports). Pass --allow-network to allow it."
                )
        elif not self.config_file:
            cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("mode", json.dumps(self.mode))
        if self.config_file and not self.listen and not self.allow_network:
            for endpoint in _config_endpoints(cfg, "listen", self.mode):
                if not _is_loopback(_endpoint_host(endpoint)):
                    raise TransportError(
                        f"refusing to listen on {endpoint!r} from {self.config_file}: it is not "
                        "a loopback address. Pass --allow-network to open this process to a "
                        "network (see docs/security.md)."
                    )
        if self.listen or not self.config_file:
            cfg.insert_json5("listen/endpoints", json.dumps(self.listen))
        if self.connect or not self.config_file:
            cfg.insert_json5("connect/endpoints", json.dumps(self.connect))
        return cfg


def _config_endpoints(cfg: zenoh.Config, which: str, mode: str | None = None) -> list[str]:
    """The ``listen``/``connect`` endpoints of a config for ``mode`` (default: its own mode).

    Zenoh allows a list or a list per mode; with no list at all its defaults apply, which for
    ``listen`` are ``tcp/[::]:7447`` (router) and ``tcp/[::]:0`` (peer): every interface.
    A client never listens.
    """
    mode = mode or json.loads(cfg.get_json("mode"))
    if which == "listen" and mode == "client":
        return []
    value = json.loads(cfg.get_json(f"{which}/endpoints"))
    if isinstance(value, dict):
        value = value.get(mode)
    return list(value or [])


def _endpoint_host(endpoint: str) -> str:
    m = _ENDPOINT.match(endpoint)
    if not m:
        raise TransportError(
            f"endpoint {endpoint!r} is not of the form PROTO/HOST:PORT, e.g. {DEFAULT_ENDPOINT}"
        )
    return m.group("host").strip("[]")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def add_zenoh_arguments(parser: argparse.ArgumentParser, role: str) -> None:
    """Add ``--mode/--listen/--connect/--allow-network/--zenoh-config``.

    ``role`` is ``"publisher"`` (listens on the default endpoint unless told otherwise) or
    ``"subscriber"`` (connects to it), so ``siloquake sim`` and ``siloquake record`` meet with no
    options at all; ``"router"`` listens like a publisher and runs in router mode.
    """
    g = parser.add_argument_group("Zenoh network")
    # Subscribers are clients of the publisher they connect to: a peer does not route between
    # the sessions connected to it, a client's traffic is routed, so an operator's
    # acknowledgement reaches the agent through the drivers' session.
    g.add_argument(
        "--mode",
        choices=MODES,
        default={"publisher": "peer", "router": "router"}.get(role, "client"),
        help="Zenoh session mode",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (publisher default: {DEFAULT_ENDPOINT}; "
        "non-loopback needs --allow-network)",
    )
    g.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (subscriber default: {DEFAULT_ENDPOINT})",
    )
    g.add_argument(
        "--allow-network",
        action="store_true",
        help="permit listening on non-loopback interfaces (plant network)",
    )
    g.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 config file (TLS, authentication, routers); CLI endpoints "
        "override its listen/connect lists",
    )
    parser.set_defaults(_zenoh_role=role)


def options_from_args(args: argparse.Namespace) -> ZenohOptions:
    role = getattr(args, "_zenoh_role", "subscriber")
    listen = list(args.listen or [])
    connect = list(args.connect or [])
    if not listen and not connect and not args.zenoh_config:
        (connect if role == "subscriber" else listen).append(DEFAULT_ENDPOINT)
    return ZenohOptions(
        mode=args.mode,
        listen=listen,
        connect=connect,
        allow_network=args.allow_network,
        config_file=args.zenoh_config,
    )


@contextlib.contextmanager
def open_session(
    options: ZenohOptions, wait_s: float = 0.0, retry_refused: bool = True
) -> Iterator[zenoh.Session]:
    """Open a session and always close it (an unclosed session can hang interpreter exit).

    A client cannot open before what it connects to listens; with ``wait_s`` > 0 the open is
    retried for that long (``math.inf``: until interrupted), saying once that it waits. A
    session that something listening refuses (credentials, certificates) is retried too unless
    ``retry_refused`` is False: then it is a :class:`TransportError` at once.
    """
    config = options.config()
    deadline = time.monotonic() + wait_s
    told = False
    while True:
        try:
            session = zenoh.open(config)
            break
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                raise TransportError(join_failure(options, exc)) from None
            if not told:
                where = ", ".join(_config_endpoints(options.config(), "connect"))
                print(f"waiting for {where} ...", flush=True)
                refused = _refusal(options)
                if refused and not retry_refused:
                    raise TransportError(join_failure(options, exc)) from None
                if refused:
                    print(f"  {refused}; retrying", file=sys.stderr, flush=True)
                told = True
            time.sleep(0.5)
            config = options.config()  # a config is consumed by a failed open
    try:
        yield session
    finally:
        session.close()


def _reachable(endpoint: str, timeout_s: float = 1.0) -> bool | None:
    """Whether a TCP connection to a ``tcp/`` or ``tls/`` endpoint opens (None: not TCP)."""
    m = _ENDPOINT.match(endpoint)
    if not m or m.group("proto") not in ("tcp", "tls"):
        return None
    try:
        address = (m.group("host").strip("[]"), int(m.group("port")))
        with socket.create_connection(address, timeout_s):
            return True
    except OSError:
        return False


def _secured(cfg: zenoh.Config) -> bool:
    endpoints = _config_endpoints(cfg, "connect")
    user = json.loads(cfg.get_json("transport/auth/usrpwd/user"))
    return bool(user) or any(e.startswith(("tls/", "quic/")) for e in endpoints)


def _refusal(options: ZenohOptions) -> str | None:
    """Why a failed open was refused by a reachable router, or None if nothing was reachable.

    Zenoh reports a rejected certificate or password only as "Unable to connect"; a TCP probe
    of the endpoint tells a refusal (something listens) from an unreachable endpoint.
    """
    cfg = options.config()
    reachable = [e for e in _config_endpoints(cfg, "connect") if _reachable(e)]
    if not reachable:
        return None
    if _secured(cfg):
        return (
            f"the Zenoh router at {', '.join(reachable)} accepted the connection but refused "
            "the session: check that this process's certificate is signed by the CA the router "
            "trusts (transport/link/tls connect_certificate, connect_private_key, enable_mtls: "
            "true), that root_ca_certificate is the CA of the router's certificate and that "
            "certificate names the host connected to, and the user name and password "
            "(transport/auth/usrpwd); the router's log names the cause (docs/security.md)"
        )
    return (
        f"something listens at {', '.join(reachable)} but refused the Zenoh session: a TLS "
        "or password-protected router needs its --zenoh-config (docs/security.md), or it is "
        "not a Zenoh endpoint"
    )


def join_failure(options: ZenohOptions, exc: Exception) -> str:
    """A clear message for a session that could not open: refused, unreachable, or bad listen."""
    exc = plain_text(exc)  # no Rust source place (`` at /root/...rs:447.``)
    cfg = options.config()
    connect = _config_endpoints(cfg, "connect")
    if not connect:
        return f"cannot open a Zenoh session listening on {options.listen or 'its config'}: {exc}"
    refused = _refusal(options)
    if refused:
        return f"cannot join Zenoh: {refused} (zenoh: {exc})"
    return (
        f"cannot join Zenoh at {', '.join(connect)}: nothing accepts connections there; is "
        f"the router (or publishing process) running, and is the endpoint (protocol, host, "
        f"port) right? (zenoh: {exc})"
    )


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (for tests and the one-command demo)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_pair(port: int | None = None) -> tuple[ZenohOptions, ZenohOptions]:
    """Options for one listening and one connecting session on a fresh loopback port."""
    endpoint = f"tcp/127.0.0.1:{port or free_port()}"
    return ZenohOptions(listen=[endpoint]), ZenohOptions(connect=[endpoint])


@dataclass
class Received:
    """One payload as it arrived: key expression, bytes, and receive time (ns, wall clock)."""

    key: str
    payload: bytes
    receive_ns: int


class PayloadSubscription:
    """A subscriber whose samples wait in Zenoh's FIFO channel until a worker takes them.

    Keeping the Zenoh callback thread free of work is what lets a blocking-congestion publisher run
    at full speed; when the FIFO is full Zenoh applies back-pressure rather than dropping.

    With ``backfill`` (the default) it is a ``zenoh.ext`` advanced subscriber: it recovers the
    samples it missed (a gap in a publisher's numbering, or a heartbeat announcing a sample it
    never got) from the advanced publishers' caches (``drivers.publisher.declare_cached``), and
    with ``history`` it also asks them for what they hold on declaration, and publishers that
    appear later too (delivered publisher after publisher: see :func:`fetch_cached` for all of
    it at once). What could not be recovered (no longer cached, publisher gone) is counted in
    ``missed`` (samples) and ``missed_by_source`` (per publisher id, bounded); ``missed_events``
    counts notifications.
    """

    def __init__(
        self,
        session: zenoh.Session,
        selector: str,
        capacity: int = 65536,
        remote_only: bool = False,
        backfill: bool = True,
        history: bool = True,
    ) -> None:
        # remote_only: skip what this session publishes itself (the agent's own results).
        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        self.missed = 0
        self.missed_events = 0
        self.missed_by_source: dict[str, int] = {}
        self._miss_listener = None
        if backfill:
            self._sub = zenoh.ext.declare_advanced_subscriber(
                session,
                selector,
                zenoh.handlers.FifoChannel(capacity),
                allowed_origin=origin,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True) if history else None,
                recovery=zenoh.ext.RecoveryConfig(heartbeat=True),
            )
            self._miss_listener = self._sub.sample_miss_listener(self._on_miss)
        else:
            self._sub = session.declare_subscriber(
                selector, zenoh.handlers.FifoChannel(capacity), allowed_origin=origin
            )
        self.closed = False  # set once the session went away under us

    def _on_miss(self, miss: zenoh.ext.Miss) -> None:
        # Zenoh callback thread: counters only.
        self.missed += int(miss.nb)
        self.missed_events += 1
        source = str(miss.source)
        if source in self.missed_by_source or len(self.missed_by_source) < 1000:
            self.missed_by_source[source] = self.missed_by_source.get(source, 0) + int(miss.nb)

    def _try_recv(self) -> zenoh.Sample | None:
        try:
            return self._sub.try_recv()
        except zenoh.ZError:  # "channel is empty and closed": the session was closed
            self.closed = True
            return None

    def poll(self, timeout_s: float = 0.1) -> Received | None:
        """Next payload, or None if nothing arrived within ``timeout_s`` (or ``closed``)."""
        deadline = time.monotonic() + timeout_s
        while not self.closed:
            sample = self._try_recv()
            if sample is not None:
                return Received(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.0005)
        return None

    def drain(self) -> list[Received]:
        """Everything waiting right now, without blocking."""
        out = []
        while (sample := self._try_recv()) is not None:
            out.append(Received(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        return out

    def close(self) -> None:
        if self._miss_listener is not None:
            self._miss_listener.undeclare()
        self._sub.undeclare()

    def __enter__(self) -> PayloadSubscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def fetch_cached(session: zenoh.Session, selector: str, timeout_s: float = 5.0) -> list[Received]:
    """Everything the advanced publishers on ``selector`` hold in their caches, as received
    payloads (oldest first per publisher). Their cache queryables answer on
    ``<key>/@adv/pub/...`` with samples on the key itself, hence replies on any key."""
    out = []
    replies = session.get(
        f"{selector}/@adv/pub/**",
        accept_replies=zenoh.ReplyKeyExpr.ANY,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
    )
    for reply in replies:
        if reply.ok is not None:
            out.append(
                Received(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), time.time_ns())
            )
    return out
