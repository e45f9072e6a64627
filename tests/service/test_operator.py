"""Operator commands as real processes against a live agent over loopback Zenoh (issue 16):
``siloquake alerts``, ``ack`` (waits for the agent's confirmation) and ``shelve``; an ack while
no agent runs is reported NOT DELIVERED, never lost without a word (finding 7)."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest

from agent.monitor.config import AgentConfig
from agent.service.operator_cli import parse_duration
from agent.service.runtime import AgentRuntime
from drivers.publisher import BlockPublisher
from drivers.sim_drivers import SimulatedDrivers
from drivers.transport import ZenohOptions, free_port, open_session
from tests.service.test_agent import START_NS


def _cli(endpoint: str, *args) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "agent.cli", *map(str, args), "--mode", "client",
           "--connect", endpoint]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def test_durations_of_shelving():
    assert parse_duration("30min") == 1800.0 and parse_duration("2h") == 7200.0
    assert parse_duration("45") == 45.0 and parse_duration("1.5s") == 1.5
    for bad in ("", "-1s", "0", "8d", "soon", "1 week"):
        with pytest.raises(ValueError):
            parse_duration(bad)


@pytest.mark.timeout(300)
def test_alerts_ack_and_shelve_commands_against_a_live_agent(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    drivers = SimulatedDrivers("model-400-quake", seed=1, start_ns=START_NS)
    with open_session(ZenohOptions(listen=[endpoint])) as pub_s:
        # No agent yet: the acknowledgement is not delivered, and the command says so.
        lost = _cli(endpoint, "ack", 1, "--timeout", 3)
        assert lost.returncode == 1 and "NOT DELIVERED" in lost.stderr, lost
        with open_session(ZenohOptions(mode="client", connect=[endpoint]), wait_s=10) as agent_s:
            runtime = AgentRuntime(
                agent_s, "tlo1", AgentConfig(), hht=False, journal_path=tmp_path / "j.mcap"
            )
            worker = threading.Thread(target=runtime.run, kwargs=dict(idle_timeout_s=120.0))
            worker.start()
            pub = BlockPublisher(pub_s, drivers.run_info())
            probe = pub_s.declare_publisher("silo/tlo1/ni/accel/SN44328")
            deadline = time.monotonic() + 30
            while not probe.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.02)
            probe.undeclare()
            stop = threading.Event()

            def publish():  # about 4x real time until stopped (the shelf expires on data time)
                for batch in drivers.blocks(900.0):
                    for block in batch:
                        pub.put(block)
                    if stop.wait(0.025):
                        return

            feeder = threading.Thread(target=publish)
            feeder.start()
            try:
                deadline = time.monotonic() + 120
                while not runtime.summary.alarms() and time.monotonic() < deadline:
                    time.sleep(0.1)
                alarm = runtime.summary.alarms()[0]
                listed = _cli(endpoint, "alerts", "--json")
                assert listed.returncode == 0, listed
                doc = json.loads(listed.stdout)
                assert alarm.alert_id in [a["alert_id"] for a in doc["active"]]
                assert any(h["kind"] == "raised" and h["alert_id"] == alarm.alert_id
                           for h in doc["history"])  # fmt: skip
                ack = _cli(endpoint, "ack", alarm.alert_id, "--note", "wagon 3 checked",
                           "--who", "ana")  # fmt: skip
                assert ack.returncode == 0 and "acknowledged: #" in ack.stdout, ack
                again = _cli(endpoint, "ack", alarm.alert_id, "--timeout", 3)
                assert again.returncode == 0 and "already acknowledged" in again.stdout, again
                nobody = _cli(endpoint, "ack", 999, "--timeout", 3)
                assert nobody.returncode == 1 and "NOT CONFIRMED" in nobody.stderr, nobody
                shelve = _cli(endpoint, "shelve", alarm.alert_id, "--for", "2s", "--who", "ana")
                assert shelve.returncode == 0 and "shelved: #" in shelve.stdout, shelve
                deadline = time.monotonic() + 60
                while time.monotonic() < deadline and not any(
                    e.kind == "unshelved" for e in runtime.summary.journal
                ):
                    time.sleep(0.1)
            finally:
                stop.set()
                feeder.join(60)
                runtime.stop()
                worker.join(60)
                pub.close()
    kinds = [(e.kind, e.alert_id, e.message) for e in runtime.summary.journal]
    acked = [k for k in kinds if k[0] == "acknowledged" and k[1] == alarm.alert_id]
    assert acked and acked[0][2] == "ana: wagon 3 checked", kinds
    shelved = [e for e in runtime.summary.journal if e.kind == "shelved"]
    unshelved = [e for e in runtime.summary.journal if e.kind == "unshelved"]
    assert shelved and shelved[0].alert_id == alarm.alert_id and "ana" in shelved[0].message
    assert unshelved and 1.9 <= unshelved[0].t_s - shelved[0].t_s <= 2.5  # run clock
