"""Benchmark of agent.monitor.hht against PyEMD on the same 20480-sample window (10 s at 2048 S/s).

Prints our time and PyEMD's for EMD, EEMD and CEEMDAN with the ratio, the sift counts and a
separation-quality check, the time of EMD + Hilbert + marginal spectrum per channel window, and
the real-time factor of the 16-channel streaming engine; the last line is one JSON object.

PyEMD (package EMD-signal) runs with its defaults: ``EMD()``; ``EEMD(trials=10)`` with
``parallel=True`` (its default: a pool of os.cpu_count() processes), timed on 10 trials and
scaled to 100; ``CEEMDAN(trials=100, epsilon=0.005, seed=1)`` with ``parallel=True`` (its
default: the noise decompositions and the first stage run in a process pool, the later stages
serially), timed on the full 100 trials (``--quick``: 10 trials, scaled).

CEEMDAN, ours: the headline is the first call in a fresh process (a child interpreter that
only loads the numba kernels on a short signal first), noise modes E_k(w_i) computed, 2
threads; also printed: the same with 1 thread, the first call of a fresh process that finds
the noise modes in the disk cache, and a second call with them in memory. The machine's load
average is printed at the start and the end. Run: ``python bench/hht.py [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from agent.monitor.hht import ceemdan, eemd, emd
from agent.monitor.hht.ensemble import _NOISE_CACHE
from agent.monitor.hht.stream import HHTStreamBank
from agent.monitor.spectra import marginal_spectrum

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


CE_TRIALS = 100
CE_EPS = 0.005  # PyEMD's default noise level, used by both


def ceemdan_child(workers: int, cache_dir: str | None, fill_dir: str | None) -> int:
    """Fresh-process CEEMDAN timing (run by :func:`fresh_ceemdan`): load the numba kernels on
    a short signal (other length, so no noise modes are reused), then time the first call on
    the benchmark window, then a second call; optionally fill a disk cache afterwards."""
    x = signal()[0]
    ceemdan(x[:1024], trials=2, workers=workers)
    t0 = time.perf_counter()
    c0 = time.process_time()
    ceemdan(x, trials=CE_TRIALS, seed=1, epsilon=CE_EPS, workers=workers, noise_cache_dir=cache_dir)
    first = time.perf_counter() - t0
    first_cpu = time.process_time() - c0
    t0 = time.perf_counter()
    ceemdan(x, trials=CE_TRIALS, seed=1, epsilon=CE_EPS, workers=workers)
    second = time.perf_counter() - t0
    if fill_dir:
        _NOISE_CACHE.clear()
        ceemdan(
            x, trials=CE_TRIALS, seed=1, epsilon=CE_EPS, workers=workers, noise_cache_dir=fill_dir
        )
    print(json.dumps({"first_s": first, "first_cpu_s": first_cpu, "second_s": second}))
    return 0


def fresh_ceemdan(workers: int, cache_dir: str | None = None, fill_dir: str | None = None):
    """(first call, second call) seconds of CEEMDAN in a new interpreter."""
    cmd = [sys.executable, os.path.abspath(__file__), "--ceemdan-child", str(workers)]
    if cache_dir:
        cmd += ["--cache-dir", cache_dir]
    if fill_dir:
        cmd += ["--fill-dir", fill_dir]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    d = json.loads(out.strip().splitlines()[-1])
    print(
        f"         (fresh process, {workers} thread(s), disk cache {'yes' if cache_dir else 'no'}: "
        f"first call {d['first_s']:.2f} s wall, {d['first_cpu_s']:.2f} s CPU)",
        flush=True,
    )
    return d["first_s"], d["second_s"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer PyEMD trials (faster, noisier)")
    ap.add_argument("--ceemdan-child", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--cache-dir", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--fill-dir", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.ceemdan_child:
        return ceemdan_child(args.ceemdan_child, args.cache_dir, args.fill_dir)
    load0 = os.getloadavg()[0]
    import PyEMD  # test/bench-only dependency (package EMD-signal)

    x, slow, mode = signal()
    print(
        f"signal: {N} samples at {FS:.0f} S/s; machine: {os.cpu_count()} cores, "
        f"load average (1 min) at start {load0:.2f}",
        flush=True,
    )
    # warm-up / compile (numba cache=True: only the first run on a machine compiles)
    t0 = time.perf_counter()
    emd(x[:2048])
    eemd(x[:2048], trials=2)
    ceemdan(x[:2048], trials=2)
    print(f"numba warm-up (load or compile): {time.perf_counter() - t0:.1f} s", flush=True)

    # ---- EMD --------------------------------------------------------------------------
    # interleaved, best of 5 each: both see the same (noisy) machine
    parts, info = emd(x, return_info=True)
    pe = PyEMD.EMD()
    ours_ts, ref_ts, ours_cpu, ref_cpu = [], [], [], []
    for _ in range(5):
        c0 = time.thread_time()
        ours_ts.append(best(lambda: emd(x), 1))
        c1 = time.thread_time()
        ref_ts.append(best(lambda: pe(x), 1))
        ours_cpu.append(c1 - c0)
        ref_cpu.append(time.thread_time() - c1)
    ours_emd, ref_emd = min(ours_ts), min(ref_ts)
    # CPU time of the calling thread (both are single-threaded): less sensitive to other jobs
    emd_ratio_cpu = min(ref_cpu) / min(ours_cpu)
    ref_parts = pe(x)
    emd_ratio = ref_emd / ours_emd
    print(
        f"EMD      ours {ours_emd * 1e3:8.1f} ms  PyEMD {ref_emd * 1e3:8.1f} ms  x{emd_ratio:6.1f}"
        f"   (CPU time: ours {min(ours_cpu) * 1e3:.1f} ms, PyEMD {min(ref_cpu) * 1e3:.1f} ms, "
        f"x{emd_ratio_cpu:.1f}; interleaved, best of 5)"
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
        f"   ({trials} trials; PyEMD defaults, parallel={pe_eemd.parallel} with "
        f"{pe_eemd.processes} processes, timed on {ref_trials} and scaled x{trials / ref_trials:g})"
    )

    # ---- CEEMDAN ----------------------------------------------------------------------
    eps = CE_EPS
    cache_dir = tempfile.mkdtemp(prefix="hht_bench_noise_")
    try:
        # headline: first call in a fresh process, noise modes computed, 2 threads (the
        # child also fills the disk cache afterwards, untimed)
        ours_ce_cold, ours_ce_warm = fresh_ceemdan(2, fill_dir=cache_dir)
        ours_ce_cold1, _ = fresh_ceemdan(1)
        # first call of a fresh process that finds the noise modes in the disk cache
        ours_ce_disk, _ = fresh_ceemdan(2, cache_dir=cache_dir)
    finally:
        for f in os.listdir(cache_dir):
            os.remove(os.path.join(cache_dir, f))
        os.rmdir(cache_dir)
    ce_ref_trials = 10 if args.quick else trials
    pe_ce = PyEMD.CEEMDAN(trials=ce_ref_trials, epsilon=eps, seed=1)
    ref_ce = best(lambda: pe_ce(x), 1) * trials / ce_ref_trials
    ce_ratio = ref_ce / ours_ce_cold
    ce_ratio1 = ref_ce / ours_ce_cold1
    ce_ratio_disk = ref_ce / ours_ce_disk
    ce_ratio_warm = ref_ce / ours_ce_warm
    scaled = f"timed on {ce_ref_trials} and scaled" if ce_ref_trials != trials else "full run"
    print(
        f"CEEMDAN  ours {ours_ce_cold:8.2f} s   PyEMD {ref_ce:8.2f} s   x{ce_ratio:6.1f}"
        f"   ({trials} trials, epsilon {eps}; ours: first call of a fresh process, noise modes "
        f"computed, 2 threads; PyEMD: defaults, parallel={pe_ce.parallel} with "
        f"{pe_ce.processes} processes, {scaled})"
    )
    print(
        f"         ours with 1 thread (first call, fresh process): {ours_ce_cold1:.2f} s, "
        f"x{ce_ratio1:.1f}; fresh process, noise modes on disk: {ours_ce_disk:.2f} s, "
        f"x{ce_ratio_disk:.1f}; second call (modes in memory): {ours_ce_warm:.2f} s, "
        f"x{ce_ratio_warm:.1f}",
        flush=True,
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
        "emd_speedup_vs_pyemd_cpu_time": round(emd_ratio_cpu, 2),
        "eemd_speedup_vs_pyemd": round(eemd_ratio, 2),
        "ceemdan_speedup_vs_pyemd": round(ce_ratio, 2),
        "ceemdan_speedup_vs_pyemd_1thread": round(ce_ratio1, 2),
        "ceemdan_speedup_vs_pyemd_noise_modes_on_disk": round(ce_ratio_disk, 2),
        "ceemdan_speedup_vs_pyemd_noise_modes_reused": round(ce_ratio_warm, 2),
        "emd_separation_error_slow_ours": round(sep[0], 4),
        "emd_separation_error_slow_pyemd": round(sep_ref[0], 4),
        "emd_hilbert_marginal_ms_per_window": round(chain_s * 1e3, 2),
        "streaming_realtime_factor_16ch": round(rtf, 2),
        "streaming_realtime_factor_16ch_1thread": round(rtf1, 2),
        "streaming_realtime_factor_16ch_eemd10": round(rtf_e, 3),
        "streaming_realtime_factor_16ch_ceemdan10": round(rtf_c, 3),
        "emd_ms": round(ours_emd * 1e3, 2),
        "pyemd_emd_ms": round(ref_emd * 1e3, 1),
        "ceemdan_first_call_s": round(ours_ce_cold, 3),
        "pyemd_ceemdan_s": round(ref_ce, 2),
        "load_avg_1min_start": round(load0, 2),
        "load_avg_1min_end": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
