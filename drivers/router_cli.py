"""``siloquake router``: a Zenoh router that drivers, agents, recorders and viewers join as clients.

One router per site keeps a single listening endpoint (the only one to secure, see
docs/security.md) and routes between any number of bins' drivers and agents. It carries no
siloquake logic: key isolation between bins comes from the key expressions of the wire contract.

Zenoh's own log goes to stdout at ``warn`` (``RUST_LOG`` overrides), so TLS handshake failures
("invalid peer certificate", "peer sent no certificates") are visible. Zenoh 1.10 logs an
access-control refusal only at ``trace`` level, in the same words as every permitted message;
when the config enables ``access_control`` the router therefore turns that trace on for the ACL
module only, reads its own log through a pipe, drops the permitted lines and prints each refused
message a client sent as one ``ACL REFUSED`` line on stderr (at most one line per client, message
kind and key per :data:`REPEAT_S`, with the count of repeats, and at most
:data:`LINES_PER_CLIENT` lines per client per interval: beyond, one summary line per client and
interval with its counts, so a client refused on a thousand keys cannot flood the log). A wrong
user name or password, or none at all from a client whose certificate was valid, is said by
zenoh only at ``debug`` level (``UsrPwd extension - Recv OpenSyn. Invalid password.``, ``Recv
InitSyn. Expected extension.``): it is printed as a ``LOGIN REFUSED`` line. TLS rejections are
zenoh warnings on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import TextIO

from drivers.transport import (
    TransportError,
    _config_endpoints,
    add_zenoh_arguments,
    open_session,
    options_from_args,
)

ACL_TARGET = "zenoh::net::routing::interceptor::access_control"
# Where zenoh 1.10 says (at debug level) that a client's user name or password was wrong.
LOGIN_TARGET = "zenoh_transport::unicast::establishment::accept"
_LOGIN = re.compile(r"(UsrPwd extension - .*?(?:Invalid [^.]*|Expected extension)\.)")
REPEAT_S = 10.0  # a repeated refusal (same client, message kind, key) is summarised this often
LINES_PER_CLIENT = 5  # refusal lines per client per REPEAT_S; beyond, one summary per interval
MAX_SUMMARY_KEYS = 1000  # (kind, key) counted per client in a summary; beyond, shared
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_THREAD = re.compile(r"ThreadId\((\d+)\)")
# "<zid> on <subject> is unauthorized to Put (ingress) on <key>" or
# "Using cached result: <zid> is unauthorized to Put (ingress) on <key>"
_DECISION = re.compile(
    r"access_control: (?P<cached>Using cached result: )?(?P<zid>[0-9a-f]+)"
    r"(?: on (?P<subject>\S+))? is (?P<verdict>authorized|unauthorized) to "
    r"(?P<action>[A-Za-z/ ]+?) \((?P<flow>ingress|egress)\) on (?P<key>\S+)"
)
_CACHING = re.compile(r"ACL \(ingress\): caching permissions for `(?P<key>[^`]*)`")
# zenoh 1.10, debug: "New transport link accepted from <zid> to <own zid>: ... src: <endpoint>"
_ACCEPTED = re.compile(
    r"New transport link accepted from (?P<zid>[0-9a-f]+).*?src: (?P<src>[^,\s]+), "
    r"dst: (?P<dst>[^,\s]+)"
)
MAX_SESSIONS_SAID = 10_000  # sessions whose admission and identity are printed (bounded state)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "router",
        description=(
            "Run a Zenoh session in router mode until interrupted. Point every other siloquake "
            "process at it with --mode client --connect ENDPOINT. Listens on loopback by "
            "default; a plant-network endpoint needs --allow-network and should use TLS, "
            "authentication and access control (docs/security.md, docs/zenoh-secure/)."
        ),
    )
    add_zenoh_arguments(p, role="router")
    p.add_argument(
        "--no-log-refusals",
        action="store_true",
        help="do not capture Zenoh's access-control trace to print refused messages (saves "
        "one log line per routed message being parsed and dropped)",
    )
    p.set_defaults(func=run)


class RefusalLog:
    """Turn Zenoh's access-control trace lines into one clear line per refused client message.

    Zenoh (1.10) evaluates a message against each ACL subject the client matches, logging one
    "is unauthorized" line per subject that does not allow it, until one does ("is authorized"):
    a message is refused only if no "authorized" line for it follows on the same thread, so an
    "unauthorized" line is held until the next line of its thread (or :meth:`flush`) decides.
    Only refusals of what a client *sent* (``ingress``) are reported; ``egress`` refusals are the
    router declining to forward declarations to a client, which is routine. When Zenoh caches a
    key's permissions it evaluates every message kind (lines right after "caching permissions
    for `key`" on the same thread): those are not attempts and are skipped.
    """

    def __init__(self, out: Callable[[str], None], repeat_s: float = REPEAT_S) -> None:
        self._out = out
        self._repeat_s = repeat_s
        self._caching: dict[str, str] = {}  # thread id -> key whose permissions are being cached
        self._pending: dict[str, tuple[tuple[str, str, str], float]] = {}  # thread id -> refusal
        self._subjects: dict[str, str] = {}  # zid -> subject as zenoh described it
        self._last: dict[tuple[str, str, str], tuple[float, int]] = {}
        self._lock = threading.Lock()
        self.refused = 0
        self._said: set[str] = set()  # zids whose identity was printed
        # zid -> [interval start, lines printed in it, {(kind, key): refusals not printed}]
        self._window: dict[str, list] = {}

    def feed(self, line: str) -> bool:
        """Handle one log line; True if it belonged to the access-control module."""
        if LOGIN_TARGET in line:
            clean = _ANSI.sub("", line)
            m = _LOGIN.search(clean)
            if m and m.group(1).endswith("Expected extension."):
                # mTLS comes first: this client's certificate was accepted, it sent no login
                self._out(
                    "siloquake router: LOGIN REFUSED: a client with a valid certificate sent no "
                    f"user name and password ({m.group(1)})"
                )
            elif m:
                self._out(f"siloquake router: LOGIN REFUSED: {m.group(1)}")
            elif (a := _ACCEPTED.search(clean)) is not None:
                # Past TLS and user/password; its identity is printed with its first message.
                self._out(
                    f"siloquake router: ADMITTED session zenoh id {a.group('zid')} (link "
                    f"{a.group('src')} - {a.group('dst')})"
                )
            return True
        if ACL_TARGET not in line:
            return False
        line = _ANSI.sub("", line)
        m = _THREAD.search(line)
        tid = m.group(1) if m else ""
        with self._lock:
            c = _CACHING.search(line)
            d = None if c else _DECISION.search(line)
            what = (d.group("zid"), d.group("action"), d.group("key")) if d else None
            pending = self._pending.pop(tid, None)
            if pending and (pending[0] != what or d.group("cached")):
                self._report(*pending[0])  # nothing allowed it after all
            if c:
                self._caching[tid] = c.group("key")
                return True
            if d is None:
                return True
            if d.group("subject"):
                zid = d.group("zid")
                self._subjects.setdefault(zid, d.group("subject"))
                if zid not in self._said and len(self._said) < MAX_SESSIONS_SAID:
                    self._said.add(zid)
                    who = _describe(self._subjects[zid])
                    self._out(f"siloquake router: session zenoh id {zid} is {who or 'anonymous'}")
            if not d.group("cached") and self._caching.get(tid) == d.group("key"):
                return True  # evaluated while caching a key, not a message
            self._caching.pop(tid, None)
            if d.group("verdict") == "unauthorized" and d.group("flow") == "ingress":
                if d.group("cached"):
                    self._report(*what)  # a cached result is final
                else:
                    self._pending[tid] = (what, time.monotonic())
        return True

    def flush(self, older_than_s: float = 0.0, now: float | None = None) -> None:
        """Report held refusals that no later line allowed (older than ``older_than_s``), and
        the summary of each client whose interval ended (all of them with ``older_than_s`` 0).
        ``now``: the monotonic clock (tests)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            for tid, (what, t) in list(self._pending.items()):
                if now - t >= older_than_s:
                    del self._pending[tid]
                    self._report(*what, now=now)
            for zid, (start, _lines, hidden) in list(self._window.items()):
                if now - start >= self._repeat_s or not older_than_s:
                    del self._window[zid]
                    if hidden:
                        self._summarise(zid, hidden, now - start)
            if len(self._last) > MAX_SESSIONS_SAID:  # bounded: forget quiet (client, key)s
                self._last = {k: v for k, v in self._last.items() if now - v[0] < self._repeat_s}

    def _summarise(self, zid: str, hidden: dict[tuple[str, str], int], span_s: float) -> None:
        (action, key), top = max(hidden.items(), key=lambda kv: kv[1])
        who = _describe(self._subjects.get(zid, ""))
        self._out(
            f"siloquake router: ACL REFUSED {sum(hidden.values())} more message(s) on "
            f"{len(hidden)} key(s) from zenoh id {zid}{' (' + who + ')' if who else ''} in "
            f"{max(span_s, 0.0):.0f} s, not listed one by one; most: {action} on {key} ({top})"
        )

    def _report(self, zid: str, action: str, key: str, now: float | None = None) -> None:
        self.refused += 1
        now = time.monotonic() if now is None else now
        k = (zid, action, key)
        last, repeats = self._last.get(k, (-float("inf"), 0))
        if now - last < self._repeat_s:
            self._last[k] = (last, repeats + 1)
            return
        window = self._window.get(zid)
        if window is None or now - window[0] >= self._repeat_s:
            if window is not None and window[2]:
                self._summarise(zid, window[2], now - window[0])
            window = self._window[zid] = [now, 0, {}]
        if window[1] >= LINES_PER_CLIENT:
            hidden = window[2]
            if (action, key) not in hidden and len(hidden) >= MAX_SUMMARY_KEYS:
                action, key = "(any)", "<other keys>"
            hidden[(action, key)] = hidden.get((action, key), 0) + 1
            return
        window[1] += 1
        again = f" (and {repeats} more since {self._repeat_s:g} s ago)" if repeats else ""
        who = _describe(self._subjects.get(zid, ""))
        self._out(
            f"siloquake router: ACL REFUSED {action} on {key} from zenoh id {zid}"
            f"{' (' + who + ')' if who else ''}{again}"
        )
        self._last[k] = (now, 0)


def _describe(subject: str) -> str:
    """``Interface(lo)+CertCommonName(x)+Username(y)`` to ``interface lo, cert CN x, user y``."""
    names = {"CertCommonName": "cert CN", "Username": "user", "Interface": "interface"}
    parts = [
        f"{names[m.group(1)]} {m.group(2)}"
        for m in re.finditer(r"(CertCommonName|Username|Interface)\(([^)]*)\)", subject)
    ]
    return ", ".join(parts)


def _capture_zenoh_log(log: RefusalLog) -> TextIO:
    """Route this process's fd 1 (where zenoh logs) through ``log``; returns the real stdout."""
    real = os.fdopen(os.dup(1), "w", buffering=1)
    r, w = os.pipe()
    os.dup2(w, 1)
    os.close(w)
    sys.stdout = real

    def pump() -> None:
        with os.fdopen(r, "r", errors="replace") as pipe:
            for line in pipe:
                if not log.feed(line):
                    real.write(line)

    def flusher() -> None:
        while True:
            time.sleep(0.5)
            log.flush(older_than_s=0.5)

    threading.Thread(target=pump, name="zenoh-log", daemon=True).start()
    threading.Thread(target=flusher, name="acl-flush", daemon=True).start()
    return real


def _guarded(options) -> bool:
    """Whether the config enables access control or user/password authentication."""
    cfg = options.config()
    try:
        acl = json.loads(cfg.get_json("access_control/enabled")) is True
        users = json.loads(cfg.get_json("transport/auth/usrpwd/dictionary_file"))
    except Exception:  # noqa: BLE001 - a zenoh version without the keys: nothing to capture
        return False
    return acl or bool(users)


def run(args: argparse.Namespace) -> int:
    try:
        options = options_from_args(args)
        level = os.environ.get("RUST_LOG") or "warn"
        if _guarded(options) and not args.no_log_refusals:
            log = RefusalLog(lambda s: print(s, file=sys.stderr, flush=True))
            _capture_zenoh_log(log)
            os.environ["RUST_LOG"] = f"{level},{ACL_TARGET}=trace,{LOGIN_TARGET}=debug"
        import zenoh

        zenoh.init_log_from_env_or(level)
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        with open_session(options):
            where = ", ".join(options.listen or _config_endpoints(options.config(), "listen"))
            print(f"zenoh {options.mode} listening on {where}", flush=True)
            try:
                stop.wait()
            except KeyboardInterrupt:
                pass
    except TransportError as exc:
        print(f"siloquake router: {exc}", file=sys.stderr)
        return 2
    return 0
