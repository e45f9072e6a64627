"""The Rerun view in its own process (agent.view.process): a real agent on a real replay over
Zenoh, the view process killed mid-run; monitoring and alerts go on unchanged, the kill is
reported, the view comes back and both .rrd files read with Rerun's own API."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import rerun as rr

from agent.monitor.config import AgentConfig
from agent.monitor.pipeline import BinPipeline
from agent.service.runtime import replay_into_agent
from agent.view.process import AGENT_QUEUE_STEPS, SEND_EVERY_S, SendLedger, ViewProcess
from drivers import wire
from replay.mcap_reader import Recording
from replay.recorder import record_from_sim

DURATION_S = 18.0  # the quake alarm of model-400-quake (lock-in at 14 s) within its ring-up
KILL_AT_S = 3.0  # run clock: before the quake


def _accel_times(path: str, channel: str) -> np.ndarray:
    ts = [
        c.to_record_batch().column("time").cast("int64").to_numpy() / 1e9
        for c in rr.chunk.RrdReader(path).stream()
        if c.entity_path == f"/accel/{channel}" and not c.is_static
    ]
    return np.concatenate(ts) if ts else np.zeros(0)


@pytest.mark.timeout(240)
@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the killed file: expected
def test_killed_view_process_is_reported_and_restarted_while_monitoring_goes_on(tmp_path):
    rec_path = tmp_path / "run.mcap"
    record_from_sim(str(rec_path), "model-400-quake", 1, DURATION_S)
    # What the agent must raise whatever happens to the view: the pipeline on the recording.
    blocks = [wire.decode_block(m.payload) for m in Recording(str(rec_path)).messages()]
    infos = None
    views: list[ViewProcess] = []
    killed: dict[str, float] = {}

    def make_viewer(channels, start_ns):
        nonlocal infos
        infos = channels
        view = ViewProcess(channels, "tlo1", start_ns=start_ns, rrd=tmp_path / "view.rrd")
        assert view.wait_ready(60.0)
        views.append(view)
        return view

    def on_step(step) -> None:
        t = max((b.end_ns for b in step.accel), default=0)
        if not killed and views and t and (t - start_ns[0]) / 1e9 > KILL_AT_S:
            killed["pid"] = views[0].pid
            killed["t_s"] = (t - start_ns[0]) / 1e9
            views[0].kill_child_for_test()

    start_ns = [blocks[0].t0_ns]
    runtime = replay_into_agent(rec_path, make_viewer=make_viewer, on_step=on_step)
    start_ns[0] = runtime.summary.start_ns
    view = views[0]
    s = runtime.summary

    # the pipeline on every block: a clean run has nothing refused, each channel's last,
    # partial read included (held, then admitted: agent/monitor/admission.py)
    pipe = BinPipeline(AgentConfig(), infos, start_ns=s.start_ns)
    expected = [e for b in blocks for e in pipe.ingest(b).alerts]
    assert s.refused.total == 0, s.refused.summary()
    assert s.blocks == len(blocks)
    key = [(e.kind, e.rule, e.alert_id, round(e.t_s, 6)) for e in s.journal]
    assert key == [(e.kind, e.rule, e.alert_id, round(e.t_s, 6)) for e in expected]
    assert any(e.kind == "raised" and e.rule == "quake_level" for e in s.journal)

    # reported (summary and console) and restarted
    assert killed and view.restarts >= 1 and view.pid != killed["pid"]
    assert any(f"{killed['pid']} exited with signal 9" in e for e in s.viewer_errors)
    files = view.rrd_files
    assert files[0] == str(tmp_path / "view.rrd")
    assert files[1] == str(tmp_path / "view.restart1.rrd")  # never over the killed one
    accel = next(c.channel_id for c in infos if c.quantity == "accel")
    before = _accel_times(files[0], accel)  # the killed file: what Rerun had flushed
    after = _accel_times(files[1], accel)
    reader = rr.chunk.RrdReader(files[1])
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1
    assert (
        reader.recordings()[0].recording_id
        == rr.chunk.RrdReader(files[0]).recordings()[0].recording_id
    )  # one recording: the two files open together
    assert after.size and after.max() > DURATION_S - 1.0  # the view came back to the end
    assert after.min() > killed["t_s"] - 11.0  # it drew what was queued since, not before
    assert before.size == 0 or before.max() <= killed["t_s"] + 0.5
    stats = view.stats()
    assert stats["logged_steps"] + stats["dropped"] <= stats["submitted"]
    assert 0 < stats["process_rss_mb"] and os.path.getsize(files[1]) > 0


def test_a_stopped_view_process_never_blocks_the_agent_and_close_ends_it(tmp_path):
    import signal
    import threading

    from drivers.sim_drivers import SimulatedDrivers

    drivers = SimulatedDrivers("model-400-quake", seed=1)
    infos = drivers.channel_infos()
    pipe = BinPipeline(AgentConfig(), infos, start_ns=0, hht=False)
    steps = [pipe.ingest(b) for batch in drivers.blocks(4.0) for b in batch]
    view = ViewProcess(infos, "tlo1", start_ns=0, rrd=tmp_path / "stopped.rrd")
    assert view.wait_ready(60.0)
    pid = view.pid
    os.kill(pid, signal.SIGSTOP)  # hung: alive, reads nothing
    done = threading.Event()

    waves = []

    def agent():
        # Waves with pauses longer than the sender's period, until the sender stays blocked on
        # the full socket: one burst could all be taken in the sender's first batch, leaving
        # the queue empty although nothing reaches the child.
        for _ in range(40):
            for s in steps:
                view.submit(s)
            waves.append(1)
            time.sleep(4 * SEND_EVERY_S)
            if len(view.queue.steps) == AGENT_QUEUE_STEPS:
                break
        done.set()

    threading.Thread(target=agent, daemon=True).start()
    assert done.wait(60.0), "submit blocked on a stopped view process"  # liveness, not timing
    drawable = sum(1 for s in steps if s.accel or s.series or s.levels or s.alerts or s.quality)
    stats = view.stats()
    assert drawable > AGENT_QUEUE_STEPS  # one wave can fill the queue
    assert stats["submitted"] == len(waves) * drawable
    assert stats["queued"] == AGENT_QUEUE_STEPS and stats["dropped_in_agent"] > 0  # bounded
    assert view.close(timeout_s=3.0) is False  # could not be drawn: reported, not hidden
    assert any("did not end after closing: killed" in e for e in view.errors)
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # nothing left running


@pytest.mark.parametrize("order", ["write_fails_first", "exit_seen_first"])
def test_a_batch_lost_as_the_view_child_dies_is_counted_dropped_once(order):
    """The sender's failed write and the watcher of the child's exit race for the batch in
    flight: whichever sees it first counts it, the other not again (they once both did, and
    logged + dropped exceeded what was submitted), and the next child starts from nothing."""
    ledger = SendLedger()
    ledger.hand(30)  # logged by the child
    child = ledger.hand(10)  # in flight as the child dies
    if order == "write_fails_first":
        dropped = ledger.failed(child, 10) + ledger.ended(logged=30, dropped=0, died=True)
    else:
        dropped = ledger.ended(logged=30, dropped=0, died=True) + ledger.failed(child, 10)
    assert dropped == 10 and ledger.sent == 0
    ledger.hand(5)
    assert ledger.ended(logged=5, dropped=0, died=False) == 0 and ledger.sent == 0
