"""Table 6-6 (thesis 6.7) against the SDOF closed form and on simulated forces (issue 14 item 8).

An SDOF support driven by a force at frequency f responds with acceleration
|a / F| = w^2 / sqrt((k - M w^2)^2 + (c w)^2): below resonance quasi-statically (a ~ F'' / k,
stiffness-controlled: x10 k cuts it ~10x, x10 M pulls f_n towards the force and raises it), above
resonance as a free mass (a ~ F / M, mass-controlled: the thesis' reported pattern). Which
pattern Table 6-6 shows therefore says where the force's energy lies relative to f_n.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from agent import cli
from agent.monitor import eom
from agent.offline.thesis_force import instantaneous_force, ore_mass_from_load_cells
from drivers.scenarios import get_scenario
from drivers.simulator import Simulator

K = 4.55e6  # Table 6-2
M_STAT = 175.0
ZETA = 0.02
TABLE_5_2 = Path(__file__).resolve().parents[1] / "drivers" / "table5-2.csv"
# Table 6-6: stiffness x10, damping 2 -> 10 %, stationary mass 175 -> 1750 kg
VARIANTS = {"stiffness x10": (1, 1, 10), "damping ratio x5": (1, 5, 1),
            "stationary mass x10": (10, 1, 1)}  # fmt: skip


def _acc_gain(f_hz, m_kg, k, zeta):
    w = 2 * np.pi * np.asarray(f_hz)
    return w**2 / np.abs(k - m_kg * w**2 + 1j * 2 * zeta * np.sqrt(k * m_kg) * w)


def _closed_form_ratios(f_hz, ore_kg):
    m = M_STAT + ore_kg
    base = _acc_gain(f_hz, m, K, ZETA)
    return {
        name: _acc_gain(f_hz, M_STAT * sm + ore_kg, K * sk, ZETA * sz) / base
        for name, (sm, sz, sk) in VARIANTS.items()
    }


def _respond(tmp_path, t, ore, force):
    inp = tmp_path / "in.csv"
    np.savetxt(inp, np.column_stack([t, ore, force]), delimiter=",", fmt="%.12g",
               header="time_s,ore_mass_kg,force_n", comments="")  # fmt: skip
    wi = tmp_path / "whatif.csv"
    rc = cli.main([
        "respond", "--input", str(inp), "--output", str(tmp_path / "out.csv"), "--force",
        "--stationary-mass", str(M_STAT), "--stiffness", str(K), "--damping-ratio", str(ZETA),
        "--scale-stiffness", "10", "--scale-damping", "5", "--scale-mass", "10",
        "--whatif-output", str(wi),
    ])  # fmt: skip
    assert rc == 0
    with wi.open() as fh:
        return {r["variant"]: float(r["rms_ratio"]) for r in csv.DictReader(fh)}


@pytest.mark.parametrize(
    "r, ore, fs, dur_s", [(0.2, 1000.0, 2400.0, 20.0), (10.0, 100.0, 9600.0, 4.0)]
)
def test_respond_what_if_follows_the_sdof_regimes(tmp_path, r, ore, fs, dur_s):
    """A harmonic force below (0.2 f_n, half-full bin) and above (10 f_n, nearly empty bin)
    resonance, switched on smoothly (no free transient): ``respond``'s what-if RMS ratios are the
    closed form's."""
    f = r * np.sqrt(K / (M_STAT + ore)) / (2 * np.pi)
    t = np.arange(0.0, dur_s, 1 / fs)
    ramp = 0.25 * dur_s
    env = np.where(t < ramp, 0.5 - 0.5 * np.cos(np.pi * t / ramp), 1.0)
    got = _respond(tmp_path, t, np.full(t.size, ore), 1000.0 * env * np.sin(2 * np.pi * f * t))
    want = _closed_form_ratios(f, ore)
    for name, ratio in want.items():
        assert got[name] == pytest.approx(ratio, rel=0.03), name
    if r < 1:  # stiffness-controlled
        assert got["stiffness x10"] < 0.12 and got["stationary mass x10"] > 1.0
    else:  # mass-controlled, the pattern the thesis reports: a ~ F / (1750 + ore) vs F / 275
        assert got["stationary mass x10"] < 0.2 and 0.9 < got["stiffness x10"] < 1.15


def test_table_5_2_spectra_imply_a_stiffness_controlled_table_6_6():
    """The thesis' own measured spectra (Eq 5-1 rows of Table 5-2, the physical term
    k3 exp(k4 f) from 1 to 10 Hz) put the acceleration below or around the vertical f_n
    (7.3 Hz full, 17.5 Hz at 200 kg). Forces built from such accelerations as 4.5 did
    (F = a / H_a, so the baseline returns them) give, per frequency, a' = a H_a' / H_a: x10 k
    cuts the response ~10x and x10 M raises it, whatever the fill: the opposite of 6.7."""
    f = np.arange(8, 81) * 0.125  # 1 .. 10 Hz on the thesis grid
    with TABLE_5_2.open() as fh:
        rows = [r for r in csv.DictReader(fh) if all(r[k].strip() for k in ("k3", "k4"))]
    assert len(rows) >= 55
    for ore in (2000.0, 1000.0, 200.0):
        gains = _closed_form_ratios(f, ore)
        k10, m10 = [], []
        for row in rows:
            power = (float(row["k3"]) * np.exp(float(row["k4"]) * f)) ** 2
            k10.append(np.sqrt(np.sum(power * gains["stiffness x10"] ** 2) / power.sum()))
            m10.append(np.sqrt(np.sum(power * gains["stationary mass x10"] ** 2) / power.sum()))
        assert max(k10) < 0.15, (ore, max(k10))
        assert min(m10) > 1.0, (ore, min(m10))


def test_simulated_pulse_forces_give_a_stiffness_controlled_table_6_6(tmp_path):
    """EOM set-up (Table 4-3, 400 mm), a seed no threshold was set on: ``respond`` on the
    simulator's own excitation and on the force rebuilt from its bracket accelerometers as
    thesis 4.5 did. The rebuilt force returns the measured acceleration (the identity of 6.4)
    and both show the stiffness-controlled pattern, the closed form's for content below f_n."""
    sc = get_scenario("model-400-eom")
    fs = 2400.0
    ch = Simulator(sc, seed=11).run(30.0)
    t = np.arange(ch.truth["ore_mass"].samples.size) / fs
    truth = _respond(tmp_path, t, ch.truth["ore_mass"].samples, ch.truth["excitation"].samples)
    acc = np.mean([ch.measured[f"SN4434{i}"].samples for i in range(1, 5)], axis=0)
    lc = sum(ch.measured[f"LC{i}"].samples for i in range(1, 5))
    ore = ore_mass_from_load_cells(lc, fs, M_STAT)
    f_th = instantaneous_force(acc, fs, M_STAT + ore, K, ZETA)
    resp = eom.integrate_silo(t, ore, f_th, M_STAT, K, ZETA)
    err = np.sqrt(np.mean((resp.acceleration_m_s2 - acc) ** 2) / np.mean(acc**2))
    assert err < 0.05  # the identity: computed = measured by construction
    thesis = _respond(tmp_path, t, ore, f_th)
    for got in (truth, thesis):
        # bench/table6_6.py, seeds 0-3 of the three openings (docs/simulator.md): k x10
        # 0.23-0.67, mass x10 0.68-2.5 (it moves f_n down into the content), always
        # k x10 < mass x10; the thesis reports k x10 "not significant", mass x10 "significant"
        assert got["stiffness x10"] < 0.7
        assert got["stationary mass x10"] > 0.6
        assert got["stiffness x10"] < got["stationary mass x10"]
        assert 0.5 < got["damping ratio x5"] < 1.0
    assert thesis == pytest.approx(truth, abs=0.05)  # the rebuilt force carries the same content
