"""Decay shape of simulated marginal spectra against Table 5-2 (issue 14 item 3, a study).

Not a speed benchmark: EMD marginal spectra (thesis 4.4/5.3 on its recovered grid, decimated to
128 S/s as ``siloquake analyze`` does) of every accelerometer of ``--seeds`` simulated discharges
of one opening in the spectrum set-up, gate open to empty (or the fraction ``--part A B`` of that
window), averaged per accelerometer and fitted with Eq 5-1. Prints, per variant, the 10th / 50th /
90th percentile over the accelerometers of the fitted phi(5)/phi(1), phi(10)/phi(1) and R^2, and
the raw averaged m(5)/m(1); with ``--forces`` also the same for the truth forces. Variants are
scenario settings, ``FIELD=VALUE`` joined by ``+`` (``default`` for none), e.g.
``pulsation.lateral_fraction=0`` or ``structure.lateral_zeta=0.05+structure.lateral_ratio_x=0.04``.
Last line: JSON with the medians per variant.

    .venv/bin/python bench/decay_shape.py --mm 400 --seeds 6 default pulsation.lateral_fraction=0
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

import numpy as np

from agent.monitor.spectra import fit_sqrs, sqrs_model
from agent.offline.sqrs_pipeline import Accelerogram, AnalysisConfig, analyze_accelerogram
from drivers.scenarios import Scenario, get_scenario
from drivers.simulator import Simulator

CFG = AnalysisConfig(sdof_freqs_hz=(1.0,), damping_ratios=(0.02,))


def variant(base: Scenario, spec: str) -> Scenario:
    s = base
    for item in [] if spec == "default" else spec.split("+"):
        path, value = item.split("=")
        table, name = path.split(".")
        sub = getattr(s, table)
        old = getattr(sub, name)
        new = value.lower() == "true" if isinstance(old, bool) else float(value)
        s = replace(s, **{table: replace(sub, **{name: new})})
    return s


def ratios(freq: np.ndarray, spectrum: np.ndarray) -> tuple[float, float, float, float]:
    """Fitted phi(5)/phi(1), phi(10)/phi(1), R^2, raw m(5)/m(1) of one averaged spectrum."""
    fit = fit_sqrs(freq, spectrum)
    c = sqrs_model(np.array([1.0, 5.0, 10.0]), fit.k1, fit.k2, fit.k3, fit.k4)
    raw = spectrum[np.argmin(abs(freq - 5))] / spectrum[np.argmin(abs(freq - 1))]
    return c[1] / c[0], c[2] / c[0], fit.rsquare, raw


def study(sc: Scenario, seeds: int, part: tuple[float, float], forces: bool) -> dict:
    spectra: dict[str, list[np.ndarray]] = {}
    for seed in range(seeds):
        ch = Simulator(sc, seed=seed).run(sc.duration_s)
        fs_t = 2400.0
        i0 = int(np.argmax(ch.truth["gate"].samples > 0.99))
        i1 = int(np.nonzero(ch.truth["ore_mass"].samples > 0)[0][-1])
        i0, i1 = int(i0 + part[0] * (i1 - i0)), int(i0 + part[1] * (i1 - i0))
        t0, t1 = i0 / fs_t, i1 / fs_t
        for cid, st in ch.measured.items():
            if st.samples.size and cid.startswith("SN"):
                fa = sc.instruments.accel_rate_hz
                x = st.samples[int(t0 * fa) : int(t1 * fa)]
                r = analyze_accelerogram(Accelerogram("r", 0, cid, x, fa), CFG)
                spectra.setdefault(cid, []).append(r.marginal_m_s2)
        for name in ("excitation", "excitation_x") if forces else ():
            r = analyze_accelerogram(
                Accelerogram("r", 0, name, ch.truth[name].samples[i0:i1], fs_t), CFG
            )
            spectra.setdefault("F:" + name, []).append(r.marginal_m_s2)
    return {k: ratios(CFG.freq_hz, np.mean(v, axis=0)) for k, v in spectra.items()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variants", nargs="+")
    ap.add_argument("--mm", type=int, default=400)
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--part", type=float, nargs=2, default=(0.0, 1.0), metavar=("A", "B"))
    ap.add_argument("--forces", action="store_true")
    args = ap.parse_args()
    base = get_scenario(f"model-{args.mm}-spectrum")
    summary = {}
    for spec in args.variants:
        res = study(variant(base, spec), args.seeds, tuple(args.part), args.forces)
        acc = np.array([v for k, v in res.items() if k.startswith("SN")])
        pct = [np.nanpercentile(acc[:, j], [10, 50, 90]) for j in range(4)]
        print(f"{args.mm} mm {spec}: phi5/phi1 {'/'.join(f'{v:.3f}' for v in pct[0])}  "
              f"phi10/phi1 {'/'.join(f'{v:.3f}' for v in pct[1])}  "
              f"R2 {'/'.join(f'{v:.3f}' for v in pct[2])}  "
              f"raw m5/m1 {'/'.join(f'{v:.3f}' for v in pct[3])}", flush=True)  # fmt: skip
        for k, v in res.items():
            if k.startswith("F:"):
                print(f"    {k}: fitted phi5/phi1 {v[0]:.3f}, raw m5/m1 {v[3]:.4f}")
        summary[spec] = {"phi5_phi1": pct[0][1], "phi10_phi1": pct[1][1], "rsquare": pct[2][1]}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
