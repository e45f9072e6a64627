"""A graded family of quake episodes on one built-in scenario (issue 14 item 7).

Detectors must be judged on lock-ins that no threshold was tuned on: every mode (x, y, z, rz),
detuning of the pulse frequency from the mode 0, +-5, +-10, +-20 %, lock-in strength 0.4-1,
period jitter 1-10 %, gain 0.5-2 (0.25-1 for z and rz; before the impulse bound of the ore
present), duration 2-8 s, onset early (just after the gate opens), mid (half the ore gone) or
late (90 % gone, bin nearly empty). ``quake_family()`` builds the members deterministically
from a seed. The ranges are our choice (the thesis reports quaking, not its statistics); the
plausibility bounds the members keep (peaks below half the accelerometer range, sway below 1 %
of the column height) are checked in tests/drivers/test_sim_thesis.py.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from drivers.discharge import simulate_discharge, stream_rng
from drivers.scenarios import QuakeEpisode, Scenario, get_scenario

MODES = ("x", "y", "z", "rz")
DETUNINGS = (0.0, 0.05, -0.05, 0.10, -0.10, 0.20, -0.20)
ONSETS = ("early", "mid", "late")
# fraction of the initial ore discharged at the onset ("early": 0.5 s after the gate opens)
_ONSET_FRACTION = {"mid": 0.5, "late": 0.9}
# The ordinary vertical and torsional response is ~5x smaller than the lateral one and the light
# bin's vertical mode is stiff: half the gain keeps those members inside the same 1.2-20x span.
_GAIN_SCALE = {"x": 1.0, "y": 1.0, "z": 0.5, "rz": 0.5}


def onset_times_s(base: Scenario, seed: int = 0) -> dict[str, float]:
    """Onset times (s) of the three onset classes on ``base`` (from its discharge at ``seed``)."""
    r = simulate_discharge(base, seed=seed, rate_hz=100.0)
    t, disch = r["t"], r["discharged_mass"]
    first = t[np.nonzero(r["flow"] > 0)[0][0]]
    out = {"early": float(first + 0.5)}
    for name, frac in _ONSET_FRACTION.items():
        out[name] = float(t[np.nonzero(disch >= frac * base.initial_ore_kg)[0][0]])
    return out


def quake_family(base_name: str = "model-400", seed: int = 0) -> list[Scenario]:
    """28 scenarios (4 modes x 7 detunings), one episode each; onset class cycles, the other
    parameters are drawn from ``seed`` (log-uniform gain 0.5-2 (x0.5 for z, rz) and jitter
    0.01-0.1, uniform lock 0.4-1 and duration 2-8 s; z never "late"). Names say mode, detuning
    and onset."""
    base = get_scenario(base_name)
    onsets = onset_times_s(base, seed)
    rng = stream_rng(seed, "quake-family")
    out = []
    for i, (mode, det) in enumerate((m, d) for m in MODES for d in DETUNINGS):
        u = rng.random(4)
        onset = ONSETS[i % 3]
        if mode == "z" and onset == "late":
            # nearly empty, the vertical mode sits at 20-25 Hz: no slip-stick train locks there
            onset = "mid"
        t0 = onsets[onset]
        dur = 2.0 + 6.0 * u[0]
        ep = QuakeEpisode(
            t_start_s=round(t0, 3),
            t_end_s=round(t0 + dur, 3),
            mode=mode,
            gain=float(0.5 * 4.0 ** u[1] * _GAIN_SCALE[mode]),
            jitter=float(0.01 * 10.0 ** u[2]),
            lock_strength=float(0.4 + 0.6 * u[3]),
            detuning=det,
        )
        name = f"{base_name}-quake-{mode}{det * 100:+.0f}-{onset}"
        out.append(
            replace(
                base,
                name=name,
                description=(
                    f"{base_name} with a {mode} lock-in {det * 100:+.0f} % detuned, "
                    f"{onset} onset {ep.t_start_s:g}-{ep.t_end_s:g} s, gain {ep.gain:.2f}, "
                    f"lock {ep.lock_strength:.2f}, jitter {ep.jitter:.3f}"
                ),
                quakes=(ep,),
            )
        )
    return out
