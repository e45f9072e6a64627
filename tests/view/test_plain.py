"""Steps cross to the view process as plain data: same content, no estimator import there."""

from __future__ import annotations

import dataclasses
import pickle
import subprocess
import sys

import numpy as np

from agent.monitor.alerts import AlertEvent, Severity
from agent.monitor.hht.stream import WindowResult
from agent.monitor.levels import Level
from agent.monitor.pipeline import Series, Step
from agent.monitor.quality import QualityChange
from agent.view.plain import from_plain, to_plain
from drivers import wire


def _window() -> WindowResult:
    values = {"t_start_ns": 1, "t_end_ns": 2_000_000_001, "sample_rate_hz": 128.0,
              "freq_edges_hz": np.linspace(0, 50, 501), "marginal": np.arange(500.0),
              "dominant_freq_hz": 1.25, "band_amplitude": 0.5, "columns": np.ones((500, 4)),
              "columns_t0_ns": 1_500_000_001}  # fmt: skip
    for f in dataclasses.fields(WindowResult):  # the rest: a value of each field's kind
        values.setdefault(f.name, 3 if "int" in str(f.type) else 0.25)
    return WindowResult(**values)


def test_plain_steps_carry_everything_the_view_reads() -> None:
    block = wire.Block("tlo1", "ni", "d", "SN1", "accel", 2048.0, 10**9, 3,
                       np.arange(205, dtype=np.float32))  # fmt: skip
    level = Level(1.1, 0.2, 0.3, 0.004, 8.0, 0.005, True)
    alert = AlertEvent(1.2, "raised", "quake_level", Severity.ALARM, 7, 1.0, {"SN1": 0.4}, ("SN1",))
    change = QualityChange(1.3, block.key, "spike", "ok", "2 isolated outlier(s)")
    step = Step(
        series=[Series("total_mass", "mass", 0.5, 480.0, np.linspace(2000, 1990, 48))],
        levels={"SN1": level}, spectra=[("SN1", _window())], alerts=[alert], quality=[change],
        accel=[block],
    )  # fmt: skip
    payload = pickle.dumps(to_plain([step], [alert, change], {"SN1": level}))
    steps, events, kept = from_plain(*pickle.loads(payload))
    (got,) = steps
    s = got.series[0]
    assert (s.name, s.quantity, s.t0_s, s.rate_hz) == ("total_mass", "mass", 0.5, 480.0)
    assert np.array_equal(s.values, step.series[0].values)
    assert vars(got.levels["SN1"]) == dataclasses.asdict(level) == vars(kept["SN1"])
    cid, res = got.spectra[0]
    assert cid == "SN1"
    for f in dataclasses.fields(WindowResult):
        a, b = getattr(res, f.name), getattr(step.spectra[0][1], f.name)
        assert np.array_equal(a, b) if isinstance(b, np.ndarray) else a == b, f.name
    assert got.alerts == [alert] and isinstance(events[0], AlertEvent) and events[0] == alert
    assert got.alerts[0].severity == Severity.ALARM
    assert vars(got.quality[0]) == dataclasses.asdict(change) == vars(events[1])
    b = got.accel[0]
    assert (b.channel_id, b.sample_rate_hz, b.t0_ns, b.end_ns) == (
        "SN1", 2048.0, 10**9, block.end_ns,
    )  # fmt: skip
    assert np.array_equal(b.samples, block.samples)


def test_view_process_side_imports_no_estimator() -> None:
    code = (
        "import sys, pickle; import agent.view.process, agent.view.viewer; "
        "print(' '.join(sorted(sys.modules)))"
    )
    mods = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.split()  # fmt: skip
    heavy = [m for m in mods if m.split(".")[0] in ("numba", "llvmlite")
             or m.startswith(("scipy.signal", "agent.monitor.pipeline", "agent.monitor.quality",
                              "agent.monitor.levels", "agent.monitor.hht"))]  # fmt: skip
    assert "agent.view.viewer" in mods and heavy == []
