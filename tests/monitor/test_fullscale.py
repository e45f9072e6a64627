"""The full-scale bin at load-out (issue 19) against simulator truth: settings derived from the
bin's description, operator states, net flow / outflow / feed, and the bin-config advisory.

Seeds 0-1 here; bench/estimator.py scores seeds 100-104 (none of them is used in a test).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent.monitor import mass
from agent.monitor.config import AgentConfig, load_config, mass_config, parse_config
from agent.monitor.pipeline import BinPipeline
from agent.service.agent_cli import bin_config_from_scenario
from drivers.scenarios import get_scenario
from drivers.sim_drivers import SimulatedDrivers
from drivers.simulator import Simulator

FS = 2400.0
DOCS = Path(__file__).resolve().parents[2] / "docs"


def _sim(sc, seed, duration=None):
    ch = Simulator(sc, seed=seed).run(duration or sc.duration_s)
    lc = sum(ch.measured[f"LC{i}"].samples for i in range(1, 5))
    tr = {k: v.samples for k, v in ch.truth.items()}
    return lc, tr


def _at(x, t):
    return np.interp(t, np.arange(x.size) / FS, x)


def _score(sc, lc, tr):
    cfg = mass_config(bin_config_from_scenario(sc))
    est = mass.estimate_mass(lc, FS, cfg)
    t = est.time_s
    feed_rate = np.gradient(tr["fed_mass"], 1 / FS)
    out = dict(
        est=est,
        t=t,
        ore=_at(tr["ore_mass"], t),
        flow=_at(tr["flow"], t),
        feed=_at(feed_rate, t),
        gate_open=_at(tr["gate"], t) > 0.999,
    )
    # real gate / feed events within the settled outputs' span
    edges = np.r_[np.flatnonzero(np.diff((tr["gate"] > 0).astype(int))),
                  np.flatnonzero(np.diff((feed_rate > 1).astype(int)))] / FS  # fmt: skip
    out["events"] = int(np.sum(edges < t[-1]))
    return out


def _check_loadout(sc, r, margin_s=12.0, flow_sigma_rel=0.3):
    est, cap = r["est"], sc.bin.capacity_kg
    err = est.ore_mass_kg - r["ore"]
    assert np.max(np.abs(err)) < 0.005 * cap, np.max(np.abs(err)) / cap
    assert np.sqrt(np.mean(err**2)) < 0.002 * cap
    zm = np.abs(err) / est.ore_mass_sigma_kg
    assert 0.9 <= np.mean(zm < 2.0) <= 1.0
    g = r["gate_open"]
    net_true = r["flow"] - r["feed"]
    zf = np.abs(est.flow_kg_s - net_true) / est.flow_sigma_kg_s
    assert np.mean(zf[g] < 2.0) > 0.9
    # ... and not uselessly wide
    assert np.median(est.ore_mass_sigma_kg) < 0.003 * cap
    assert np.median(est.flow_sigma_kg_s[g]) < flow_sigma_rel * np.mean(r["flow"][g])
    # the net flow is limited by the flow's own 2 s fluctuation under the pulses (docs)
    rms = np.sqrt(np.mean((est.flow_kg_s - net_true)[g] ** 2)) / np.mean(r["flow"][g])
    assert rms < 0.25, rms
    # states: one change per gate event (at most one extra each), never idle while ore moves
    changes = np.flatnonzero(np.diff(est.state.astype(int)))
    assert r["events"] <= changes.size <= 2 * r["events"]
    moving = (r["flow"] > 1.0) | (r["feed"] > 1.0)
    assert not np.any((est.state == mass.STATE_IDLE) & moving)
    edges = np.flatnonzero(np.diff((r["gate_raw"] > 0).astype(int))) / FS
    to_edge = np.min(np.abs(r["t"][:, None] - edges[None, :]), axis=1)
    steady = to_edge > margin_s  # gate ramp 3 s, detection, placement
    want = np.where(g, mass.STATE_DISCHARGING_FILLING, mass.STATE_FILLING)
    assert np.mean(est.state[steady] == want[steady]) > 0.99
    # outflow and feed told apart: the feed measured while filling, held while the gate is
    # open, each sigma covering its error
    fill = (to_edge > 5.0) & (est.state == mass.STATE_FILLING)
    cover = np.abs(est.feed_kg_s - r["feed"]) < 2.0 * est.feed_sigma_kg_s
    assert fill.sum() > 100 and np.mean(cover[fill]) > 0.9
    df = steady & (est.state == mass.STATE_DISCHARGING_FILLING)
    assert np.mean(cover[df]) > 0.9
    assert np.max(np.abs(est.feed_kg_s[df] - r["feed"][df])) < 0.1 * sc.feed.rate_kg_s
    cover = np.abs(est.outflow_kg_s - r["flow"]) < 2.0 * est.outflow_sigma_kg_s
    assert np.mean(cover[df]) > 0.9
    np.testing.assert_allclose(est.outflow_kg_s[df] - est.feed_kg_s[df], est.flow_kg_s[df])


@pytest.fixture(scope="module")
def loadout():
    sc = get_scenario("fullscale-loadout")
    out = []
    for seed in (0, 1):
        lc, tr = _sim(sc, seed)
        r = _score(sc, lc, tr)
        r["gate_raw"] = tr["gate"]
        out.append(r)
    return sc, out


@pytest.mark.parametrize("i", [0, 1], ids=["s0", "s1"])
def test_fullscale_loadout_from_the_bin_description(loadout, i):
    """300 s of load-out with the settings that follow from the bin's description alone."""
    sc, runs = loadout
    _check_loadout(sc, runs[i])


def test_third_size_needs_only_its_description():
    """A 250 t TLO built from the simulator's parameters (the full-scale bin at half its
    length: masses / 8, Froude-scaled flow and feed L^2.5, stiffness ~ L): nothing but its
    description configures the estimator."""
    fs = get_scenario("fullscale-loadout")
    lf = 0.5
    geo = replace(fs.bin, label="250 t TLO", scale=10 * lf, capacity_kg=fs.bin.capacity_kg * lf**3,
                  outlet_diameter_m=fs.bin.outlet_diameter_m * lf,
                  cylinder_diameter_m=fs.bin.cylinder_diameter_m * lf,
                  cylinder_height_m=fs.bin.cylinder_height_m * lf,
                  hopper_height_m=fs.bin.hopper_height_m * lf, support_z_m=fs.bin.support_z_m * lf,
                  leg_half_spacing_m=fs.bin.leg_half_spacing_m * lf,
                  column_half_spacing_m=fs.bin.column_half_spacing_m * lf,
                  floor_z_m=fs.bin.floor_z_m * lf, fall_height_m=fs.bin.fall_height_m * lf,
                  rocking_height_m=fs.bin.rocking_height_m * lf)  # fmt: skip
    sc = replace(
        fs,
        name="tlo-250t",
        duration_s=150.0,
        bin=geo,
        initial_ore_kg=fs.initial_ore_kg * lf**3,
        pulsation=replace(
            fs.pulsation,
            amplitude_ref_n=fs.pulsation.amplitude_ref_n * lf**3,
            flow_ref_kg_s=fs.pulsation.flow_ref_kg_s * lf**2.5,
        ),  # fmt: skip
        structure=replace(
            fs.structure,
            stationary_mass_kg=fs.structure.stationary_mass_kg * lf**3,
            k_vertical_n_m=fs.structure.k_vertical_n_m * lf,
            gyration_radius_m=fs.structure.gyration_radius_m * lf,
        ),  # fmt: skip
        instruments=replace(fs.instruments, lc_rated_kg=fs.instruments.lc_rated_kg * lf**3),
        feed=replace(fs.feed, rate_kg_s=fs.feed.rate_kg_s * lf**2.5),
    )
    lc, tr = _sim(sc, 0)
    r = _score(sc, lc, tr)
    r["gate_raw"] = tr["gate"]
    cfg = mass_config(bin_config_from_scenario(sc))
    assert 2.0 < cfg.smooth_half_width_s < 7.6  # between the model bin and the 2000 t TLO
    # its transitions are placed within ~0.8 x 7.6 s; its pulses weigh more against its flow
    # (flow sigma ~0.4 of the outflow: measured 0.39)
    _check_loadout(sc, r, margin_s=6.0, flow_sigma_rel=0.5)


@pytest.mark.parametrize("seed", [3, 4])
def test_model_bin_no_false_idle_while_ore_flows(seed):
    """350 mm model bin (the opening whose pulses stalled the live rate into a false idle):
    idle never while ore flows, away from the first and last second of the flow."""
    sc = get_scenario("model-350")
    lc, tr = _sim(sc, seed)
    est = mass.estimate_mass(lc, FS, mass_config(AgentConfig().bin))
    t = est.time_s
    flow = _at(tr["flow"], t)
    on = np.flatnonzero(tr["flow"] > 1.0) / FS
    inner = (t > on[0] + 1.0) & (t < on[-1] - 1.0)
    assert not np.any((est.state == mass.STATE_IDLE) & inner & (flow > 1.0))
    assert np.flatnonzero(np.diff(est.state.astype(int))).size == 2


def test_configs_are_instances_of_one_rule():
    model = mass_config(load_config(DOCS / "agent-config.toml").bin)
    full = mass_config(load_config(DOCS / "agent-config-fullscale.toml").bin)
    default = mass.MassConfig(capacity_kg=2500.0, tare_kg=175.0)
    for name in ("smooth_half_width_s", "live_bandwidth_hz", "hold_s", "flow_on", "flow_off"):
        assert getattr(model, name) == pytest.approx(getattr(default, name))
    f = (2.0e6 / 2500.0) ** (1 / 6)
    assert full.smooth_half_width_s == pytest.approx(2.5 * f)
    assert full.live_bandwidth_hz == pytest.approx(0.3 / f**1.5)
    assert full.flow_on == pytest.approx(2000.0 / 160)
    assert not full.expect_tray and full.tare_kg == 175000.0
    with pytest.raises(ValueError, match="load_cell_rated_kg"):
        parse_config({"bin": {"capacity_kg": 2.0e6}})  # 2000 t on four 5 t cells


def _pipeline_advisories(config, seconds=14.0):  # settled latency 10.7 s at full scale
    drivers = SimulatedDrivers("fullscale-loadout", seed=2, start_ns=10**18)
    infos = drivers.channel_infos()
    ignore = [c.channel_id for c in infos if c.quantity == "accel" and not c.beside_load_cell]
    cfg = replace(config, channels=replace(config.channels, ignore=tuple(ignore)))
    pipe = BinPipeline(cfg, infos, start_ns=10**18, hht=False)
    raised, series = [], {}
    for batch in drivers.blocks(seconds):
        for b in batch:
            if b.source == "truth":
                continue
            step = pipe.ingest(b)
            raised += [(e.t_s, e) for e in step.alerts if e.kind == "raised"]
            for s in step.series:
                series.setdefault(s.name, []).append(s.values)
    return raised, {k: np.concatenate(v) for k, v in series.items()}


def test_wrong_bin_config_is_a_health_advisory_naming_the_fields():
    """The model-bin defaults on a 2000 t TLO: the load cells weigh 1675 t against a 2.5 t
    bin; an advisory naming bin.capacity_kg and bin.stationary_mass_kg within the rule's 5 s;
    with the full-scale config none, and the pipeline publishes outflow and feed."""
    raised, _ = _pipeline_advisories(AgentConfig())
    fit = [(t, e) for t, e in raised if e.rule == "bin_config"]
    assert fit and fit[0][0] < 8.0
    assert "bin.capacity_kg" in fit[0][1].message and "bin.stationary_mass_kg" in fit[0][1].message
    raised, series = _pipeline_advisories(load_config(DOCS / "agent-config-fullscale.toml"))
    assert not [e for _, e in raised if e.rule == "bin_config"]
    assert {"outflow", "outflow_sigma", "feed", "feed_sigma"} <= set(series)
