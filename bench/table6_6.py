"""Table 6-6 what-if (thesis 6.7) with ``siloquake respond`` on simulated forces (issue 14 item 8).

A physics study, not a speed benchmark: for the EOM set-up's three openings (Table 4-3) and a
few seeds it writes two input CSVs per run and runs ``siloquake respond`` on each with the
stiffness x10, damping ratio x5 (2 -> 10 %) and stationary mass x10 of Table 6-6:

* ``truth``: the simulator's own vertical excitation F(t) of Eq 6-7 (pulses + jet thrust) and ore
  mass: what the structure is really driven by;
* ``thesis``: the force the thesis built (4.5 items 1-6, 6.3): the four bracket accelerometers
  (SN44341-44) averaged, integrated to velocity and displacement (each integral high-passed at
  ``--hp`` Hz, as the integrals of AC-coupled records must be), F = M a + c v + k y with
  k = 4.55e6 N/m, zeta 2 %, M = 175 kg + the load cells' ore mass (1 s moving average, forced
  non-increasing: 6.3 items 1-2).

Prints one row per run (RMS ratio of each variant to the baseline) and, for ``thesis``, how
closely the baseline response returns the measured acceleration (the identity). Ends with one
JSON line: medians per input and variant, and the identity error.

    .venv/bin/python bench/table6_6.py --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from agent.offline.thesis_force import instantaneous_force, ore_mass_from_load_cells
from drivers.scenarios import get_scenario
from drivers.simulator import Simulator

FS = 2400.0
BRACKETS = ("SN44341", "SN44342", "SN44343", "SN44344")
VARIANTS = ("stiffness x10", "damping ratio x5", "stationary mass x10")


def _write(path: Path, t: np.ndarray, ore: np.ndarray, f: np.ndarray) -> None:
    np.savetxt(path, np.column_stack([t, ore, f]), delimiter=",", fmt="%.10g",
               header="time_s,ore_mass_kg,force_n", comments="")  # fmt: skip


def respond(inp: Path, out: Path, whatif: Path, m0: float, k: float, zeta: float) -> dict:
    cmd = [sys.executable, "-m", "agent.cli", "respond", "--input", str(inp), "--output",
           str(out), "--stationary-mass", f"{m0:g}", "--stiffness", f"{k:g}", "--damping-ratio",
           f"{zeta:g}", "--scale-stiffness", "10", "--scale-damping", "5", "--scale-mass", "10",
           "--whatif-output", str(whatif), "--force"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    with whatif.open() as fh:
        rows = {r["variant"]: float(r["rms_ratio"]) for r in csv.DictReader(fh)}
    return {v: rows[v] for v in VARIANTS}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--scenarios", nargs="+", default=["model-400-eom", "model-350-eom",
                                                       "model-300-eom"])  # fmt: skip
    ap.add_argument("--hp", type=float, default=0.5, help="high-pass of each integral, Hz")
    args = ap.parse_args()
    res: dict[str, dict[str, list[float]]] = {"truth": {}, "thesis": {}}
    ident: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for name in args.scenarios:
            sc = get_scenario(name)
            st = sc.structure
            m0, k, z = st.stationary_mass_kg, st.k_vertical_n_m, st.zeta
            for seed in args.seeds:
                ch = Simulator(sc, seed=seed, accel_rate_hz=FS).run(sc.duration_s)
                t = np.arange(ch.truth["ore_mass"].samples.size) / FS
                inputs = {"truth": (ch.truth["ore_mass"].samples, ch.truth["excitation"].samples)}
                acc = np.mean([ch.measured[c].samples for c in BRACKETS], axis=0)
                lc = sum(ch.measured[f"LC{i}"].samples for i in range(1, 5))
                ore = ore_mass_from_load_cells(lc, FS, m0)
                f_th = instantaneous_force(acc, FS, m0 + ore, k, z, args.hp)
                inputs["thesis"] = (ore, f_th)
                row = []
                for kind, (ore, f) in inputs.items():
                    _write(d / "in.csv", t, ore, f)
                    r = respond(d / "in.csv", d / "out.csv", d / "w.csv", m0, k, z)
                    for v, x in r.items():
                        res[kind].setdefault(v, []).append(x)
                    row.append(f"{kind}: " + " ".join(f"{x:6.3f}" for x in r.values()))
                    if kind == "thesis":
                        a = np.loadtxt(d / "out.csv", delimiter=",", skiprows=1)[:, 3]
                        ident.append(float(np.sqrt(np.mean((a - acc) ** 2) / np.mean(acc**2))))
                print(f"{name} seed {seed}: " + " | ".join(row)
                      + f" | thesis identity error {ident[-1]:.3f}", flush=True)  # fmt: skip
    print("columns: RMS ratio of " + ", ".join(VARIANTS) + " to the baseline")
    summary = {
        f"{kind}_{v.replace(' ', '_')}_rms_ratio_median": float(np.median(x))
        for kind, rv in res.items()
        for v, x in rv.items()
    }
    summary["thesis_identity_rel_rms_error_median"] = float(np.median(ident))
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
