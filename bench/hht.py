"""Benchmark of agent.hht against PyEMD on the same 20480-sample window (10 s at 2048 S/s).

Prints our time and PyEMD's for EMD, EEMD and CEEMDAN with the ratio, the sift counts and a
separation-quality check, the time of EMD + Hilbert + marginal spectrum per channel window, and
the real-time factor of the 16-channel streaming engine; the last line is one JSON object.

PyEMD's EEMD and CEEMDAN are timed on fewer trials and scaled linearly per trial (said in the
output); our ensembles run the full 100 trials. CEEMDAN is reported three ways: first call
(noise modes computed: the headline figure), first call of a new process with the noise modes
already in the disk cache, and later calls with them in memory. Run:
``python bench/hht.py [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from agent.hht import ceemdan, eemd, emd
from agent.hht.ensemble import _NOISE_CACHE
from agent.hht_stream import HHTStreamBank
from agent.spectra import marginal_spectrum

FS = 2048.0
N = 20480


def signal(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quake-like test window: 1.3 Hz decaying pulse train, 6.6 Hz mode, broadband noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) / FS
    slow = 0.5 * np.sin(2 * np.pi * 1.3 * t) * np.exp(-0.1 * t)
    mode = 0.2 * np.sin(2 * np.pi * 6.6 * t + 0.3 * np.sin(2 * np.pi * 0.2 * t))
    return slow + mode + 0.05 * rng.standard_normal(N), slow, mode


def best(fn, repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def imf_condition_ok(parts: np.ndarray) -> bool:
    """Every IMF (not the residue) has extrema and zero crossings within one of each other."""
    for c in parts[:-1]:
        d = np.diff(c)
        n_ext = int(np.sum((d[:-1] > 0) & (d[1:] < 0)) + np.sum((d[:-1] < 0) & (d[1:] > 0)))
        sg = np.sign(c)
        sg = sg[sg != 0]
        if abs(n_ext - int(np.sum(sg[1:] != sg[:-1]))) > 1:
            return False
    return True


def sep_error(parts: np.ndarray, comp: np.ndarray) -> float:
    core = slice(1024, comp.size - 1024)
    cands = list(parts[:-1]) + [parts[k] + parts[k + 1] for k in range(len(parts) - 2)]
    return min(np.linalg.norm(c[core] - comp[core]) / np.linalg.norm(comp[core]) for c in cands)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer PyEMD trials (faster, noisier)")
    args = ap.parse_args()
    import PyEMD  # test/bench-only dependency (package EMD-signal)

    x, slow, mode = signal()
    print(f"signal: {N} samples at {FS:.0f} S/s; machine: {os.cpu_count()} cores", flush=True)
    # warm-up / compile (numba cache=True: only the first run on a machine compiles)
    t0 = time.perf_counter()
    emd(x[:2048])
    eemd(x[:2048], trials=2)
    ceemdan(x[:2048], trials=2)
    print(f"numba warm-up (load or compile): {time.perf_counter() - t0:.1f} s", flush=True)

    # ---- EMD --------------------------------------------------------------------------
    ours_emd = best(lambda: emd(x), 5)
    parts, info = emd(x, return_info=True)
    pe = PyEMD.EMD()
    ref_emd = best(lambda: pe(x), 2)
    ref_parts = pe(x)
    emd_ratio = ref_emd / ours_emd
    print(
        f"EMD      ours {ours_emd * 1e3:8.1f} ms  PyEMD {ref_emd * 1e3:8.1f} ms  x{emd_ratio:6.1f}"
    )
    sep = (sep_error(parts, slow), sep_error(parts, mode))
    sep_ref = (sep_error(ref_parts, slow), sep_error(ref_parts, mode))
    same = parts.shape == ref_parts.shape
    diff = (
        max(
            np.linalg.norm(a - b) / np.linalg.norm(b) for a, b in zip(parts, ref_parts, strict=True)
        )
        if same
        else float("nan")
    )
    print(
        f"         IMFs ours {parts.shape[0] - 1} (sifts {int(info.sifts.sum())}, all converged "
        f"{bool(info.converged.all())}, IMF condition {imf_condition_ok(parts)}), "
        f"PyEMD {ref_parts.shape[0] - 1} (IMF condition {imf_condition_ok(ref_parts)})"
    )
    print(
        f"         separation error (1.3 Hz / 6.6 Hz components): ours {sep[0]:.3f} / "
        f"{sep[1]:.3f}, PyEMD {sep_ref[0]:.3f} / {sep_ref[1]:.3f}; largest IMF difference to "
        f"PyEMD's decomposition {diff:.1e} (relative L2)"
    )

    # ---- EMD + Hilbert + marginal per channel window ------------------------------------
    def chain():
        p = emd(x)
        marginal_spectrum(p[:-1], FS, freq_edges_hz=np.linspace(0, 50, 501), normalize="mean")

    chain_s = best(chain, 5)
    print(f"EMD + Hilbert (NHT) + marginal spectrum: {chain_s * 1e3:.1f} ms per channel window")

    # ---- EEMD -------------------------------------------------------------------------
    trials = 100
    ref_trials = 4 if args.quick else 10
    ours_eemd = best(lambda: eemd(x, trials=trials, seed=1), 1)
    pe_eemd = PyEMD.EEMD(trials=ref_trials)
    pe_eemd.noise_seed(1)
    ref_eemd = best(lambda: pe_eemd(x), 1) * trials / ref_trials
    eemd_ratio = ref_eemd / ours_eemd
    print(
        f"EEMD     ours {ours_eemd:8.2f} s   PyEMD {ref_eemd:8.2f} s   x{eemd_ratio:6.1f}"
        f"   ({trials} trials; PyEMD timed on {ref_trials} and scaled x{trials / ref_trials:g})"
    )

    # ---- CEEMDAN ----------------------------------------------------------------------
    _NOISE_CACHE.clear()
    eps = 0.005  # PyEMD's default noise level, used by both
    cache_dir = tempfile.mkdtemp(prefix="hht_bench_noise_")
    try:
        # first call: the noise modes E_k(w_i) are computed (and written to the disk cache)
        ours_ce_cold = best(
            lambda: ceemdan(x, trials=trials, seed=1, epsilon=eps, noise_cache_dir=cache_dir), 1
        )
        # first call of a new process with the disk cache: memory cache empty, modes loaded
        _NOISE_CACHE.clear()
        ours_ce_disk = best(
            lambda: ceemdan(x, trials=trials, seed=1, epsilon=eps, noise_cache_dir=cache_dir), 1
        )
        # later calls in the same process (sliding windows): modes in memory
        ours_ce_warm = best(lambda: ceemdan(x, trials=trials, seed=1, epsilon=eps), 1)
    finally:
        for f in os.listdir(cache_dir):
            os.remove(os.path.join(cache_dir, f))
        os.rmdir(cache_dir)
    pe_ce = PyEMD.CEEMDAN(trials=ref_trials, epsilon=eps, seed=1)
    ref_ce = best(lambda: pe_ce(x), 1) * trials / ref_trials
    ce_ratio = ref_ce / ours_ce_cold
    ce_ratio_disk = ref_ce / ours_ce_disk
    ce_ratio_warm = ref_ce / ours_ce_warm
    print(
        f"CEEMDAN  ours {ours_ce_cold:8.2f} s   PyEMD {ref_ce:8.2f} s   x{ce_ratio:6.1f}"
        f"   ({trials} trials, epsilon {eps}, first call computing the noise modes; PyEMD "
        f"timed on {ref_trials} and scaled)"
    )
    print(
        f"         first call with the noise modes on disk (new process, cache filled before): "
        f"{ours_ce_disk:.2f} s, x{ce_ratio_disk:.1f}; later calls (modes in memory): "
        f"{ours_ce_warm:.2f} s, x{ce_ratio_warm:.1f}"
    )

    # ---- streaming --------------------------------------------------------------------
    def stream_rtf(method: str, n_ch: int, dur_s: int, workers: int, **kw) -> float:
        bank = HHTStreamBank(workers=workers, method=method, **kw)
        rng = np.random.default_rng(5)
        t = np.arange(int(dur_s * FS)) / FS
        data = [
            0.4 * np.sin(2 * np.pi * (0.8 + 0.1 * c) * t)
            + 0.2 * np.sin(2 * np.pi * (6 + c) * t)
            + 0.05 * rng.standard_normal(t.size)
            for c in range(n_ch)
        ]
        blk = int(FS // 8)
        # fill the first window untimed (one full EMD per channel), then time the hops
        warm = int(10 * FS)
        bank.update_many([(f"c{c}", 0, FS, data[c][:warm], 0) for c in range(n_ch)])
        t0 = time.perf_counter()
        n_win = 0
        for k, i in enumerate(range(warm, t.size, blk)):
            t_ns = int(round(i / FS * 1e9))
            out = bank.update_many(
                [(f"c{c}", t_ns, FS, data[c][i : i + blk], k + 1) for c in range(n_ch)]
            )
            n_win += sum(len(v) for v in out.values())
        el = time.perf_counter() - t0
        bank.close()
        streamed = (t.size - warm) / FS
        return streamed / el

    rtf = stream_rtf("emd", 16, 30, 2)
    rtf1 = stream_rtf("emd", 16, 20, 1)
    print(
        f"streaming, 16 channels, 10 s window, 1 s hop, EMD: real-time factor {rtf:.1f} "
        f"(2 threads), {rtf1:.1f} (1 thread)"
    )
    rtf_e = stream_rtf("eemd", 16, 12, 2, trials=10)
    rtf_c = stream_rtf("ceemdan", 16, 12, 2, trials=10)
    print(
        f"streaming, 16 channels, EEMD 10 trials: real-time factor {rtf_e:.2f}; "
        f"CEEMDAN 10 trials: {rtf_c:.2f} (full-window decomposition every hop; "
        f"below 1 means it cannot keep up)"
    )
    figures = {
        "emd_speedup_vs_pyemd": round(emd_ratio, 2),
        "eemd_speedup_vs_pyemd": round(eemd_ratio, 2),
        "ceemdan_speedup_vs_pyemd": round(ce_ratio, 2),
        "ceemdan_speedup_vs_pyemd_noise_modes_on_disk": round(ce_ratio_disk, 2),
        "ceemdan_speedup_vs_pyemd_noise_modes_reused": round(ce_ratio_warm, 2),
        "emd_separation_error_slow_ours": round(sep[0], 4),
        "emd_separation_error_slow_pyemd": round(sep_ref[0], 4),
        "emd_hilbert_marginal_ms_per_window": round(chain_s * 1e3, 2),
        "streaming_realtime_factor_16ch": round(rtf, 2),
        "streaming_realtime_factor_16ch_1thread": round(rtf1, 2),
        "streaming_realtime_factor_16ch_eemd10": round(rtf_e, 3),
        "streaming_realtime_factor_16ch_ceemdan10": round(rtf_c, 3),
    }
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
