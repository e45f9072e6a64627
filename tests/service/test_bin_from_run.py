"""The bin from the drivers (issue 19): ``RunInfo.bin`` carries the bin's description, an agent
without ``--config`` takes its ``[bin]`` from it (and says so), an explicit configuration wins
and a disagreement is the ``bin_description`` health advisory naming the fields.

Runs the agent over the sample recordings (``recordings/``, made by the simulated drivers), the
way ``siloquake agent --from-recording`` does, and one recording without the field.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent.monitor.config import AgentConfig, BinConfig, ConfigError, bin_from_description
from agent.service.offline import run_recordings
from drivers import wire
from drivers.discharge import simulate_discharge
from drivers.scenarios import get_scenario
from drivers.sim_drivers import SimulatedDrivers, bin_description
from replay.blocks import peek_block
from replay.mcap_reader import Recording
from replay.mcap_writer import RecordingWriter

RECORDINGS = Path(__file__).resolve().parents[2] / "recordings"
FULL = RECORDINGS / "fullscale-loadout_seed3_wagon1.mcap"  # seed 3, 5-73 s of the load-out
QUIET = RECORDINGS / "quiet_seed4.mcap"  # model bin, full, gate shut, 10 s


def _run(path, config, bin_source):
    notes, series, alerts = [], {}, []

    def on_step(_run, step):
        for s in step.series:
            if s.name in ("ore_mass", "ore_mass_sigma"):
                t = s.t0_s + np.arange(len(s.values)) / s.rate_hz
                series.setdefault(s.name, []).append((t, np.asarray(s.values)))
        alerts.extend(e for e in step.alerts if e.kind == "raised")

    with Recording(str(path)) as rec:
        result = run_recordings([rec], "tlo1", config, None, hht=False, on_step=on_step,
                                console=notes.append, bin_source=bin_source)  # fmt: skip
    out = {k: tuple(np.concatenate(p) for p in zip(*v, strict=True)) for k, v in series.items()}
    return result, notes, out, alerts


def _copy(src, dst, until_s: float = np.inf, bin_absent: bool = False, bin=None):
    """``src`` rewritten with the real writer: its first ``until_s`` of messages, optionally
    with a RunInfo as recorded before ``RunInfo.bin`` existed, or with another ``bin``."""
    with Recording(str(src)) as rec:
        runs, infos, msgs = rec.runs(), rec.channel_infos(), list(rec.messages())
    w = RecordingWriter(str(dst))
    w.add_run(
        replace(runs[0], bin=None) if bin_absent else replace(runs[0], bin=bin or runs[0].bin)
    )
    for info in infos.values():
        w.add_channel_info(info)
    for m in msgs:
        if m.log_time_ns - msgs[0].log_time_ns <= until_s * 1e9:
            block = None if m.raw else peek_block(m.payload)
            w.write(m.key, m.payload, m.log_time_ns, m.publish_time_ns, m.sequence, block)
    w.close()
    return dst


def test_simulated_drivers_describe_their_bin_and_it_survives_the_wire():
    sc = get_scenario("fullscale-loadout")
    run = SimulatedDrivers(sc, seed=3, start_ns=1).run_info()
    back = wire.decode_run_info(wire.encode_run_info(run))
    assert back.bin == run.bin == bin_description(sc)
    b = bin_from_description(back.bin, "tlo1")
    assert (b.capacity_kg, b.stationary_mass_kg, b.stiffness_n_per_m) == (2.0e6, 175000.0, 4.6729e8)
    assert (b.has_tray, b.feed_rate_kg_s, b.load_cell_rated_kg) == (False, 1200.0, 470000.0)
    # recorded files (and drivers) without the field read as "not described"
    assert wire.decode_run_info(wire.encode_run_info(replace(run, bin=None))).bin is None
    with Recording(str(FULL)) as rec:
        assert rec.runs()[0].bin == bin_description(sc)


def test_full_scale_run_without_config_gets_the_full_scale_bin_from_runinfo(tmp_path):
    """No --config on the 2000 t load-out: the agent weighs 1,500 t (the model-bin defaults
    read 1,680 t: 175 kg instead of 175 t stationary) with the full-scale settings. The first
    24 s of the sample (gate opening at 10 s included; the settled latency is 10.7 s)."""
    part = _copy(FULL, tmp_path / "part.mcap", until_s=24.0)
    result, notes, series, alerts = _run(part, AgentConfig(), "drivers")
    said = [n for n in notes if "RunInfo.bin" in n]
    assert said and "2e+06 kg capacity" in said[0] and "175000 kg stationary" in said[0], notes
    assert "no tray" in said[0]
    t, m = series["ore_mass"]
    _, sig = series["ore_mass_sigma"]
    sc = get_scenario("fullscale-loadout")
    truth = simulate_discharge(sc, seed=3, duration_s=t[-1] + 1.0, rate_hz=50.0)
    ore = np.interp(t, truth["t"], truth["ore_mass"])
    ok = np.isfinite(m)
    assert ok.mean() > 0.8
    assert np.max(np.abs(m - ore)[ok]) < 0.005 * 2.0e6  # issue 19: 0.5 % of capacity
    # the full-scale calibration sigma (1e-3 of 2000 t), not the model bin's 2.5 kg
    assert np.median(sig[ok]) > 1000.0
    assert not [a for a in alerts if a.rule in ("bin_config", "bin_description")]


def test_explicit_config_wins_and_a_disagreement_is_an_advisory():
    wrong = replace(AgentConfig(), bin=replace(BinConfig(), capacity_kg=3000.0, has_tray=False))
    result, notes, _, alerts = _run(QUIET, wrong, "config")
    adv = [a for a in alerts if a.rule == "bin_description"]
    assert adv and adv[0].severity.name == "ADVISORY"
    assert set(adv[0].channels) == {"bin.capacity_kg", "bin.has_tray"}
    assert any("bin.capacity_kg 3000.0 vs 2500.0" in n for n in notes), notes
    # the same configuration as the drivers' bin: no advisory, nothing said
    same = replace(AgentConfig(), bin=bin_from_description(bin_description(get_scenario("quiet")),
                                                           "tlo1"))  # fmt: skip
    _, notes, _, alerts = _run(QUIET, same, "config")
    assert not [a for a in alerts if a.rule == "bin_description"]
    assert not [n for n in notes if "RunInfo.bin" in n]


def test_recording_without_bin_description_keeps_the_default_and_says_so(tmp_path):
    """A file recorded before RunInfo.bin existed (the field absent) still reads and runs."""
    old = _copy(QUIET, tmp_path / "old.mcap", bin_absent=True)
    _, notes, series, _ = _run(old, AgentConfig(), "drivers")
    assert any("do not describe the bin" in n and "1:10 model bin" in n for n in notes), notes
    assert np.isfinite(series["ore_mass"][1]).any()


def test_a_hostile_bin_description_is_refused_naming_the_field(tmp_path):
    """From the network: a description no bin has (here 1e300 kg, which would stretch the
    estimator's time constants to 1e49 s) is refused with its field named; the default stays."""
    sc = get_scenario("quiet")
    bad = replace(bin_description(sc), capacity_kg=1e300, load_cell_rated_kg=1e300)
    path = _copy(QUIET, tmp_path / "bad.mcap", bin=bad)
    _, notes, series, _ = _run(path, AgentConfig(), "drivers")
    assert any("refused" in n and "RunInfo.bin.capacity_kg" in n for n in notes), notes
    assert np.isfinite(series["ore_mass"][1]).any()
    with pytest.raises(ConfigError, match="RunInfo.bin.stiffness_n_per_m"):
        bin_from_description(replace(bin_description(sc), stiffness_n_per_m=float("nan")), "t")
