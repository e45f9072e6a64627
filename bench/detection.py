"""Quake detection measured on the simulator: our rules against an ObsPy STA/LTA peer (issue 15).

Every signal goes through the real pipeline offline (:class:`agent.monitor.pipeline.BinPipeline`
fed with the simulated drivers' blocks, no Zenoh), with the default configuration (full-scale
runs: ``docs/agent-config-fullscale.toml``). Seeds 500-502 (quake family, ordinary) and 600-607
(openings): no test uses them (tests use 0-13, 21 and 42). The opening lift's form was chosen
after looking at openings of seeds 401, 402, 600 and 601, so 600-601 are not fully unseen.

Signals, per seed:

* the graded quake family on ``model-400`` (``drivers.quake_family``: 28 episodes, every mode
  x, y, z, rz, detunings 0-20 %, onsets early/mid/late, durations 2-8 s), and the same
  discharge without the episode (same seed), which is also an ordinary discharge;
* ordinary discharges of every opening (200-400 mm; HHT on, as live) and, with
  ``--fullscale``, ``fullscale-loadout``;
* warm gate openings: ``model-400`` whose gate opens first at 6 s (the level detectors valid),
  then every 8 s for 1.5 s, each opening's surge gain drawn from 0.3-1.2
  (``flow.surge_gain_range``).

Figures:

* an episode's strength: RMS of the accelerometers along the mode (x, y, z; x and y for rz),
  band 0.5-30 Hz (the global modes' band; the quake band of a 3 Hz low-pass would hide the
  vertical mode), over the last second of the episode, over the same on the discharge without
  it. Classes weak 1.5-3x, moderate 3-8x, strong > 8x; below 1.5x the episode is not counted
  (it barely changed the response);
* P(detect): the quake alarm raised between the episode's start and 2 s after its end;
  latency from the start; amplitude at the alarm over the episode's peak (same band, 0.2 s RMS),
  and the same 0.1 s bin of the discharge without the episode over that peak
  (``amplitude_floor_fraction_weak``: the ordinary response's share, which no detector gets
  under);
* false alerts per hour per rule on ordinary discharges and gate openings; quake alarms and
  warnings per opening (window from the opening to the next);
* the warning's lead: the share of detected episodes whose ``quake_level_warning`` rose at
  least 0.3 s before the alarm;
* the peer: recursive STA/LTA (``obspy.signal.trigger.recursive_sta_lta``, STA 0.5 s, LTA 10 s)
  on the mean square of the quake-band (< 3 Hz) hopper channels, once as textbook and once with
  a floor under the LTA (``PEER_LTA_FLOOR``); the on-threshold is set in this run to just above
  the largest ratio seen on every ordinary discharge and opening (zero false triggers), and
  ``trigger_onset`` gives the triggers.

    python bench/detection.py [--quick] [--seeds 500,501,...] [--openings 200]
        [--opening-seed 600] [--ordinary-seeds 3] [--fullscale] [--workers 2]

Last line: JSON with the keys of issue 15's targets table. Needs the ``bench`` extra (obspy).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections import defaultdict
from dataclasses import replace
from multiprocessing import get_context

import numpy as np
from scipy import signal

RATE_HZ = 2048.0
PEER_RATE_HZ = 64.0
PEER_STA_S, PEER_LTA_S = 0.5, 10.0
PEER_LTA_FLOOR = 0.05**2  # (m/s^2)^2: a floor of 0.05 m/s^2 RMS under the LTA
PEER_WARM_S = 5.0  # the peer's LTA settles first (as our levels)
DETECT_AFTER_S = 2.0
LEAD_S = 0.3
CLASSES = (("weak", 1.5, 3.0), ("moderate", 3.0, 8.0), ("strong", 8.0, math.inf))
OPEN_FIRST_S, OPEN_EVERY_S, OPEN_FOR_S = 6.0, 8.0, 1.5
QUAKE_RUN_S = 32.0  # model-400's flow ends at about 29.5 s (gate at 6 s)
MODE_DIRS = {"x": ("x",), "y": ("y",), "z": ("z",), "rz": ("x", "y")}
MODE_FREQ = {"x": "natural_freq_x", "y": "natural_freq_y", "z": "natural_freq",
             "rz": "natural_freq_rz"}  # fmt: skip
TRUTH_DECIMATION = 24  # simulator truth kept at 100 Hz (2400 S/s / 24)
LOCKED = 0.04  # |r - 1| <= 2 zeta: the pulses inside the mode's +-2 zeta band


# ------------------------------------------------------------------------- one run (a worker)
def _scenario(case: dict):
    from drivers.quake_family import quake_family
    from drivers.scenarios import GateSchedule, get_scenario

    kind = case["kind"]
    if kind in ("quake", "base"):
        # A warm agent: the built-in gate opens at 6 s, after the level detectors are valid
        # (4.2 s; drivers.scenarios.GATE_OPEN_S); cut 2.5 s after the flow ends. Until issue
        # 14 item 7 the gate opened at 2 s and this bench shifted the family by 4 s.
        sc = (
            quake_family("model-400", case["seed"])[case["member"]]
            if kind == "quake"
            else get_scenario("model-400")
        )
        return replace(sc, duration_s=QUAKE_RUN_S)
    if kind == "openings":
        base = get_scenario("model-400")
        n = case["openings"]
        return replace(
            base,
            name="model-400-openings",
            duration_s=OPEN_FIRST_S + OPEN_EVERY_S * n,
            gate=GateSchedule(first_open_s=OPEN_FIRST_S, open_s=OPEN_FOR_S, period_s=OPEN_EVERY_S),
            flow=replace(base.flow, surge_gain_range=(0.3, 1.2)),
        )
    return get_scenario(case["scenario"])


def run_case(case: dict) -> dict:
    """Simulate one scenario, run it through the pipeline; alerts, band envelopes, peer ratio."""
    from agent.monitor.config import AgentConfig, load_config
    from agent.monitor.pipeline import BinPipeline
    from drivers.sim_drivers import SimulatedDrivers

    t_wall = time.perf_counter()
    sc = _scenario(case)
    fullscale = sc.name.startswith("fullscale")
    cfg = load_config("docs/agent-config-fullscale.toml") if fullscale else AgentConfig()
    drv = SimulatedDrivers(sc, seed=case["seed"], start_ns=0, accel_rate_hz=RATE_HZ, truth=True)
    infos = drv.channel_infos()
    pipe = BinPipeline(cfg, infos, start_ns=0, hht=case.get("hht", False))
    accel = {c.channel_id: c for c in infos if c.quantity == "accel"}
    raw: dict[str, list[np.ndarray]] = defaultdict(list)
    flow: list[np.ndarray] = []
    flow_rate = None
    events = []
    levels: dict[int, list[float]] = defaultdict(list)  # 0.1 s tick -> valid channel levels
    # the simulator's own truth (not on the wire): pulse rate and mode frequencies, at 100 Hz
    truth: dict[str, list[np.ndarray]] = defaultdict(list)
    advance = drv.sim.advance

    def advance_keeping_truth(t_s):
        chunk = advance(t_s)
        for k in ("pulse_rate", *MODE_FREQ.values()):
            x = chunk.truth[k].samples
            i0 = (-chunk.truth[k].first_index) % TRUTH_DECIMATION
            truth[k].append(np.asarray(x[i0::TRUTH_DECIMATION], dtype=np.float64))
        return chunk

    drv.sim.advance = advance_keeping_truth
    for batch in drv.blocks():
        for b in batch:
            if b.source == "truth":
                if b.channel_id == "flow":
                    flow.append(b.samples.astype(np.float64))
                    flow_rate = b.sample_rate_hz
                continue
            if b.channel_id in accel:
                raw[b.channel_id].append(b.samples.astype(np.float64))
            step = pipe.ingest(b)
            for e in step.alerts:
                events.append((e.rule, e.kind, float(e.t_s), float(e.onset_s)))
            for lv in step.levels.values():
                if lv.valid:
                    levels[round(lv.t_s * 10)].append(lv.quake_rms_m_s2)
    truth_rate = drv.sim.truth_rate_hz / TRUTH_DECIMATION
    tr = {k: np.concatenate(v) for k, v in truth.items()}
    ratios = []  # per episode: median true pulse rate / the locked mode's frequency
    for qe in sc.quakes:
        i0, i1 = int(qe.t_start_s * truth_rate), int(qe.t_end_s * truth_rate)
        pr, fm = tr["pulse_rate"][i0:i1], tr[MODE_FREQ[qe.mode]][i0:i1]
        on = pr > 0
        ratios.append(float(np.median(pr[on] / fm[on])) if on.any() else math.nan)
    ids = sorted(raw)
    x = np.array([np.concatenate(raw[c]) for c in ids])
    n = x.shape[1]
    # mode band (0.5-30 Hz) envelopes per direction: 0.2 s RMS, at 10 Hz
    sos = signal.butter(4, (0.5, 30.0), "bandpass", fs=RATE_HZ, output="sos")
    band = signal.sosfilt(sos, x, axis=1)
    hop = int(RATE_HZ / 10)
    m = n // hop
    ms = (band[:, : m * hop] ** 2).reshape(len(ids), m, hop).mean(axis=2)
    ms2 = 0.5 * (ms + np.concatenate([ms[:, :1], ms[:, :-1]], axis=1))  # 0.2 s
    env = {}
    for d in ("x", "y", "z"):
        rows = [i for i, c in enumerate(ids) if accel[c].direction == d]
        env[d] = np.sqrt(ms2[rows].mean(axis=0))
    # peer characteristic function: mean square of the quake-band hopper channels
    dec = int(RATE_HZ / PEER_RATE_HZ)
    lp = signal.butter(4, 3.0, "lowpass", fs=RATE_HZ, output="sos")
    hop_rows = [i for i, c in enumerate(ids) if accel[c].location == "hopper"]
    quake = signal.sosfilt(lp, x[hop_rows], axis=1)[:, ::dec]
    cf = np.mean(quake**2, axis=0)
    peer = _peer_ratios(cf)
    fl = np.concatenate(flow) if flow else np.zeros(0)
    flowing = np.flatnonzero(fl > 0.5)
    flow_end = float(flowing[-1] / flow_rate) if flowing.size else math.nan
    # the quantity the quake rules vote on: the third highest channel level (vote 3)
    third = [(k / 10, sorted(v)[-3]) for k, v in sorted(levels.items()) if len(v) >= 3]
    out = {
        "case": case,
        "third_level": np.array(third, dtype=np.float32).reshape(-1, 2),
        "name": sc.name,
        "duration_s": float(n / RATE_HZ),
        "events": events,
        "env": {d: v.astype(np.float32) for d, v in env.items()},
        "peer": {k: v.astype(np.float32) for k, v in peer.items()},
        "flow_end_s": flow_end,
        "quakes": [(qe.t_start_s, qe.t_end_s, qe.mode) for qe in sc.quakes],
        "true_ratio": ratios[0] if ratios else math.nan,
        "gates": sc.gate.windows(sc.duration_s),
        "wall_s": time.perf_counter() - t_wall,
    }
    return out


def _peer_ratios(cf: np.ndarray) -> dict[str, np.ndarray]:
    """STA/LTA of the characteristic function ``cf`` (at PEER_RATE_HZ), textbook and floored,
    as the maximum over each 0.1 s (10 Hz series)."""
    from obspy.signal.trigger import recursive_sta_lta

    nsta, nlta = int(PEER_STA_S * PEER_RATE_HZ), int(PEER_LTA_S * PEER_RATE_HZ)
    textbook = recursive_sta_lta(np.ascontiguousarray(cf), nsta, nlta)
    # The same recursive averages (ObsPy's recursion), with a floor under the LTA.
    sta = signal.lfilter([1.0 / nsta], [1.0, -(1.0 - 1.0 / nsta)], cf)
    lta = signal.lfilter([1.0 / nlta], [1.0, -(1.0 - 1.0 / nlta)], cf)
    floored = sta / np.maximum(lta, PEER_LTA_FLOOR)
    hop = int(PEER_RATE_HZ / 10)
    m = cf.size // hop
    warm = int(PEER_WARM_S * 10)
    res = {}
    for k, r in (("textbook", textbook), ("floored", floored)):
        r10 = r[: m * hop].reshape(m, hop).max(axis=1)
        r10[:warm] = 0.0
        res[k] = r10
    return res


# ------------------------------------------------------------------------- figures
def _raises(run: dict, rule: str) -> list[tuple[float, float]]:
    return [(t, onset) for r, k, t, onset in run["events"] if r == rule and k == "raised"]


def _strength(run: dict, base: dict, t0: float, t1: float, mode: str) -> float:
    i0, i1 = int(round(max(t0, t1 - 1.0) * 10)), int(round(t1 * 10))
    num = np.mean([np.mean(run["env"][d][i0:i1] ** 2) for d in MODE_DIRS[mode]])
    den = np.mean([np.mean(base["env"][d][i0:i1] ** 2) for d in MODE_DIRS[mode]])
    return float(math.sqrt(num / den)) if den > 0 else math.nan


def _class(strength: float) -> str | None:
    for name, lo, hi in CLASSES:
        if lo <= strength < hi:
            return name
    return None


def _peer_first(ratio: np.ndarray, thr: float, t0: float, t1: float) -> float:
    from obspy.signal.trigger import trigger_onset

    on = trigger_onset(np.asarray(ratio, dtype=np.float64), thr, 0.8 * thr)
    for start, _ in on:
        t = start / 10.0 + 0.1  # end of the 0.1 s bin the ratio crossed in
        if t0 <= t <= t1 + DETECT_AFTER_S:
            return t - t0
    return math.nan


def evaluate(runs: list[dict]) -> dict:
    bases = {r["case"]["seed"]: r for r in runs if r["case"]["kind"] == "base"}
    ordinary = [r for r in runs if r["case"]["kind"] in ("base", "ordinary")]
    openings = [r for r in runs if r["case"]["kind"] == "openings"]
    quakes = [r for r in runs if r["case"]["kind"] == "quake"]
    # peer thresholds: zero false triggers on every ordinary discharge and opening
    thr = {
        k: 1.02 * max(float(np.max(r["peer"][k])) for r in ordinary + openings)
        for k in ("textbook", "floored")
    }
    episodes = []
    for r in quakes:
        t0, t1, mode = r["quakes"][0]
        t1 = min(t1, r["flow_end_s"]) if math.isfinite(r["flow_end_s"]) else t1
        if t1 <= t0:
            continue
        base = bases[r["case"]["seed"]]
        strength = _strength(r, base, t0, t1, mode)
        alarm = [t for t, _ in _raises(r, "quake_level") if t0 <= t <= t1 + DETECT_AFTER_S]
        warn = [t for t, _ in _raises(r, "quake_level_warning") if t0 - 1.0 <= t <= t1 + 2.0]
        lat = alarm[0] - t0 if alarm else math.nan
        reso = [t for t, _ in _raises(r, "resonance") if t0 <= t <= t1 + DETECT_AFTER_S]
        env = np.sqrt(np.mean([r["env"][d] ** 2 for d in MODE_DIRS[mode]], axis=0))
        base_env = np.sqrt(np.mean([base["env"][d] ** 2 for d in MODE_DIRS[mode]], axis=0))
        i0, i1 = int(round(t0 * 10)), int(round(t1 * 10)) + 1
        peak = float(np.max(env[i0:i1]))
        amp = floor = math.nan
        if alarm:
            # the same 0.1 s bin on the discharge without the episode: the part of the level at
            # the alarm that the ordinary response carries, which no detector can get under
            ia = int(round(alarm[0] * 10)) - 1
            amp, floor = float(env[ia]) / peak, float(base_env[ia]) / peak
        episodes.append(
            {
                "name": r["name"],
                "seed": r["case"]["seed"],
                "mode": mode,
                "strength": strength,
                "cls": _class(strength),
                "latency_s": lat,
                "amp_fraction": amp,
                "floor_fraction": floor,
                "lead_s": (alarm[0] - warn[0]) if alarm and warn else math.nan,
                "resonance_s": reso[0] - t0 if reso else math.nan,
                "true_ratio": r["true_ratio"],
                "peer_s": {k: _peer_first(r["peer"][k], thr[k], t0, t1) for k in thr},
            }
        )
    # false alerts
    hours_ord = sum(r["duration_s"] for r in ordinary) / 3600.0
    hours_open = sum(r["duration_s"] for r in openings) / 3600.0
    per_rule_ord: dict[str, int] = defaultdict(int)
    per_rule_open: dict[str, int] = defaultdict(int)
    for r in ordinary:
        for rule, kind, _, _ in r["events"]:
            if kind == "raised":
                per_rule_ord[rule] += 1
    n_open = 0
    open_alarms = open_warnings = 0
    for r in openings:
        n_open += len(r["gates"])
        for rule, kind, _, _ in r["events"]:
            if kind == "raised":
                per_rule_open[rule] += 1
                open_alarms += rule == "quake_level"
                open_warnings += rule == "quake_level_warning"
    model_ord = [r for r in ordinary if not r["name"].startswith("fullscale")]
    for what, group in (("ordinary discharges", model_ord), ("gate openings", openings)):
        peaks = sorted(
            ((float(lv[:, 1].max()), float(lv[np.argmax(lv[:, 1]), 0]), r["name"])
             for r in group if (lv := r["third_level"]).size),
            reverse=True,
        )  # fmt: skip
        top = ", ".join(f"{v:.2f} m/s^2 at {t:.1f} s ({n})" for v, t, n in peaks[:3])
        print(f"{what}: highest third-channel quake level {top}")
    nuis = {
        rule: 20.0 * sum(1 for r in model_ord for e in _raises(r, rule)) / max(1, len(model_ord))
        for rule in ("resonance", "din4150")
    }
    return {
        "episodes": episodes,
        "thr": thr,
        "hours_ord": hours_ord,
        "hours_open": hours_open,
        "per_rule_ord": dict(per_rule_ord),
        "per_rule_open": dict(per_rule_open),
        "n_open": n_open,
        "open_alarms": open_alarms,
        "open_warnings": open_warnings,
        "n_ordinary": len(model_ord),
        "nuisance": nuis,
    }


def _stats(values: list[float]) -> tuple[float, float, float]:
    """(P(detect), median, max) of latencies (NaN = missed)."""
    if not values:
        return math.nan, math.nan, math.nan
    a = np.array(values, dtype=np.float64)
    hit = a[np.isfinite(a)]
    pd = hit.size / a.size
    return (
        pd,
        (float(np.median(hit)) if hit.size else math.nan),
        (float(np.max(hit)) if hit.size else math.nan),
    )


def report(ev: dict) -> dict:
    eps = [e for e in ev["episodes"] if e["cls"]]
    print(f"episodes {len(ev['episodes'])} ({len(eps)} at least 1.5x their discharge)")
    print(f"{'class':9s} {'mode':4s} {'n':>3s} {'P(det)':>6s} {'med s':>6s} {'max s':>6s} "
          f"{'amp@al':>6s} | peer floored P med | textbook P med")  # fmt: skip
    for cls, _, _ in CLASSES:
        for mode in ("x", "y", "z", "rz", "all"):
            sel = [e for e in eps if e["cls"] == cls and (mode == "all" or e["mode"] == mode)]
            if not sel:
                continue
            pd, med, mx = _stats([e["latency_s"] for e in sel])
            amp = np.nanmedian([e["amp_fraction"] for e in sel]) if pd > 0 else math.nan
            pf = _stats([e["peer_s"]["floored"] for e in sel])
            pt = _stats([e["peer_s"]["textbook"] for e in sel])
            print(
                f"{cls:9s} {mode:4s} {len(sel):3d} {pd:6.2f} {med:6.2f} {mx:6.2f} {amp:6.2f} "
                f"| {pf[0]:4.2f} {pf[1]:5.2f} | {pt[0]:4.2f} {pt[1]:5.2f}"
            )
    for e in sorted(eps, key=lambda e: -np.nan_to_num(e["latency_s"], nan=99.0))[:8]:
        print(f"  slowest: {e['name']} seed {e['seed']} strength {e['strength']:.1f}x "
              f"latency {e['latency_s']:.2f} s, peer {e['peer_s']['floored']:.2f} s")  # fmt: skip
    print(f"peer on-thresholds (zero false triggers): {ev['thr']}")
    # the resonance warning (a cause, not a level): episodes it rose in, by mode and by how
    # close the true pulse rate came to the mode (median over the episode; the family's detuning
    # and partial lock strength set it together)
    for mode in ("x", "y", "z", "rz"):
        for lo, hi, what in ((0.0, LOCKED, "locked, |r-1| <= 0.04"), (LOCKED, 0.1, "0.04-0.1"),
                             (0.1, math.inf, "off, > 0.1")):  # fmt: skip
            sel = [e["resonance_s"] for e in ev["episodes"]
                   if e["mode"] == mode and lo <= abs(e["true_ratio"] - 1) < hi]  # fmt: skip
            if sel:
                pd, med, mx = _stats(sel)
                print(f"resonance warning, {mode} {what}: {pd:.2f} of {len(sel)} episodes, "
                      f"median {med:.2f} s (max {mx:.2f} s) after the onset")  # fmt: skip
    per_h = ", ".join(
        f"{k} {v / ev['hours_ord']:.1f}" for k, v in sorted(ev["per_rule_ord"].items())
    )
    print(f"ordinary discharges: {ev['n_ordinary']} model (+ full scale), {ev['hours_ord']:.3f} h;"
          f" raises per hour: {per_h or 'none'}")  # fmt: skip
    per_h = ", ".join(
        f"{k} {v / ev['hours_open']:.1f}" for k, v in sorted(ev["per_rule_open"].items())
    )
    print(f"gate openings: {ev['n_open']} ({ev['hours_open']:.3f} h): quake alarms "
          f"{ev['open_alarms']}, warnings {ev['open_warnings']}; raises per hour: "
          f"{per_h or 'none'}")  # fmt: skip
    print(f"nuisance per 20 model discharges: {ev['nuisance']}")

    def sel(cls, modes=("x", "y", "z", "rz")):
        return [e for e in eps if e["cls"] == cls and e["mode"] in modes]

    weak, moderate, strong = sel("weak"), sel("moderate"), sel("strong")
    pd_w, med_w, max_w = _stats([e["latency_s"] for e in sel("weak", ("x", "y", "rz"))])
    _, med_w_all, max_w_all = _stats([e["latency_s"] for e in weak])
    _, med_m, _ = _stats([e["latency_s"] for e in moderate])
    _, med_s, _ = _stats([e["latency_s"] for e in strong])
    pd_mz, _, _ = _stats([e["latency_s"] for e in sel("moderate", ("z",))])
    amp_w = [e["amp_fraction"] for e in weak if math.isfinite(e["amp_fraction"])]
    floor_w = [e["floor_fraction"] for e in weak if math.isfinite(e["floor_fraction"])]
    detected = [e for e in eps if math.isfinite(e["latency_s"])]
    lead = [e for e in detected if math.isfinite(e["lead_s"]) and e["lead_s"] >= LEAD_S - 1e-6]
    margins = []
    for group in (weak, moderate):
        _, ours, _ = _stats([e["latency_s"] for e in group])
        _, theirs, _ = _stats([e["peer_s"]["floored"] for e in group])
        margins.append(theirs - ours)
    scale = 200.0 / max(1, ev["n_open"])
    locked_xy = [e["resonance_s"] for e in ev["episodes"]
                 if e["mode"] in ("x", "y") and abs(e["true_ratio"] - 1) <= LOCKED]  # fmt: skip
    return {
        "gate_opening_false_alarms_per_200": ev["open_alarms"] * scale,
        "gate_opening_false_warnings_per_200": ev["open_warnings"] * scale,
        "pd_weak_xy_rz": pd_w,
        "pd_moderate_z": pd_mz,
        "latency_median_s_weak": med_w_all,
        "latency_max_s_weak": max_w_all,
        "amplitude_at_alarm_fraction_weak": float(np.median(amp_w)) if amp_w else math.nan,
        "amplitude_floor_fraction_weak": float(np.median(floor_w)) if floor_w else math.nan,
        "latency_median_s_moderate": med_m,
        "latency_median_s_strong": med_s,
        "peer_latency_margin_s": float(np.nanmin(margins)) if margins else math.nan,
        "nuisance_per_20_discharges": max(ev["nuisance"].values()),
        "resonance_nuisance_per_20_discharges": ev["nuisance"]["resonance"],
        "resonance_pd_locked_xy": _stats(locked_xy)[0],
        "resonance_latency_median_s_locked_xy": _stats(locked_xy)[1],
        "warning_leads_alarm_fraction": len(lead) / len(detected) if detected else math.nan,
    }


def cases(
    seeds: list[int],
    quick: bool,
    openings: int,
    ordinary_seeds: int,
    fullscale: bool,
    opening_seed: int = 600,
):
    out = []
    # quick: two members per mode, every onset class (the family cycles onsets by index)
    members = (0, 4, 8, 12, 16, 20, 24, 27, 2, 10) if quick else range(28)
    for s in seeds:
        out.append({"kind": "base", "seed": s})
        out += [{"kind": "quake", "seed": s, "member": i} for i in members]
    for s in seeds[:ordinary_seeds]:
        for mm in (200, 250, 300, 350, 400):
            out.append({"kind": "ordinary", "seed": s, "scenario": f"model-{mm}", "hht": True})
    if fullscale:
        out.append({"kind": "ordinary", "seed": seeds[0], "scenario": "fullscale-loadout"})
    per_run = 10 if quick else 25
    for i in range(math.ceil(openings / per_run)):
        out.append({"kind": "openings", "seed": opening_seed + i, "openings": per_run})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a small run (one seed, 10 episodes)")
    ap.add_argument("--seeds", default=None, help="comma-separated seeds (default 500-502)")
    ap.add_argument("--workers", type=int, default=2, help="processes (at most 2)")
    ap.add_argument("--openings", type=int, default=None, help="warm gate openings (200)")
    ap.add_argument(
        "--ordinary-seeds", type=int, default=None, help="seeds of the ordinary discharges (3)"
    )
    ap.add_argument("--fullscale", action="store_true", help="also a full-scale load-out (300 s)")
    ap.add_argument(
        "--opening-seed", type=int, default=600, help="seed of the first openings run (600)"
    )
    args = ap.parse_args()
    seeds = (
        [int(s) for s in args.seeds.split(",")]
        if args.seeds
        else ([500] if args.quick else [500, 501, 502])
    )
    openings = args.openings if args.openings is not None else (20 if args.quick else 200)
    n_ord = args.ordinary_seeds if args.ordinary_seeds is not None else (1 if args.quick else 3)
    todo = cases(seeds, args.quick, openings, n_ord, args.fullscale, args.opening_seed)
    # longest first, so the two workers finish together
    todo.sort(key=lambda c: -(300 if c.get("scenario") == "fullscale-loadout" else
                              (200 if c["kind"] == "openings" else 30)))  # fmt: skip
    t = time.perf_counter()
    workers = max(1, min(2, args.workers))
    with get_context("spawn").Pool(workers) as pool:
        runs = pool.map(run_case, todo, chunksize=1)
    wall = time.perf_counter() - t
    sim_s = sum(r["duration_s"] for r in runs)
    print(f"{len(runs)} runs, {sim_s:.0f} s simulated, {wall:.0f} s wall with {workers} "
          f"worker(s), load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    figures = report(evaluate(runs))
    for k, v in figures.items():
        print(f"  {k}: {v:.3f}")
    print(json.dumps({k: (None if not math.isfinite(v) else round(v, 4)) for k, v in
                      figures.items()}))  # fmt: skip


if __name__ == "__main__":
    main()
