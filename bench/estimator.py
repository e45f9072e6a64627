"""Cost of the online estimator and speed of the time-varying-mass integrator.

Data: the simulator's model bin (default model-400-stiffness-loss), 16 accelerometers and 4 load
cells, all at 2400 S/s (the EOM experiments of thesis 4.5), generated before timing and fed in
0.1 s blocks as the live agent receives them.

Figures:
* estimator pipeline (:class:`agent.monitor.residual.SupportMonitor`: band filters with AC-coupling
  correction and drift-free integration, remaining mass / flow / states, support residual,
  reconstructed excitation, thesis-mode Eq 6-7, RLS stiffness identification, f_n(t), the
  tray-aided Kalman/RTS mass and flow fed with the tray beams at 10 S/s) on the
  16-channel block (it selects and averages the four accelerometers beside the load cells):
  CPU seconds per second of data = fraction of one core (goal < 0.02);
* reference measured in the same run: a plain numpy pass over the same blocks (mean, RMS and
  peak of every channel), and the estimator's cost as a multiple of it;
* integrator: Newmark average-acceleration steps per second of
  :func:`agent.monitor.eom.integrate_eom` with M, c, k and F changing at every step, and
  generalized-alpha for comparison.

* full-scale load-out (issue 19): ``fullscale-loadout`` 300 s on seeds 100-104 (no test uses
  them), the mass estimator configured from the bin's description alone
  (``docs/agent-config-fullscale.toml``): mass max / RMS error (% of capacity), net flow RMS
  error while the gate is open (% of the mean outflow), 2-sigma coverage of mass and net flow,
  state changes per real gate/feed event, and the linear floor of the net flow (the Wiener
  filter from the truth's own spectra: what no smoother of the load cells can beat, see
  docs/estimator.md); model bin (every opening, seeds 100-102): seconds
  of idle while ore flows, away from the first and last second of the flow.

Last line: JSON with ``estimator_core_fraction``, ``integrator_steps_per_s`` and the
``fullscale_*`` / ``model_false_idle_s`` figures.

    python bench/estimator.py [--duration 30] [--scenario model-400-stiffness-loss] [--repeat 3]
        [--fullscale-seeds 100,101,102,103,104] [--model-seeds 100,101,102]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from agent.monitor import eom, mass, residual
from drivers.constants import GRAVITY_M_S2
from drivers.scenarios import get_scenario
from drivers.simulator import Simulator

RATE_HZ = 2400.0
BLOCK_S = 0.1


def _blocks(scenario: str, duration_s: float):
    sc = get_scenario(scenario)
    sim = Simulator(sc, seed=0, accel_rate_hz=RATE_HZ, force_rate_hz=RATE_HZ)
    accel_ids = [s.channel_id for s in sim.sensors if s.quantity == "accel"]
    beside = [accel_ids.index(s.channel_id) for s in sim.sensors if s.beside_load_cell]
    corners = next(s.highpass_corners_hz for s in sim.sensors if s.beside_load_cell)
    blocks = []
    t = 0.0
    while t < duration_s - 1e-9:
        t = min(t + BLOCK_S, duration_s)
        ch = sim.advance(t)
        acc = np.column_stack([ch.measured[c].samples for c in accel_ids])  # (n, 16)
        lc = np.column_stack([ch.measured[f"LC{i}"].samples for i in range(1, 5)])  # (n, 4)
        tr = ch.measured.get("TRAY")
        tray = None if tr is None else (tr.samples, tr.first_index / sim.tray_rate_hz)
        blocks.append((ch.measured["LC1"].first_index / RATE_HZ, lc, acc, tray))
    return sc, blocks, beside, corners


def _run_estimator(sc, blocks, beside, corners) -> float:
    st = sc.structure
    cfg = residual.MonitorConfig(
        stationary_mass_kg=st.stationary_mass_kg, stiffness_n_per_m=st.k_vertical_n_m,
        damping_ratio=st.zeta, capacity_kg=sc.bin.capacity_kg,
    )  # fmt: skip
    mon = residual.SupportMonitor(cfg, RATE_HZ, RATE_HZ, corners)
    c0 = time.process_time()
    for t0, lc, acc, tray in blocks:
        tr, tr_t0 = (None, None) if tray is None else tray
        mon.update(lc.sum(axis=1), t0, acc[:, beside], t0, tray_kg=tr, tray_t0_s=tr_t0)
    return time.process_time() - c0


def _run_reference(blocks) -> float:
    c0 = time.process_time()
    for _, lc, acc, _ in blocks:
        for x in (acc, lc):
            x.mean(axis=0)
            np.sqrt(np.mean(x * x, axis=0))
            np.max(np.abs(x), axis=0)
    return time.process_time() - c0


def _integrator_rate(n_steps: int, scheme: str) -> float:
    t = np.arange(n_steps) / RATE_HZ
    rng = np.random.default_rng(0)
    ore = np.clip(2500.0 - 2500.0 * t / t[-1], 0.0, None)
    force = rng.normal(0.0, 300.0, n_steps)
    k = np.full(n_steps, 4.55e6)
    eom.integrate_eom(t[:100], 175.0 + ore[:100], force[:100], k[:100], 0.02, scheme=scheme)
    best = np.inf
    for _ in range(3):
        c0 = time.perf_counter()
        eom.integrate_eom(t, 175.0 + ore, force, k, 0.02, scheme=scheme)
        best = min(best, time.perf_counter() - c0)
    return n_steps / best


def _linear_flow_floor_pct(lc: np.ndarray, tr: dict, stationary_kg: float) -> float:
    """Net-flow error floor of *any* linear smoother of the load-cell sum, % of the mean outflow
    while the gate is fully open: the non-causal Wiener filter built from the simulator's own
    truth (spectra known exactly). On the estimator's 50 Hz block means ``z = sum / g - tare``:
    disturbance ``z - M`` (pulse force, thrust, structure), flow fluctuation about a cubic trend
    per gate-open window (Welch, 2048 samples); a mass smoother's flow error spectrum is
    ``S_W S_d / (S_M + S_d)`` with ``S_M = S_W / (2 pi f)^2``. Gate ramps and surges left out."""
    from scipy import signal

    d = round(RATE_HZ / 50.0)
    n = lc.size // d * d

    def blk(x: np.ndarray) -> np.ndarray:
        return x[:n].reshape(-1, d).mean(axis=1)

    z = blk(lc) / GRAVITY_M_S2 - stationary_kg
    ore, flow, gate = blk(tr["ore_mass"]), blk(tr["flow"]), blk(tr["gate"])
    g = gate > 0.999
    edges = np.flatnonzero(np.diff(g.astype(int))) + 1
    bounds = np.r_[0, edges, g.size]
    nps = 2048
    s_d, s_w = [], []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if not g[a] or b - a < nps:
            continue
        x = np.arange(b - a, dtype=float)
        w = flow[a:b] - np.polyval(np.polyfit(x, flow[a:b], 3), x)
        f, p_d = signal.welch(z[a:b] - ore[a:b], fs=50.0, nperseg=nps)
        s_d.append(p_d)
        s_w.append(signal.welch(w, fs=50.0, nperseg=nps)[1])
    if not s_d:
        return float("nan")
    sd, sw = np.mean(s_d, axis=0), np.mean(s_w, axis=0)
    sm = np.zeros_like(sw)
    sm[1:] = sw[1:] / (2 * np.pi * f[1:]) ** 2
    err = np.sum(sw * sd / np.maximum(sm + sd, 1e-300)) * (f[1] - f[0])
    return float(100 * np.sqrt(err) / np.mean(flow[g]))


def _fullscale(seeds: list[int]) -> dict[str, float]:
    from pathlib import Path

    from agent.monitor.config import load_config, mass_config

    doc = Path(__file__).resolve().parents[1] / "docs" / "agent-config-fullscale.toml"
    cfg = mass_config(load_config(doc).bin)
    sc = get_scenario("fullscale-loadout")
    cap = sc.bin.capacity_kg
    rows = []
    for seed in seeds:
        ch = Simulator(sc, seed=seed).run(sc.duration_s)
        lc = sum(ch.measured[f"LC{i}"].samples for i in range(1, 5))
        tr = {k: v.samples for k, v in ch.truth.items()}
        c0 = time.process_time()
        est = mass.estimate_mass(lc, RATE_HZ, cfg)
        cost = time.process_time() - c0
        t = est.time_s
        tt = np.arange(lc.size) / RATE_HZ
        feed_rate = np.gradient(tr["fed_mass"], 1 / RATE_HZ)
        ore, flow = np.interp(t, tt, tr["ore_mass"]), np.interp(t, tt, tr["flow"])
        feed = np.interp(t, tt, feed_rate)
        g = np.interp(t, tt, tr["gate"]) > 0.999
        err = est.ore_mass_kg - ore
        ferr = est.flow_kg_s - (flow - feed)
        # real gate / feed events within the settled outputs' span
        edges = np.r_[np.flatnonzero(np.diff((tr["gate"] > 0).astype(int))),
                      np.flatnonzero(np.diff((feed_rate > 1).astype(int)))] / RATE_HZ  # fmt: skip
        events = int(np.sum(edges < t[-1]))
        changes = np.flatnonzero(np.diff(est.state.astype(int))).size
        idle = np.sum((est.state == mass.STATE_IDLE) & ((flow > 1) | (feed > 1))) * (t[1] - t[0])
        rows.append([
            100 * np.max(np.abs(err)) / cap, 100 * np.sqrt(np.mean(err**2)) / cap,
            100 * np.sqrt(np.mean(ferr[g] ** 2)) / np.mean(flow[g]),
            np.mean(np.abs(err / est.ore_mass_sigma_kg) < 2),
            np.mean(np.abs(ferr / est.flow_sigma_kg_s)[g] < 2), changes / events, idle,
            cost / sc.duration_s, _linear_flow_floor_pct(lc, tr, sc.structure.stationary_mass_kg),
        ])  # fmt: skip
        r = rows[-1]
        print(
            f"fullscale-loadout seed {seed}: mass max {r[0]:.3f} % RMS {r[1]:.3f} % of "
            f"capacity; net flow RMS {r[2]:.1f} % of mean outflow; 2-sigma coverage mass "
            f"{r[3]:.3f} flow {r[4]:.3f}; {changes} state changes for {events} events; idle "
            f"while ore moves {r[6]:.2f} s; mass estimator {100 * r[7]:.3f} % of one core; "
            f"linear floor of the net flow {r[8]:.1f} %"
        )
    a = np.array(rows)
    return {
        "fullscale_mass_max_pct": round(float(a[:, 0].max()), 3),
        "fullscale_mass_rms_pct": round(float(a[:, 1].max()), 3),
        "fullscale_flow_rms_pct": round(float(a[:, 2].max()), 2),
        "fullscale_mass_coverage_min": round(float(a[:, 3].min()), 3),
        "fullscale_flow_coverage_min": round(float(a[:, 4].min()), 3),
        "fullscale_state_changes_per_event": round(float(a[:, 5].max()), 3),
        "fullscale_idle_while_moving_s": round(float(a[:, 6].max()), 2),
        "fullscale_mass_core_fraction": round(float(a[:, 7].max()), 5),
        # what no linear smoother of the load cells can beat (seed with the highest floor)
        "fullscale_flow_floor_pct": round(float(a[:, 8].max()), 2),
    }


def _model_false_idle(seeds: list[int]) -> float:
    from agent.monitor.config import AgentConfig, mass_config

    cfg = mass_config(AgentConfig().bin)
    worst = 0.0
    for mm in (200, 250, 300, 350, 400):
        sc = get_scenario(f"model-{mm}")
        for seed in seeds:
            ch = Simulator(sc, seed=seed).run(sc.duration_s)
            lc = sum(ch.measured[f"LC{i}"].samples for i in range(1, 5))
            est = mass.estimate_mass(lc, RATE_HZ, cfg, tray_kg=ch.measured["TRAY"].samples)
            f = ch.truth["flow"].samples
            on = np.flatnonzero(f > 1.0) / RATE_HZ
            t = est.time_s
            flow = np.interp(t, np.arange(f.size) / RATE_HZ, f)
            inner = (t > on[0] + 1.0) & (t < on[-1] - 1.0) & (flow > 1.0)
            s = float(np.sum(inner & (est.state == mass.STATE_IDLE)) * (t[1] - t[0]))
            print(f"model-{mm} seed {seed}: idle while ore flows {s:.2f} s")
            worst = max(worst, s)
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of data (default 30)")
    ap.add_argument("--scenario", default="model-400-stiffness-loss", help="simulator scenario")
    ap.add_argument("--repeat", type=int, default=3, help="timed repetitions, best kept (3)")
    ap.add_argument("--steps", type=int, default=2_000_000, help="integrator steps (2e6)")
    ap.add_argument("--fullscale-seeds", default="100,101,102,103,104", help="load-out seeds")
    ap.add_argument("--model-seeds", default="100,101,102", help="model-bin seeds")
    args = ap.parse_args()
    seeds = [int(x) for x in args.fullscale_seeds.split(",") if x]
    full = _fullscale(seeds)
    false_idle = _model_false_idle([int(x) for x in args.model_seeds.split(",") if x])

    sc, blocks, beside, corners = _blocks(args.scenario, args.duration)
    n_samples = sum(b[1].shape[0] for b in blocks)
    print(
        f"data: {args.scenario}, {args.duration:g} s, 16 accelerometers + 4 load cells at "
        f"{RATE_HZ:g} S/s, {len(blocks)} blocks of {BLOCK_S:g} s ({n_samples} samples/channel)"
    )
    _run_estimator(sc, blocks[:20], beside, corners)  # warm-up: load numba caches
    est = min(_run_estimator(sc, blocks, beside, corners) for _ in range(args.repeat))
    ref = min(_run_reference(blocks) for _ in range(args.repeat))
    frac = est / args.duration
    ref_frac = ref / args.duration
    print(
        f"estimator pipeline: {est * 1e3:.1f} ms CPU for {args.duration:g} s of data = "
        f"{100 * frac:.2f} % of one core (goal < 2 %)"
    )
    print(
        f"reference (numpy mean/RMS/peak of the 20 channels, same blocks): {ref * 1e3:.1f} ms "
        f"= {100 * ref_frac:.3f} % of one core; estimator = {est / ref:.1f} x reference"
    )
    nm = _integrator_rate(args.steps, "newmark")
    ga = _integrator_rate(args.steps, "generalized-alpha")
    print(
        f"integrator: Newmark average acceleration {nm / 1e6:.1f} M steps/s, "
        f"generalized-alpha {ga / 1e6:.1f} M steps/s (M, c, k, F new at every step); "
        f"{nm / RATE_HZ:.0f} x real time at {RATE_HZ:g} S/s"
    )
    print(json.dumps({
        "estimator_core_fraction": round(frac, 5),
        "integrator_steps_per_s": round(nm),
        "reference_core_fraction": round(ref_frac, 6),
        "estimator_vs_reference": round(est / ref, 2),
        "generalized_alpha_steps_per_s": round(ga),
        **full,
        "model_false_idle_s": round(false_idle, 3),
    }))  # fmt: skip


if __name__ == "__main__":
    main()
