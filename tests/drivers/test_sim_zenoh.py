"""The simulated drivers over real Zenoh sessions on loopback, driven through the CLI."""

from __future__ import annotations

import re
import subprocess
import sys
import time

import numpy as np
import pytest

from agent.cli import main
from drivers import wire
from drivers.publisher import fetch_metadata
from drivers.sim_drivers import SimulatedDrivers
from drivers.transport import ZenohOptions, free_port, open_session
from drivers.watch import Watcher

DURATION_S = 60.0
START_NS = 1_750_000_000_000_000_000


def _sim_cmd(port: int, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "agent.cli",
        "sim",
        "--listen",
        f"tcp/127.0.0.1:{port}",
        "--start-ns",
        str(START_NS),
        *extra,
    ]


def test_subscriber_in_another_process_receives_every_block_of_a_60_s_discharge():
    port = free_port()
    with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as session:
        watcher = Watcher(session, "silo/tlo1/**")
        proc = subprocess.Popen(
            _sim_cmd(
                port,
                "--scenario",
                "model-400",
                "--duration",
                str(DURATION_S),
                "--speed",
                "max",
                "--seed",
                "11",
                "--wait-subscriber",
                "20",
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        # A late joiner can ask for the metadata while the run goes on.
        runs, channels = [], []
        for _ in range(100):
            runs, channels, _problems = fetch_metadata(session, "tlo1", timeout_s=0.5)
            if runs:
                break
            time.sleep(0.1)
        out, _ = proc.communicate(timeout=240)
        assert proc.returncode == 0, out
        watcher.stop(drain_s=1.0)

    assert runs and runs[0].scenario == "model-400" and runs[0].seed == 11
    expected = SimulatedDrivers("model-400", seed=11, start_ns=START_NS)
    infos = {c.key: c for c in expected.channel_infos()}
    assert {c.key for c in channels} == set(infos)
    assert len(infos) >= 20  # 16 accelerometers + 4 load cells (+ tray)
    assert watcher.bad_payloads == {}
    assert set(watcher.continuity.channels) == set(infos)
    for key, ch in watcher.continuity.channels.items():
        rate = infos[key].sample_rate_hz
        block_n = max(1, round(rate * 0.1))
        n_samples = round(DURATION_S * rate)  # whole seconds: the last block may be shorter
        n_blocks = -(-n_samples // block_n)
        assert ch.clean, (key, ch)
        assert ch.blocks == n_blocks and ch.last_seq == n_blocks - 1, key
        assert ch.samples == n_samples, key
        assert ch.sample_rate_hz == rate
        # Timestamps follow the sample rate from the first sample on.
        assert ch.first_t0_ns == START_NS
        assert ch.end_ns == wire.sample_time_ns(START_NS, n_samples, rate)


def test_published_bytes_equal_the_offline_drivers():
    # What goes over Zenoh is exactly what SimulatedDrivers produces: same seed, same bytes.
    port = free_port()
    got: dict[str, list[bytes]] = {}
    with open_session(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"])) as session:
        from drivers.transport import PayloadSubscription

        sub = PayloadSubscription(session, "silo/tlo1/**")
        proc = subprocess.Popen(
            _sim_cmd(
                port,
                "--scenario",
                "model-400-quake",
                "--duration",
                "3",
                "--speed",
                "max",
                "--seed",
                "5",
                "--truth",
                "--wait-subscriber",
                "20",
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        deadline = time.monotonic() + 120
        while proc.poll() is None and time.monotonic() < deadline:
            for rec in sub.drain():
                got.setdefault(rec.key, []).append(rec.payload)
            time.sleep(0.01)
        time.sleep(0.5)
        for rec in sub.drain():
            got.setdefault(rec.key, []).append(rec.payload)
        sub.close()
        assert proc.returncode == 0, proc.stdout.read()
    drivers = SimulatedDrivers("model-400-quake", seed=5, start_ns=START_NS, truth=True)
    want: dict[str, list[bytes]] = {}
    for batch in drivers.blocks(3.0):
        for block in batch:
            want.setdefault(block.key, []).append(wire.encode_block(block))
    assert any("/truth/" in k for k in want)
    assert got == want


def test_cli_help_lists_options_with_units_and_defaults(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "sim" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main(["sim", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for needle in (
        "--scenario",
        "--duration",
        "S/s",
        "default",
        "--speed",
        "--truth",
        "--listen",
        "--allow-network",
        "127.0.0.1",
    ):
        assert needle in text, needle


def test_cli_lists_scenarios_and_refuses_bad_options(capsys):
    assert main(["sim", "--list"]) == 0
    listing = capsys.readouterr().out
    for name in ("model-200", "model-400", "fullscale-loadout", "quiet"):
        assert name in listing
    assert (
        "(default)"
        in listing.splitlines()[
            [i for i, line in enumerate(listing.splitlines()) if line.startswith("model-400 ")][0]
        ]
    )
    assert main(["sim", "--scenario", "nope"]) == 2
    assert "nope" in capsys.readouterr().err
    assert main(["sim", "--speed", "0"]) == 2
    assert main(["sim", "--listen", "tcp/0.0.0.0:7447"]) == 2
    assert "--allow-network" in capsys.readouterr().err


def test_watch_prints_a_summary_of_every_channel():
    port = free_port()
    out = subprocess.run(
        _sim_cmd(port, "--duration", "2", "--speed", "max", "--watch", "--wait-subscriber", "10"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "silo/tlo1/ni/accel/SN44328" in out.stdout
    assert "contiguous" in out.stdout
    rows = [line for line in out.stdout.splitlines() if line.startswith("silo/tlo1/")]
    assert len(rows) >= 20
    blocks = np.array([int(r.split()[2]) for r in rows])
    assert (blocks >= 19).all()  # 2 s of 0.1 s reads: 19 full 205-sample blocks at 2048 S/s


class _InterruptedDrivers(SimulatedDrivers):
    """A run cut by Ctrl-C after ``stop_s`` of simulated time, as a user's SIGINT would."""

    stop_s = 2.0

    def blocks(self, duration_s):
        for batch in super().blocks(duration_s):
            if batch[0].t0_ns - self.start_ns >= self.stop_s * 1e9:
                raise KeyboardInterrupt
            yield batch


def test_an_interrupted_run_reports_the_span_it_sent_and_its_real_rate(capsys):
    from drivers.sim_publish import publish_on

    drivers = _InterruptedDrivers("model-400", seed=1, start_ns=START_NS)
    with open_session(ZenohOptions(listen=[f"tcp/127.0.0.1:{free_port()}"])) as session:
        publish_on(session, drivers, 40.0, 2.0)  # a 40 s run paced at 2x, cut at 2 s
    out = capsys.readouterr().out
    # 2 s of the run sent at no more than 2x (less on a busy machine), not the 40 s run's 40 s
    # over the wall time.
    found = re.search(r"\(([\d.]+) s of the run\) in ([\d.]+) s \(([\d.]+)x", out)
    span_s, wall_s, factor = (float(g) for g in found.groups())
    assert abs(span_s - 2.0) <= 0.2, out
    assert factor <= 2.2, out
    assert abs(factor - span_s / wall_s) <= 0.1 + 0.05 * factor, out
