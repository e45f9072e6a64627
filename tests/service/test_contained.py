"""A processing error stays with the channel(s) it came from, also inside a read's batch."""

from __future__ import annotations

import pytest

from agent.monitor import pipeline
from agent.monitor.config import AgentConfig
from agent.monitor.hht import stream as hht_stream
from agent.service.offline import run_recordings
from replay.mcap_reader import Recording
from replay.recorder import record_from_sim

FAIL_AT_S = 2.0  # data time of the failing block
DURATION_S = 11.5  # the HHT windows (10 s, hop 1 s) complete at 10 and 11 s


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("contained") / "run.mcap"
    record_from_sim(str(path), "model-400-quake", 1, DURATION_S)
    return str(path)


def _run(recording: str) -> tuple[list, dict]:
    """Every step of the offline agent on ``recording`` and its summary counts."""
    cfg = AgentConfig()
    steps = []
    with Recording(recording) as rec:
        result = run_recordings([rec], cfg.bin.id, cfg, on_step=lambda run, s: steps.append(s))
    summary = result.runs[0].summary
    return steps, {"errors": summary.channel_errors, "blocks": summary.blocks}


def _faults(steps: list) -> dict[str, float]:
    """Time of each key's first ``fault`` change."""
    out: dict[str, float] = {}
    for s in steps:
        for q in s.quality:
            if q.state == "fault":
                out.setdefault(q.key, q.t_s)
    return out


def test_an_hht_error_sets_aside_its_channel_only(recording, monkeypatch):
    update = hht_stream.HHTStream.update
    first: dict[int, int] = {}  # stream -> its first block's t0 (ns)

    def flaky(self, t0_ns, rate, samples, seq=None):
        first.setdefault(id(self), t0_ns)
        if id(self) == next(iter(first)) and t0_ns - first[id(self)] > FAIL_AT_S * 1e9:
            raise RuntimeError("injected")
        return update(self, t0_ns, rate, samples, seq)

    monkeypatch.setattr(hht_stream.HHTStream, "update", flaky)
    steps, counts = _run(recording)
    faults = _faults(steps)
    assert counts["errors"] >= 1 and len(faults) == 1, faults
    ((key, t_s),) = faults.items()
    assert FAIL_AT_S <= t_s <= FAIL_AT_S + 0.3, t_s
    # the other channels' spectra go on: each of the last windows, from 15 channels
    last = [cid for s in steps[-30:] for cid, _ in s.spectra]
    assert len(set(last)) == 15 and key.rsplit("/", 1)[-1] not in last


def test_an_error_of_the_read_s_level_call_sets_aside_that_read_s_channels(recording, monkeypatch):
    update_many = pipeline.update_many
    calls = [0]

    def flaky(trackers, t_end_s, samples, contiguous):
        calls[0] += 1
        if calls[0] == 25:
            raise RuntimeError("injected")
        return update_many(trackers, t_end_s, samples, contiguous)

    monkeypatch.setattr(pipeline, "update_many", flaky)
    steps, counts = _run(recording)
    faults = _faults(steps)
    # the call of one read: its accelerometers, each reported once; the agent goes on (every
    # load-cell and tray block to the end)
    accels = {k for k in faults if k.rsplit("/", 1)[-1].startswith("SN")}
    assert counts["errors"] == len(faults) == len(accels) >= 2, faults
    assert counts["blocks"] >= 5 * int(DURATION_S / 0.1)
