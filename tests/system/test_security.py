"""Network exposure and the secured deployment, with real processes on loopback.

1. Defaults: the router, simulated drivers, agent (with its Rerun web viewer), recorder and demo,
   started with default options (only a free loopback port instead of the fixed 7447), listen on
   loopback only and open no multicast-scouting socket; inspected with psutil.
2. The secured deployment of docs/security.md, run from the very files in docs/zenoh-secure/
   (placeholders replaced by certificates generated here with ``cryptography``): mutual TLS,
   user/password and access control. The real drivers and agent work through it; a client with a
   valid plant certificate but no operator identity cannot acknowledge an alarm (put or query)
   nor publish under ``silo/*/agent/**``: the agent does not act on it, an operator's
   acknowledgement is acted on, and the router prints each refusal.
3. A refused login (wrong password, certificate of another CA, router certificate not trusted)
   or an unreachable router gives a message naming the likely cause, for the API and commands.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import socket
import subprocess
import sys
import time
from collections import namedtuple
from pathlib import Path

import psutil
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from agent.service.status_cli import fetch_status
from drivers import wire
from drivers.router_cli import RefusalLog
from drivers.transport import TransportError, ZenohOptions, free_port, open_session

ROOT = Path(__file__).resolve().parents[2]
SECURE_DOCS = ROOT / "docs" / "zenoh-secure"
ROLES = ("driver", "agent", "operator", "viewer")
BIN = "tlo1"
LOOPBACK = {"127.0.0.1", "::1"}


# ----------------------------------------------------------------------------- processes
def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}
    env["PYTHONUNBUFFERED"] = "1"
    return env


class Proc:
    """A ``siloquake`` subprocess with its stdout/stderr in files."""

    def __init__(self, tmp: Path, name: str, *args: str) -> None:
        self.out, self.err = tmp / f"{name}.out", tmp / f"{name}.err"
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "agent.cli", *args],
            cwd=tmp,
            env=_env(),
            stdin=subprocess.DEVNULL,
            stdout=self.out.open("w"),
            stderr=self.err.open("w"),
            start_new_session=True,
        )

    def text(self) -> str:
        return self.out.read_text() + self.err.read_text()

    def wait_for(self, pattern: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if re.search(pattern, self.text()):
                return
            if self.popen.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"no {pattern!r} from {self.popen.args[3:]}:\n{self.text()[-3000:]}")

    def stop(self) -> None:
        if self.popen.poll() is None:
            self.popen.terminate()
            try:
                self.popen.wait(10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(5)


@pytest.fixture
def procs():
    started: list[Proc] = []
    yield started
    for p in started:  # all at once, then wait: each takes a moment to close its session
        if p.popen.poll() is None:
            p.popen.terminate()
    for p in started:
        p.stop()


def _sockets(pid: int) -> list:
    """inet sockets of a process and all its children (the agent's rerun viewer)."""
    proc = psutil.Process(pid)
    out = []
    for p in [proc, *proc.children(recursive=True)]:
        try:
            out += [(p.name(), c) for c in p.net_connections(kind="inet")]
        except psutil.NoSuchProcess:
            pass
    return out


def exposure(socks: list) -> list[str]:
    """What of ``(process name, psutil connection)`` pairs is reachable beyond loopback."""
    bad = []
    for name, c in socks:
        if c.type == socket.SOCK_STREAM and c.status == psutil.CONN_LISTEN:
            if c.laddr.ip not in LOOPBACK:
                bad.append(f"{name} listens on {c.laddr.ip}:{c.laddr.port}")
        elif c.type == socket.SOCK_DGRAM:  # zenoh scouting: 224.0.0.224:7446 and 0.0.0.0:*
            if c.laddr.port == 7446 or c.laddr.ip not in LOOPBACK:
                bad.append(f"{name} has a UDP socket on {c.laddr.ip}:{c.laddr.port}")
    return bad


def test_exposure_check_flags_zenoh_default_scouting():
    # The sockets of a zenoh 1.10 session opened with zenoh's own defaults (multicast scouting
    # on) and a loopback listener, as psutil listed them (measured once, not re-run here: it
    # would scout on the machine's network).
    Addr = namedtuple("Addr", "ip port")
    Conn = namedtuple("Conn", "type status laddr")
    zenoh_defaults = [
        ("python", Conn(socket.SOCK_DGRAM, psutil.CONN_NONE, Addr("0.0.0.0", 48869))),
        ("python", Conn(socket.SOCK_DGRAM, psutil.CONN_NONE, Addr("224.0.0.224", 7446))),
        ("python", Conn(socket.SOCK_STREAM, psutil.CONN_LISTEN, Addr("127.0.0.1", 41539))),
    ]
    assert len(exposure(zenoh_defaults)) == 2
    router_default = [("python", Conn(socket.SOCK_STREAM, psutil.CONN_LISTEN, Addr("::", 7447)))]
    assert exposure(router_default) == ["python listens on :::7447"]
    assert exposure(zenoh_defaults[2:]) == []


# --------------------------------------------------------------------------- 1. defaults
@pytest.mark.timeout(120)
def test_default_processes_listen_on_loopback_only_without_scouting(tmp_path, procs):
    data_ep = f"tcp/127.0.0.1:{free_port()}"
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    grpc_port, web_port = free_port(), free_port()
    procs.append(Proc(tmp_path, "router", "router", "--listen", router_ep))
    procs.append(
        Proc(tmp_path, "sim", "sim", "--listen", data_ep, "--duration", "60", "--speed", "1")
    )
    procs.append(
        Proc(tmp_path, "demo", "demo", "--duration", "60", "--speed", "1", "--no-hht",
             "--out", str(tmp_path / "demo"))
    )  # fmt: skip
    router, sim, demo = procs
    sim.wait_for("simulating", 30)  # listening: the clients below do not wait for it
    procs.append(
        Proc(tmp_path, "agent", "agent", "--connect", data_ep, "--no-hht", "--web",
             "--viewer-port", str(grpc_port), "--web-port", str(web_port))
    )  # fmt: skip
    procs.append(Proc(tmp_path, "record", "record", "--connect", data_ep, str(tmp_path / "r.mcap")))
    agent, record = procs[3:]
    router.wait_for("listening on", 30)
    agent.wait_for(r"Rerun web viewer: http://127\.0\.0\.1", 60)
    record.wait_for("recording", 30)
    demo.wait_for("Zenoh on", 30)
    time.sleep(2.0)  # the demo's drivers, agent and recorder sessions are open by now

    listening = {}
    for p in procs:
        assert p.popen.poll() is None, f"{p.popen.args[3]} exited:\n{p.text()[-2000:]}"
        socks = _sockets(p.popen.pid)
        assert exposure(socks) == [], f"{p.popen.args[3]} is exposed"
        for name, c in socks:
            if c.type == socket.SOCK_STREAM and c.status == psutil.CONN_LISTEN:
                listening.setdefault(p.popen.args[3], set()).add((name, c.laddr.ip, c.laddr.port))
    # The inspection saw the sockets it should have (so the loop above checked something).
    port = lambda ep: int(ep.rsplit(":", 1)[1])  # noqa: E731
    assert ("127.0.0.1", port(router_ep)) in {(ip, pt) for _, ip, pt in listening["router"]}
    assert ("127.0.0.1", port(data_ep)) in {(ip, pt) for _, ip, pt in listening["sim"]}
    agent_ports = {pt for name, ip, pt in listening["agent"]}
    assert {grpc_port, web_port} <= agent_ports, listening["agent"]  # rerun, on loopback
    assert listening["demo"], "the demo's drivers listen on a loopback port"
    assert "record" not in listening, "the recorder is a client: it listens on nothing"


# ------------------------------------------------------------------- 2. secured deployment
def _key():
    return ec.generate_private_key(ec.SECP256R1())


def _cert(subject: str, key, issuer: x509.Name, issuer_key, ca: bool = False):
    now = datetime.datetime.now(datetime.UTC)
    b = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True)
    )
    if ca:
        usage = dict.fromkeys(
            ("content_commitment", "key_encipherment", "data_encipherment", "key_agreement",
             "encipher_only", "decipher_only"), False,
        )  # fmt: skip
        b = b.add_extension(
            x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, **usage),
            critical=True,
        )
    else:
        names = [x509.DNSName("siloquake-router"), x509.DNSName("localhost"),
                 x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]  # fmt: skip
        b = b.add_extension(x509.SubjectAlternativeName(names), critical=False)
        usages = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
        b = b.add_extension(x509.ExtendedKeyUsage(usages), critical=False)
    return b.sign(issuer_key, hashes.SHA256())


def _write_pair(folder: Path, name: str, key, cert) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.key").write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    (folder / f"{name}.crt").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def make_pki(folder: Path, ca_name: str, names: list[str]) -> None:
    """A CA (``ca.key``/``ca.crt``) and, per name, ``<name>.key``/``.crt`` with CN = name."""
    ca_key = _key()
    ca_subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ca_name)])
    _write_pair(folder, "ca", ca_key, _cert(ca_name, ca_key, ca_subject, ca_key, ca=True))
    for n in names:
        k = _key()
        _write_pair(folder, n.removeprefix("siloquake-"), k, _cert(n, k, ca_subject, ca_key))


def deploy(tmp: Path, port: int) -> dict[str, Path]:
    """docs/zenoh-secure/*.json5 with generated certificates, passwords and a loopback port."""
    tls = tmp / "tls"
    make_pki(tls, "siloquake test plant CA", [f"siloquake-{n}" for n in ("router", *ROLES)])
    passwords = {r: f"pw-{r}-{os.urandom(6).hex()}" for r in ROLES}
    users = tmp / "zenoh-users.txt"
    users.write_text("".join(f"siloquake-{r}:{pw}\n" for r, pw in passwords.items()))
    files = {}
    for src in sorted(SECURE_DOCS.glob("*.json5")):
        text = src.read_text()
        for placeholder, value in (
            ("/etc/siloquake/tls/", f"{tls}/"),
            ("/etc/siloquake/zenoh-users.txt", str(users)),
            ("tls/0.0.0.0:7447", f"tls/127.0.0.1:{port}"),
            ("tls/siloquake-router:7447", f"tls/127.0.0.1:{port}"),
            *((f"CHANGE-ME-{r}", pw) for r, pw in passwords.items()),
        ):
            text = text.replace(placeholder, value)
        assert "/etc/siloquake" not in text and "CHANGE-ME" not in text, src.name
        files[src.stem] = tmp / src.name
        files[src.stem].write_text(text)
    assert set(files) == {"router", *ROLES}, sorted(files)
    return files


def _variant(path: Path, tmp: Path, name: str, **replace: str) -> ZenohOptions:
    text = path.read_text()
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    (tmp / f"{name}.json5").write_text(text)
    return ZenohOptions(mode="client", config_file=str(tmp / f"{name}.json5"))


def _ack(who: str) -> bytes:
    return wire.encode_record(wire.AckMsg(alert_id=0, who=who, t_ns=time.time_ns()))


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    """A router running docs/zenoh-secure/router.json5, and the client configs."""
    tmp = tmp_path_factory.mktemp("secure")
    port = free_port()
    files = deploy(tmp, port)
    router = Proc(tmp, "router", "router", "--zenoh-config", str(files["router"]))
    try:
        router.wait_for("listening on", 30)
        yield tmp, port, files, router
    finally:
        router.stop()


@pytest.mark.timeout(150)
def test_secured_deployment_refuses_and_logs_unauthorised_acknowledgements(secure, procs):
    tmp, port, files, router = secure
    client = lambda role: ZenohOptions(mode="client", config_file=str(files[role]))  # noqa: E731
    with open_session(client("viewer")) as viewer:
        events, data_keys = [], set()

        def on_sample(s: zenoh.Sample) -> None:
            key = str(s.key_expr)
            if key == wire.alert_key(BIN):
                events.append(wire.decode_alert(s.payload.to_bytes()))
            elif "/agent/" not in key:
                data_keys.add(key)

        sub = viewer.declare_subscriber(f"silo/{BIN}/**", on_sample)
        agent = Proc(tmp, "agent", "agent", "--zenoh-config", str(files["agent"]), "--no-hht",
                     "--idle-timeout", "20")  # fmt: skip
        record = Proc(tmp, "record", "record", "--zenoh-config", str(files["viewer"]),
                      "--keys", f"silo/{BIN}/ni/**", "--idle-timeout", "4",
                      str(tmp / "rec.mcap"))  # fmt: skip
        procs += [agent, record]
        agent.wait_for("waiting for silo", 60)
        record.wait_for("recording", 60)
        sim = Proc(tmp, "sim", "sim", "--mode", "client", "--zenoh-config", str(files["driver"]),
                   "--scenario", "model-400-quake", "--duration", "20", "--speed", "4")  # fmt: skip
        procs.append(sim)

        def wait(cond, timeout_s: float, what: str) -> None:
            deadline = time.monotonic() + timeout_s
            while not cond() and time.monotonic() < deadline:
                time.sleep(0.1)
            assert cond(), f"{what}\nagent:\n{agent.text()[-2000:]}\nsim:\n{sim.text()[-2000:]}"

        # The real drivers and agent work through TLS + usrpwd + ACL: an alarm comes out.
        wait(lambda: any(e.kind == "raised" for e in events), 60, "no alert raised")
        # A read-only client sees the agent alive (`siloquake status`, `alerts`), not "down".
        statuses, problems = fetch_status(viewer, "*", 5.0)
        assert [s.bin_id for s in statuses] == [BIN], (problems, router.err.read_text()[-2000:])
        assert any("/ni/accel/" in k for k in data_keys) and any("/hbm/" in k for k in data_keys)
        acked = lambda: [e for e in events if e.kind == "acknowledged"]  # noqa: E731

        # An admitted client (plant certificate + password) that is not an operator, and a
        # driver, try to silence the alarm and to forge an alert; a client ...
        forged = wire.encode_record(
            wire.AlertRecordMsg(bin_id=BIN, kind="cleared", rule="forged", message="forged")
        )
        for role in ("viewer", "driver"):
            with open_session(client(role)) as intruder:
                time.sleep(0.2)
                intruder.put(wire.ack_key(BIN), _ack(f"intruder-{role}"))
                replies = list(
                    intruder.get(wire.ack_key(BIN), payload=_ack(f"intruder-{role}"), timeout=1.0)
                )
                assert [r for r in replies if r.ok is not None] == [], "the agent answered"
                intruder.put(wire.alert_key(BIN), forged)
                intruder.put(f"silo/{BIN}/agent/mass/ore_mass", b"\x00" * 8)
                time.sleep(0.5)
        assert acked() == [], "the agent acted on an unauthorised acknowledgement"
        assert not any(e.rule == "forged" for e in events), "a forged alert was delivered"

        # Identity from the network (issue 16): on the operator's own key the agent journals
        # the user the ACL let write it, not the payload's "who"; nobody else may write it.
        own = wire.user_ack_key(BIN, "siloquake-operator")
        # the quake alarm (latched until acknowledged), not a warning that may have cleared
        wait(lambda: any(e.kind == "raised" and e.rule == "quake_level" for e in events), 60,
             "no quake alarm raised")  # fmt: skip
        alarm = next(e for e in events if e.kind == "raised" and e.rule == "quake_level")
        with open_session(client("driver")) as intruder:
            time.sleep(0.2)
            forged = wire.encode_record(wire.AckMsg(alert_id=alarm.alert_id, who="x"))
            assert not [r for r in intruder.get(own, payload=forged, timeout=1.0) if r.ok]
        n_acked = len(acked())
        with open_session(client("operator")) as operator:
            time.sleep(0.2)
            ack = wire.AckMsg(alert_id=alarm.alert_id, who="the boss", note="checked")
            replies = list(operator.get(own, payload=wire.encode_record(ack), timeout=5.0))
            assert [r.ok.payload.to_bytes() for r in replies if r.ok] == [b"queued"]
        wait(lambda: len(acked()) > n_acked, 10, "the own-key acknowledgement was not acted on")
        mine = acked()[n_acked:]
        assert [e.alert_id for e in mine] == [alarm.alert_id], mine
        assert mine[0].message == "siloquake-operator: checked (payload said 'the boss')", mine
        # ... while the operator's acknowledgement (a query, answered by the agent alone: an
        # admitted client's queryable on the ack key is not declared to the router) is acted on.
        with (
            open_session(client("viewer")) as squatter,
            open_session(client("operator")) as operator,
        ):
            fake = squatter.declare_queryable(wire.ack_key(BIN), lambda q: q.reply(q.key_expr, b""))
            time.sleep(0.3)
            replies = list(operator.get(wire.ack_key(BIN), payload=_ack("op-test"), timeout=5.0))
            assert [r.ok.payload.to_bytes() for r in replies if r.ok] == [b"queued"]
            wait(lambda: len(acked()) > n_acked + 1, 10, "the operator's ack was not acted on")
            fake.undeclare()
        assert "op-test" in acked()[n_acked + 1].message or "op-test" in agent.text()
        sub.undeclare()
        # The recorder (viewer identity) got the samples and the channel metadata.
        assert record.popen.wait(30) == 0, record.text()
        assert re.search(r"recorded [1-9]\d* blocks", record.text()), record.text()
        assert "without channel metadata" not in record.text(), record.text()
        agent.stop()
        sim.stop()

    # The router printed every refused attempt, naming the client's identity; nothing of the
    # legitimate drivers or agent was refused.
    log = router.err.read_text()
    refused = [line for line in log.splitlines() if "ACL REFUSED" in line]
    for role in ("viewer", "driver"):
        who = f"cert CN siloquake-{role}, user siloquake-{role}"
        for what in ("Put on silo/tlo1/agent/alert/ack", "Query on silo/tlo1/agent/alert/ack"):
            assert any(what in line and who in line for line in refused), (what, who, log)
        assert any("Put on silo/tlo1/agent/alert/event" in ln and who in ln for ln in refused)
    assert any("Declare Queryable on silo/tlo1/agent/alert/ack" in ln for ln in refused), log
    assert all("siloquake-viewer" in ln or "siloquake-driver" in ln for ln in refused), refused
    assert not any("cert CN siloquake-agent" in ln for ln in refused), refused
    # Admitted sessions are logged, each once with the identity the router authenticated.
    assert "ADMITTED session zenoh id" in log, log
    for role in ("agent", "driver", "operator"):
        who = f"cert CN siloquake-{role}, user siloquake-{role}"
        said = [ln for ln in log.splitlines() if "session zenoh id" in ln and who in ln]
        assert said, (role, log)


@pytest.mark.timeout(90)
def test_refused_login_names_the_likely_causes(secure, tmp_path, procs):
    tmp, port, files, router = secure
    rogue = tmp_path / "rogue"
    make_pki(rogue, "someone else's CA", ["siloquake-operator"])
    nologin = tmp_path / "nologin.json5"
    nologin.write_text(re.sub(r"usrpwd: \{[^}]*\},?", "", files["operator"].read_text()))
    cases = {
        "wrong password": _variant(files["operator"], tmp_path, "wrongpw",
                                   **{'password: "pw-operator': 'password: "x'}),
        "certificate of another CA": _variant(
            files["operator"], tmp_path, "roguecert",
            **{f"{tmp}/tls/operator.": f"{rogue}/operator."}),
        "router not trusted": _variant(files["operator"], tmp_path, "rogueca",
                                       **{f"{tmp}/tls/ca.crt": f"{rogue}/ca.crt"}),
        # a valid certificate without credentials (issue 16, finding 8: the router said nothing)
        "no user name and password": ZenohOptions(mode="client", config_file=str(nologin)),
    }  # fmt: skip
    for case, options in cases.items():
        with pytest.raises(TransportError) as err:
            with open_session(options):
                pass
        msg = str(err.value)
        assert f"127.0.0.1:{port}" in msg and "refused the session" in msg, (case, msg)
        assert "certificate" in msg and "password" in msg, (case, msg)
    # Nothing listening: said so, not blamed on certificates.
    nowhere = _variant(files["operator"], tmp_path, "nowhere",
                       **{f"127.0.0.1:{port}": f"127.0.0.1:{free_port()}"})  # fmt: skip
    with pytest.raises(TransportError, match="nothing accepts connections") as err:
        with open_session(nowhere):
            pass
    assert "password" not in str(err.value)

    # The commands say the same: the recorder exits, the agent keeps retrying and says why.
    rec = Proc(tmp_path, "rec", "record", "--zenoh-config", cases["wrong password"].config_file,
               str(tmp_path / "x.mcap"))  # fmt: skip
    agent = Proc(tmp_path, "agent", "agent", "--zenoh-config",
                 cases["certificate of another CA"].config_file)  # fmt: skip
    procs += [rec, agent]
    assert rec.popen.wait(60) != 0
    assert "refused the session" in rec.text() and "password" in rec.text()
    agent.wait_for(r"refused the session.*certificate.*retrying", 60)
    # The router's side of it: TLS failures are zenoh warnings on its stdout, a wrong password
    # a LOGIN REFUSED line on its stderr.
    assert "invalid peer certificate: UnknownIssuer" in router.out.read_text()
    assert "LOGIN REFUSED: UsrPwd extension - Recv OpenSyn. Invalid password." in (
        router.err.read_text()
    )
    assert (
        "LOGIN REFUSED: a client with a valid certificate sent no user name and password "
        "(UsrPwd extension - Recv InitSyn. Expected extension.)"
    ) in router.err.read_text()


def test_config_file_listening_beyond_loopback_needs_allow_network(tmp_path):
    text = (SECURE_DOCS / "router.json5").read_text()
    path = tmp_path / "router.json5"
    path.write_text(text)
    with pytest.raises(TransportError, match="--allow-network"):
        ZenohOptions(mode="router", config_file=str(path)).config()
    cfg = ZenohOptions(mode="router", config_file=str(path), allow_network=True).config()
    assert json.loads(cfg.get_json("access_control/default_permission")) == "deny"
    assert json.loads(cfg.get_json("transport/link/tls/enable_mtls")) is True
    # A config without listen endpoints would get zenoh's router default, every interface.
    path.write_text('{ mode: "router" }')
    with pytest.raises(TransportError, match="--allow-network"):
        ZenohOptions(mode="router", config_file=str(path)).config()


def test_refusal_log_skips_permitted_and_cache_evaluations():
    out: list[str] = []
    log = RefusalLog(out.append, repeat_s=60.0)
    acl = "zenoh::net::routing::interceptor::access_control"
    zid, subj = "c5b3", "Interface(lo)+CertCommonName(eve)+Username(eve)+Transport(Tls)+c5b3"
    lines = [
        f"T TRACE ThreadId(7) {acl}: ACL (ingress): caching permissions for `silo/b/agent/x` ...",
        f"T TRACE ThreadId(7) {acl}: {zid} on {subj} is unauthorized to Query (ingress) on "
        "silo/b/agent/x",  # a cache evaluation, not a message
        f"T TRACE ThreadId(7) {acl}: Using cached result: {zid} is authorized to Put (ingress) "
        "on silo/b/agent/x",
        f"T TRACE ThreadId(8) {acl}: {zid} on {subj} is unauthorized to Declare Subscriber "
        "(egress) on silo/b/ni/a/c",  # the router not forwarding a declaration: routine
        f"T TRACE ThreadId(8) {acl}: {zid} on {subj} is unauthorized to Put (ingress) on "
        "silo/b/agent/alert/ack",
        f"T TRACE ThreadId(8) {acl}: Using cached result: {zid} is unauthorized to Put "
        "(ingress) on silo/b/agent/alert/ack",  # a repeat within repeat_s: counted
        # one subject of the client denies, the next allows: permitted, not a refusal
        f"T TRACE ThreadId(9) {acl}: {zid} on {subj} is unauthorized to Reply (ingress) on "
        "silo/b/meta/run",
        f"T TRACE ThreadId(9) {acl}: {zid} on {subj} is authorized to Reply (ingress) on "
        "silo/b/meta/run",
        # denied by every subject, the last line of its thread: reported by flush()
        f"T TRACE ThreadId(9) {acl}: {zid} on {subj} is unauthorized to Query (ingress) on "
        "silo/b/agent/alert/ack",
    ]
    assert all(log.feed(line) for line in lines)
    assert not log.feed("T WARN ThreadId(3) zenoh_link_tls::unicast: invalid peer certificate")
    assert log.refused == 2
    log.flush()
    assert log.refused == 3
    who = "from zenoh id c5b3 (interface lo, cert CN eve, user eve)"
    assert out == [
        # each session's identity once, with its first decision (issue 16)
        "siloquake router: session zenoh id c5b3 is interface lo, cert CN eve, user eve",
        f"siloquake router: ACL REFUSED Put on silo/b/agent/alert/ack {who}",
        f"siloquake router: ACL REFUSED Query on silo/b/agent/alert/ack {who}",
    ]


def test_refusal_log_is_bounded_per_client_with_a_summary_per_interval():
    """Finding 8: a client refused on 1000 distinct keys got 1000 lines per 10 s. Now at most
    LINES_PER_CLIENT lines per client and interval, then one summary line with the counts;
    another client's refusals are listed as usual, and the next interval starts afresh."""
    from drivers.router_cli import LINES_PER_CLIENT

    out: list[str] = []
    log = RefusalLog(out.append, repeat_s=10.0)
    acl = "zenoh::net::routing::interceptor::access_control"

    def refuse(zid: str, key: str, tid: int) -> None:
        log.feed(
            f"T TRACE ThreadId({tid}) {acl}: Using cached result: {zid} is unauthorized to Put "
            f"(ingress) on {key}"
        )

    for i in range(1000):
        refuse("eeee", f"silo/b/ni/accel/JUNK{i:04d}", 7)
    for i in range(3):
        refuse("bbbb", f"silo/b/agent/x{i}", 8)
    listed = [line for line in out if "ACL REFUSED Put on" in line]
    assert len([line for line in listed if "eeee" in line]) == LINES_PER_CLIENT
    assert len([line for line in listed if "bbbb" in line]) == 3
    assert log.refused == 1003
    log.flush(older_than_s=0.5)  # the interval is not over: nothing more yet
    assert not any("more message(s)" in line for line in out)
    log.flush(older_than_s=0.5, now=time.monotonic() + 10.0)
    summary = [line for line in out if "more message(s)" in line]
    assert len(summary) == 1 and "eeee" in summary[0], summary
    assert (
        f"{1000 - LINES_PER_CLIENT} more message(s) on {1000 - LINES_PER_CLIENT} key(s)"
        in (summary[0])
    )
    # the next interval lists again, up to the bound
    n = len(out)
    for i in range(LINES_PER_CLIENT + 2):
        refuse("eeee", f"silo/b/ni/accel/NEW{i}", 7)
    assert len(out) - n == LINES_PER_CLIENT


def test_login_without_credentials_is_said_by_the_router():
    out: list[str] = []
    log = RefusalLog(out.append)
    line = (
        "2026-12-22T03:16:06Z DEBUG acc-0 ThreadId(05) zenoh_transport::unicast::establishment::"
        "accept: UsrPwd extension - Recv InitSyn. Expected extension. at /root/x/usrpwd.rs:380."
    )
    assert log.feed(line)
    assert out == [
        "siloquake router: LOGIN REFUSED: a client with a valid certificate sent no user name "
        "and password (UsrPwd extension - Recv InitSyn. Expected extension.)"
    ]
