"""Record and replay over real Zenoh sessions on loopback, with the simulated drivers.

* round trip: sim -> record -> replay -> subscriber gives exactly the bytes a live subscriber got;
* a recorder killed with SIGKILL leaves a file whose every complete chunk replays;
* SIGTERM closes cleanly, ``--split-every`` loses nothing at part boundaries, drops are reported;
* replay at 1x keeps the recorded intervals; ``--start/--end/--keys`` select what is played;
* the sample recordings are reproducible bit for bit.
"""

from __future__ import annotations

import hashlib
import importlib.util
import io
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from agent.cli import main
from drivers import wire
from drivers.publisher import BlockPublisher, fetch_metadata
from drivers.sim_drivers import SimulatedDrivers
from drivers.transport import PayloadSubscription, ZenohOptions, free_port, open_session
from replay import metadata as md
from replay.mcap_reader import Recording, read_all
from replay.player import Player
from replay.recorder import RecordingSink, ZenohRecorder, record_from_sim

START_NS = 1_750_000_000_000_000_000
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def sim_blocks(duration_s: float, scenario: str = "model-400", seed: int = 3):
    drivers = SimulatedDrivers(scenario, seed=seed, start_ns=START_NS)
    batches = list(drivers.blocks(duration_s))
    return drivers, batches


def by_key(items) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for key, payload in items:
        out.setdefault(key, []).append(payload)
    return out


def wait_matching(session, key: str, timeout_s: float = 20.0) -> None:
    probe = session.declare_publisher(key)
    try:
        deadline = time.monotonic() + timeout_s
        while not probe.matching_status.matching:
            assert time.monotonic() < deadline, f"no subscriber on {key}"
            time.sleep(0.02)
    finally:
        probe.undeclare()


class Collector:
    """A subscriber in its own thread, keeping (key, payload, monotonic arrival time)."""

    def __init__(self, session, selector: str = "silo/**") -> None:
        self.sub = PayloadSubscription(session, selector)
        self.items: list[tuple[str, bytes, float]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            rec = self.sub.poll(0.01)
            if rec is not None:
                self.items.append((rec.key, rec.payload, time.monotonic()))

    def wait_for(self, n: int, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.items) < n and time.monotonic() < deadline:
            time.sleep(0.02)

    def stop(self) -> list[tuple[str, bytes, float]]:
        self._stop.set()
        self._t.join(2)
        self.sub.close()
        return self.items


def replay_to_fresh_network(
    path: str, first_key: str, n_expected: int, metadata_bin=None, **player_kw
):
    """Play the recording at ``path`` (at full speed unless ``player_kw`` say otherwise) to a
    new loopback network and collect what arrives; returns (player stats, collected items,
    ``fetch_metadata`` of ``metadata_bin`` asked while the player still serves it, or None)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (
        open_session(ZenohOptions(listen=[ep])) as play_s,
        open_session(ZenohOptions(connect=[ep])) as sub_s,
        Recording(path) as rec,
    ):
        got = Collector(sub_s)
        meta = None
        with Player(play_s, [rec], **{"speed": None, **player_kw}) as player:
            player.prepare()
            wait_matching(play_s, first_key)
            stats = player.run()
            got.wait_for(n_expected)
            if metadata_bin is not None:
                meta = fetch_metadata(sub_s, metadata_bin, timeout_s=2.0)
        return stats, got.stop(), meta


def test_round_trip_sim_record_replay_equals_live_subscriber(tmp_path):
    drivers, batches = sim_blocks(4.0)
    blocks = [b for batch in batches for b in batch]
    expected = by_key((b.key, wire.encode_block(b)) for b in blocks)
    out = str(tmp_path / "run.mcap")
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (
        open_session(ZenohOptions(listen=[ep])) as pub_s,
        open_session(ZenohOptions(connect=[ep])) as rec_s,
        open_session(ZenohOptions(connect=[ep])) as live_s,
    ):
        pub = BlockPublisher(pub_s, drivers.run_info())
        # Both subscribers must be declared at the publisher before the first block: make sure
        # of each one separately (matching status only says "at least one").
        live = Collector(live_s, "silo/tlo1/*/*/*")
        wait_matching(pub_s, blocks[0].key)
        recorder = ZenohRecorder(rec_s, RecordingSink(out), metadata_timeout_s=1.0)
        ready = threading.Event()
        th = threading.Thread(target=recorder.run, kwargs={"on_ready": ready.set})
        th.start()
        assert ready.wait(10)
        wait_matching(pub_s, "silo/tlo1/probe/matched/only/by/the/recorder")
        t_before = time.time_ns()
        for batch in batches:  # as fast as the subscribers take them (blocking congestion)
            for b in batch:
                pub.put(b)
        live.wait_for(len(blocks))
        deadline = time.monotonic() + 30
        while recorder.sink.stats.messages < len(blocks) and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3)  # let the metadata query (started with the run) complete
        t_after = time.time_ns()
        recorder.stop("test done")
        th.join(30)
        pub.close()
        live_items = live.stop()
    assert by_key((k, p) for k, p, _t in live_items) == expected

    # The file: log time = receive time, publish time = first-sample time, metadata, continuity.
    with Recording(out) as rec:
        msgs = list(rec.messages())
        assert rec.recovery.status == "complete"
        assert by_key((m.key, m.payload) for m in msgs) == expected
        t0 = {wire.encode_block(b): b.t0_ns for b in blocks}
        assert all(m.publish_time_ns == t0[m.payload] for m in msgs)
        assert all(t_before <= m.log_time_ns <= t_after for m in msgs)
        assert rec.runs()[0].scenario == "model-400" and rec.runs()[0].seed == 3
        assert rec.channel_infos() == {c.key: c for c in drivers.channel_infos()}
        cont = rec.metadata_named(md.CONTINUITY)[0]
        assert cont["clean"] == "true" and "no dropped or out-of-order" in cont["summary"]

    # Replay at full speed to a fresh network: same bytes, and the replay marker in the metadata.
    stats, replayed, meta = replay_to_fresh_network(out, blocks[0].key, len(blocks), "tlo1")
    runs, channels, problems = meta
    assert stats.messages == len(blocks)
    assert by_key((k, p) for k, p, _t in replayed) == expected
    assert problems == [] and len(runs) == 1
    assert runs[0].is_replay and runs[0].replay_source == "run.mcap"
    assert runs[0].scenario == "model-400" and runs[0].seed == 3
    assert {c.key: c for c in channels} == {c.key: c for c in drivers.channel_infos()}


def test_replay_at_1x_keeps_recorded_intervals_and_honours_window_and_keys(tmp_path):
    out = str(tmp_path / "offline.mcap")
    record_from_sim(out, "model-400", seed=5, duration_s=3.0, start_ns=START_NS)
    keys = ["silo/*/hbm/**"]
    with Recording(out) as rec:
        recorded = list(rec.messages(keys=keys))
    window = [m for m in recorded if START_NS + 0.5e9 <= m.log_time_ns < START_NS + 2.5e9]
    stats, items, _ = replay_to_fresh_network(
        out, "silo/tlo1/hbm/force/LC1", len(window), speed=1.0, start_s=0.5, end_s=2.5, keys=keys
    )
    assert stats.messages == len(window) == len(items)
    assert all("/hbm/" in k for k, _p, _t in items)
    assert [p for _k, p, _t in items] == [m.payload for m in window]
    # arrival schedule vs recorded log times (offline recording: log time = block t0)
    log_s = np.array([(m.log_time_ns - window[0].log_time_ns) / 1e9 for m in window])
    arr_s = np.array([t for _k, _p, t in items]) - items[0][2]
    late_ms = (arr_s - log_s) * 1e3
    assert abs(arr_s[-1] - log_s[-1]) < 0.1 * log_s[-1]  # long-run pace
    assert np.median(np.abs(late_ms - np.median(late_ms))) < 5.0  # intervals within a few ms


def _recorder_cmd(ep: str, out: str, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "agent.cli",
        "record",
        out,
        "--connect",
        ep,
        "--status-every",
        "0",
        *extra,
    ]


def _start_recorder(ep: str, out: str, *extra: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        _recorder_cmd(ep, out, *extra),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=REPO,
    )
    line = proc.stdout.readline()
    assert line.startswith("recording"), line
    return proc


def _publish_paced(pub: BlockPublisher, batches, speed: float, until=None) -> list[float]:
    """Put batches on the acquisition schedule / speed; returns wall time of each batch."""
    t_wall = time.monotonic()
    t_first = None
    times = []
    for batch in batches:
        t = (max(b.end_ns for b in batch) - START_NS) / 1e9
        t_first = t if t_first is None else t_first
        delay = t_wall + (t - t_first) / speed - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if until is not None and until():
            break
        for b in batch:
            pub.put(b)
        times.append(time.time_ns())
    return times


def test_sigkill_leaves_a_file_that_replays_every_block_before_the_last_chunk(tmp_path):
    drivers, batches = sim_blocks(4.0, seed=7)
    final = str(tmp_path / "killed.mcap")
    out = final + ".partial"  # a killed recorder never got to rename it
    ep = f"tcp/127.0.0.1:{free_port()}"
    flush_s = 0.25
    with open_session(ZenohOptions(listen=[ep])) as pub_s:
        pub = BlockPublisher(pub_s, drivers.run_info())
        proc = _start_recorder(ep, final, "--flush-every", str(flush_s))
        wait_matching(pub_s, batches[0][0].key)
        killed_at = []

        def kill_after_2_5_s():
            if not killed_at and time.monotonic() - t_start > 2.5:
                proc.send_signal(signal.SIGKILL)
                proc.wait(10)
                killed_at.append(time.time_ns())
            return False

        t_start = time.monotonic()
        put_times = _publish_paced(pub, batches, speed=1.0, until=kill_after_2_5_s)
        pub.close()
    assert killed_at and proc.returncode == -signal.SIGKILL
    assert not os.path.exists(final)
    sent = [b for batch in batches for b in batch]
    sent_at = [t for batch, t in zip(batches, put_times, strict=False) for _b in batch]

    msgs, rec = read_all(out)
    assert rec.status == "truncated" and not rec.has_footer
    # Exactly what the official reader salvages from the same bytes (independent reference) ...
    official = []
    with open(out, "rb") as f:
        try:
            for _s, _c, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                official.append(m.data)
        except Exception:  # noqa: BLE001 - it stops with an error at the cut; that is expected
            pass
    assert [m.payload for m in msgs] == official
    # ... every channel is a gap-free prefix of what was sent ...
    payload_of = {wire.encode_block(b): b for b in sent}
    got = by_key((m.key, m.payload) for m in msgs)
    for key, payloads in got.items():
        seqs = [payload_of[p].seq for p in payloads]
        assert seqs == list(range(len(seqs))), key
    # ... and nothing older than one flush interval (+ margin for delivery) before the kill is lost.
    recovered = {m.payload for m in msgs}
    deadline = killed_at[0] - (flush_s + 0.5) * 1e9
    old = [wire.encode_block(b) for b, t in zip(sent, sent_at, strict=False) if t < deadline]
    assert len(old) > 200 and all(p in recovered for p in old)
    assert len(msgs) < len(sent)

    # `info` says what happened; replay publishes every recovered block; repair makes it valid.
    assert main(["info", out]) == 0
    _stats, replayed, _ = replay_to_fresh_network(out, msgs[0].key, len(msgs))
    assert by_key((k, p) for k, p, _t in replayed) == got
    assert main(["repair", out]) == 0  # into the name it would have had
    with open(final, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(msgs)


def test_sigterm_split_every_and_drop_report(tmp_path):
    drivers, batches = sim_blocks(2.6, seed=9)
    # Lose two blocks of one channel on purpose: the recorder must say how many and where.
    victim = "silo/tlo1/ni/accel/SN44330"
    dropped = [b for batch in batches for b in batch if b.key == victim and b.seq in (11, 12)]
    batches = [[b for b in batch if b not in dropped] for batch in batches]
    out = str(tmp_path / "series.mcap")
    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohOptions(listen=[ep])) as pub_s:
        pub = BlockPublisher(pub_s, drivers.run_info())
        proc = _start_recorder(ep, out, "--split-every", "1.0")
        wait_matching(pub_s, batches[0][0].key)
        _publish_paced(pub, batches, speed=1.0)
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=30)
        pub.close()
    assert proc.returncode == 0, stdout
    assert "2 block(s) dropped" in stdout and f"{victim}: 2 lost between seq 10 and 13" in stdout
    parts = sorted(p for p in os.listdir(tmp_path) if p.startswith("series_"))
    assert len(parts) >= 2 and parts[0] == "series_000.mcap"
    sent = by_key((b.key, wire.encode_block(b)) for batch in batches for b in batch)
    got: list[tuple[str, bytes]] = []
    for i, name in enumerate(parts):
        with Recording(str(tmp_path / name)) as rec:
            msgs = list(rec.messages())
            assert rec.recovery.status == "complete"
            assert make_reader(io.BytesIO(open(tmp_path / name, "rb").read())).get_summary()
            end = rec.metadata_named(md.RECORDING_END)[0]
            assert end["reason"] == ("signal SIGTERM" if i == len(parts) - 1 else "split")
            assert rec.metadata_named(md.RECORDING)[0]["part_index"] == str(i)
            assert len(rec.channel_infos()) == len(drivers.channel_infos())  # in every part
            series = rec.metadata_named(md.CONTINUITY_SERIES)[0]
        got += [(m.key, m.payload) for m in msgs]
    assert by_key(got) == sent  # nothing lost or repeated at the part boundaries
    assert series["dropped_blocks"] == "2" and series["clean"] == "false"


def _load_make_samples():
    spec = importlib.util.spec_from_file_location(
        "make_samples", os.path.join(REPO, "recordings", "make_samples.py")
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_sample_recordings_are_small_documented_and_reproducible_bit_for_bit(tmp_path):
    ms = _load_make_samples()
    sums = ms.read_sums()
    assert set(sums) == set(ms.SAMPLES)
    total = 0
    readme = open(os.path.join(REPO, "recordings", "README.md")).read()
    for name, args in ms.SAMPLES.items():
        path = os.path.join(REPO, "recordings", name)
        total += os.path.getsize(path)
        assert " ".join(ms.command(name)) in readme, name  # generating command documented
        with Recording(path) as rec:
            assert rec.recovery.status == "complete"
            run = rec.runs()[0]
            assert run.scenario == args[args.index("--from-sim") + 1]
            assert run.seed == int(args[args.index("--seed") + 1])
    assert total < 25e6
    name = "quiet_seed4.mcap"  # the quickest to regenerate
    regenerated = ms.make(name, str(tmp_path))
    digest = hashlib.sha256(open(regenerated, "rb").read()).hexdigest()
    assert digest == sums[name]
    assert (
        digest
        == hashlib.sha256(open(os.path.join(REPO, "recordings", name), "rb").read()).hexdigest()
    )


def test_offline_record_cli_equals_function_and_rejects_bad_options(tmp_path, capsys):
    a, b = str(tmp_path / "a.mcap"), str(tmp_path / "b.mcap")
    assert main(["record", a, "--from-sim", "quiet", "--seed", "1", "--duration", "1"]) == 0
    record_from_sim(b, "quiet", seed=1, duration_s=1.0)
    assert open(a, "rb").read() == open(b, "rb").read()
    assert main(["record", a, "--from-sim", "nope", "--duration", "1"]) == 2
    assert "unknown scenario" in capsys.readouterr().err
    assert main(["record", a, "--duration", "-1"]) == 2
    assert main(["record", a, "--keys", "silo//x"]) == 2
    assert main(["replay", a, "--speed", "0"]) == 2
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2
    with pytest.raises(ValueError, match="--end"):
        Player(None, [Recording(a)], start_s=2.0, end_s=1.0)


def test_recorder_fetches_metadata_of_a_driver_that_starts_later(tmp_path):
    drivers, batches = sim_blocks(0.5)
    late_run = wire.RunInfo(
        "tlo2",
        scenario="late-driver",
        channels=[
            wire.ChannelInfo(
                "tlo2", "hbm", "MX840A-9", "LC9", "force", 2400.0, sensor_serial="LATE-9"
            )
        ],
    )
    late_block = wire.Block(
        "tlo2", "hbm", "MX840A-9", "LC9", "force", 2400.0, START_NS, 0, np.zeros(240, np.float32)
    )
    out = str(tmp_path / "late.mcap")
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (
        open_session(ZenohOptions(listen=[ep])) as pub_s,
        open_session(ZenohOptions(connect=[ep])) as rec_s,
    ):
        pub = BlockPublisher(pub_s, drivers.run_info())
        recorder = ZenohRecorder(rec_s, RecordingSink(out), metadata_timeout_s=0.5, retry_s=0.3)
        ready = threading.Event()
        th = threading.Thread(target=recorder.run, kwargs={"on_ready": ready.set})
        th.start()
        assert ready.wait(10)
        wait_matching(pub_s, batches[0][0].key)
        for batch in batches:
            for b in batch:
                pub.put(b)
        time.sleep(1.0)  # the first metadata query is answered by the first driver only
        late = BlockPublisher(pub_s, late_run)  # a driver (and its queryable) starting later
        late.put(late_block)
        deadline = time.monotonic() + 10
        while not recorder.sink.has_channel_info(late_block.key):
            assert time.monotonic() < deadline, "late channel metadata never fetched"
            time.sleep(0.05)
        recorder.stop("test done")
        th.join(30)
        late.close()
        pub.close()
    with Recording(out) as rec:
        infos = rec.channel_infos()
        assert infos[late_block.key].sensor_serial == "LATE-9"
        assert {r.bin_id for r in rec.runs()} == {"tlo1", "tlo2"}
        assert all(k in infos for k in {m.key for m in rec.messages()})


def test_a_re_rated_channel_gets_its_new_metadata_recorded(tmp_path):
    """A live device re-rated one signal: its driver serves the new ChannelInfo (announce) and
    the channel restarts at the new rate; the recording's metadata follows (latest wins)."""
    info = wire.ChannelInfo("tlo3", "hbm", "MX840A-3", "LC3", "force", 2400.0,
                            sensor_serial="RR-3")  # fmt: skip
    run = wire.RunInfo("tlo3", scenario="re-rated", channels=[info])
    rerated = wire.RunInfo("tlo3", scenario="re-rated",
                           channels=[replace(info, sample_rate_hz=1200.0)])  # fmt: skip

    def block(rate: float, seq: int, t0_ns: int) -> wire.Block:
        return wire.Block("tlo3", "hbm", "MX840A-3", "LC3", "force", rate, t0_ns, seq,
                          np.zeros(int(rate / 10), np.float32))  # fmt: skip

    out = str(tmp_path / "rerated.mcap")
    ep = f"tcp/127.0.0.1:{free_port()}"
    with (
        open_session(ZenohOptions(listen=[ep])) as pub_s,
        open_session(ZenohOptions(connect=[ep])) as rec_s,
    ):
        pub = BlockPublisher(pub_s, run)
        recorder = ZenohRecorder(rec_s, RecordingSink(out), metadata_timeout_s=0.5, retry_s=0.3)
        ready = threading.Event()
        th = threading.Thread(target=recorder.run, kwargs={"on_ready": ready.set})
        th.start()
        assert ready.wait(10)
        wait_matching(pub_s, info.key)
        for i in range(5):
            pub.put(block(2400.0, i, START_NS + i * 100_000_000))
        deadline = time.monotonic() + 10
        while not recorder.sink.has_channel_info(info.key):
            assert time.monotonic() < deadline, "metadata never fetched"
            time.sleep(0.05)
        pub.announce(rerated)
        for i in range(5):
            pub.put(block(1200.0, i, START_NS + (6 + i) * 100_000_000))
        deadline = time.monotonic() + 10
        while recorder.sink.infos[info.key].sample_rate_hz != 1200.0:
            assert time.monotonic() < deadline, "the re-rated channel's metadata never fetched"
            time.sleep(0.05)
        assert recorder.sink.has_channel_info(info.key)
        recorder.stop("test done")
        th.join(30)
        pub.close()
    with Recording(out) as rec:
        assert rec.channel_infos()[info.key].sample_rate_hz == 1200.0
        rates = {md.channel_from_metadata(d).sample_rate_hz for d in rec.metadata_named(md.CHANNEL)}
        assert rates == {2400.0, 1200.0}  # both kept, in order
