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

Last line: JSON with ``estimator_core_fraction`` and ``integrator_steps_per_s``.

    python bench/estimator.py [--duration 30] [--scenario model-400-stiffness-loss] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from agent.monitor import eom, residual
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of data (default 30)")
    ap.add_argument("--scenario", default="model-400-stiffness-loss", help="simulator scenario")
    ap.add_argument("--repeat", type=int, default=3, help="timed repetitions, best kept (3)")
    ap.add_argument("--steps", type=int, default=2_000_000, help="integrator steps (2e6)")
    args = ap.parse_args()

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
    }))  # fmt: skip


if __name__ == "__main__":
    main()
